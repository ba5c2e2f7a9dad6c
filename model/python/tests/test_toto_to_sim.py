"""TOTO's pickles: hostile and broken files refused without running anything or crashing
(numpy_pickle.py, demos.load_toto_pickle), and toto_to_sim.py's conversion to the simulation's
layout, read back by demos.load_sim_demos. tests/dataset_test.cc reads the converted
fixtures with the C++ reader."""
import contextlib
import io
import json
import os
import pickle
import random
import shutil
import subprocess
import sys
import tempfile
import unittest

import numpy as np
from PIL import Image

from train import demos, numpy_pickle, toto_to_sim

PYTHON_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPO = os.path.dirname(os.path.dirname(PYTHON_DIR))
FIXTURES = os.path.join(REPO, "tests", "data", "toto")
CONVERTER = os.path.join(PYTHON_DIR, "train", "toto_to_sim.py")
# What the hostile pickles' commands would create; each test checks it never appears.
MARKER = os.path.join(tempfile.gettempdir(), f"diffclone_toto_test_owned_{os.getpid()}")


def call(module, name, arg):
    """A protocol 2 pickle of [{'observations': module.name(arg)}], naming the global as given."""
    text = arg.encode()
    return (b"\x80\x02]}X\x0c\x00\x00\x00observations" + b"c" + module.encode() + b"\n" +
            name.encode() + b"\n" + b"X" + len(text).to_bytes(4, "little") + text +
            b"\x85Rsa.")


def convert(argv):
    """toto_to_sim.py's exit status and stderr, run in this process."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = toto_to_sim.main(argv)
    return rc, err.getvalue()


def load_in_child(paths):
    """Loads each pickle in a child process, which reports "ok", "DemoError" or another
    exception per file; a crash (NumPy trusting a corrupted state) fails naming the file."""
    script = ("import sys\nsys.path.insert(0, sys.argv[1])\nfrom train import demos\n"
              "for p in sys.argv[2:]:\n    print(p, flush=True)\n    try:\n"
              "        demos.load_toto_pickle(p); print('ok', flush=True)\n"
              "    except demos.DemoError as e:\n        print('DemoError', flush=True)\n"
              "    except Exception as e:\n        print(type(e).__name__, e, flush=True)\n")
    r = subprocess.run([sys.executable, "-c", script, PYTHON_DIR] + paths, capture_output=True,
                       text=True)
    lines = r.stdout.splitlines()
    if r.returncode != 0:
        raise AssertionError(f"the loader crashed (status {r.returncode}) on "
                             f"{lines[-1] if lines else '?'}: {r.stderr[-500:]}")
    return dict(zip(lines[0::2], lines[1::2]))


class HostilePickleTest(unittest.TestCase):
    def setUp(self):
        self.dir = tempfile.mkdtemp()
        self.addCleanup(shutil.rmtree, self.dir)
        self.addCleanup(lambda: self.assertFalse(os.path.exists(MARKER), "a pickle ran code"))

    def write(self, name, data):
        path = os.path.join(self.dir, name)
        with open(path, "wb") as f:
            f.write(data)
        return path

    def test_globals_outside_numpy_are_refused_before_they_run(self):
        for module, name in [("os", "system"), ("posix", "system"), ("builtins", "eval"),
                             ("builtins", "exec"), ("builtins", "getattr"),
                             ("builtins", "__import__"), ("subprocess", "Popen"),
                             ("numpy", "load"), ("pickle", "loads"), ("numpy.testing", "os")]:
            path = self.write("g.pkl", call(module, name, f"touch {MARKER}"))
            with self.assertRaisesRegex(demos.DemoError,
                                        f"g.pkl: refusing to unpickle {module}.{name}: "
                                        "only numpy arrays are allowed"):
                demos.load_toto_pickle(path)

    def test_every_opcode_that_finds_a_global_is_checked(self):
        cmd = f"touch {MARKER}".encode()
        streams = {
            "INST": b"(S'" + cmd + b"'\nios\nsystem\n.",
            "OBJ": b"(cos\nsystem\nS'" + cmd + b"'\no.",
            "STACK_GLOBAL": (b"\x80\x04\x8c\x02os\x8c\x06system\x93\x8c" + bytes([len(cmd)]) +
                             cmd + b"\x85R."),
            "NEWOBJ": b"\x80\x02cos\nsystem\n)\x81.",
        }
        for opcode, data in streams.items():
            with self.assertRaisesRegex(demos.DemoError, "refusing to unpickle os.system",
                                        msg=opcode):
                demos.load_toto_pickle(self.write("op.pkl", data))

    def test_persistent_ids_and_escape_sequences_are_refused(self):
        with self.assertRaisesRegex(demos.DemoError, "cannot read: .*persistent"):
            demos.load_toto_pickle(self.write("p.pkl", b"\x80\x02X\x01\x00\x00\x000Q."))
        # A global's name is shown escaped: it must not drive the terminal.
        with self.assertRaisesRegex(demos.DemoError, r"refusing to unpickle \\x1b\[31mevil\.x"):
            demos.load_toto_pickle(self.write("e.pkl", call("\x1b[31mevil", "x", "")))

    def test_the_converter_refuses_the_fixture_that_names_os_system(self):
        out = os.path.join(self.dir, "out")
        r = subprocess.run([sys.executable, CONVERTER, os.path.join(FIXTURES, "evil_os_system.pkl"),
                            "--out", out], capture_output=True, text=True)
        self.assertEqual(r.returncode, 1, r.stderr)
        self.assertIn("evil_os_system.pkl: refusing to unpickle os.system", r.stderr)
        self.assertFalse(os.path.exists(out))
        self.assertEqual(os.listdir(self.dir), [])  # No half-written dataset either.

    def test_numpy_state_that_would_crash_the_interpreter_is_refused(self):
        # An object array whose item list is shorter than its shape (NumPy segfaults), and a
        # unicode dtype whose flags claim it holds objects.
        objects = pickle.dumps(np.array(["a", "bc"], dtype=object), protocol=2)
        unicode = pickle.dumps(np.array(["cam"], dtype="U3"), protocol=2)
        self.assertEqual(objects.count(b"K\x02\x85"), 1)
        self.assertEqual(unicode.count(b"K\x0cK\x04K\x08t"), 1)
        paths = [self.write("o.pkl", objects.replace(b"K\x02\x85", b"K\x08\x85")),
                 self.write("u.pkl", unicode.replace(b"K\x0cK\x04K\x08t", b"K\x0cK\x04K=t"))]
        self.assertEqual(load_in_child(paths), {p: "DemoError" for p in paths})
        with self.assertRaisesRegex(demos.DemoError, "object array of shape \\[8\\]"):
            demos.load_toto_pickle(paths[0])
        with self.assertRaisesRegex(demos.DemoError, "dtype <U3: its state disagrees"):
            demos.load_toto_pickle(paths[1])

    def test_allocations_a_few_bytes_ask_for_are_refused(self):
        # bytes(10**12) and numpy's _reconstruct of shape (10**12,): a terabyte each, from a
        # pickle of under 60 bytes. Run in a child, so that a regression fails this test
        # (MemoryError, or the kernel's OOM killer) instead of the whole suite.
        tera = b"\x8a\x06\x00\x10\xa5\xd4\xe8\x00"  # LONG1 10**12 (signed, little-endian).
        paths = [self.write("b.pkl", b"\x80\x02cbuiltins\nbytes\n" + tera + b"\x85R."),
                 self.write("r.pkl", b"\x80\x02cnumpy.core.multiarray\n_reconstruct\n"
                            b"cnumpy\nndarray\n" + tera + b"\x85C\x01b\x87R.")]
        self.assertEqual(load_in_child(paths), {p: "DemoError" for p in paths})
        with self.assertRaisesRegex(demos.DemoError, "a size would allocate it"):
            demos.load_toto_pickle(paths[0])
        with self.assertRaisesRegex(demos.DemoError, r"_reconstruct of shape \(1000000000000,\)"):
            demos.load_toto_pickle(paths[1])
        # What Python and NumPy write for bytes still loads: empty, and from latin-1 text.
        for value in [b"", b"\x00\xffcam", np.arange(3, dtype=np.float32)]:
            got = numpy_pickle.load(io.BytesIO(pickle.dumps({"x": value}, protocol=2)))
            np.testing.assert_array_equal(got["x"], value)

    def test_truncated_and_corrupted_fixtures_fail_cleanly(self):
        # Every prefix of each fixture, and seeded one-byte corruptions: each loads or raises
        # DemoError, and none crashes the child that loads them.
        paths, rng = [], random.Random(0)
        for protocol in (2, 4, 5):
            data = open(os.path.join(FIXTURES, f"toto_p{protocol}.pkl"), "rb").read()
            for n in range(0, len(data), 7):
                paths.append(self.write(f"p{protocol}_prefix{n}.pkl", data[:n]))
            for k in range(150):
                b = bytearray(data)
                b[rng.randrange(len(b))] = rng.randrange(256)
                paths.append(self.write(f"p{protocol}_flip{k}.pkl", bytes(b)))
        results = load_in_child(paths)
        self.assertEqual(len(results), len(paths))
        for path, result in results.items():
            self.assertIn(result, ("ok", "DemoError"), path)
            if "prefix" in path:
                self.assertEqual(result, "DemoError", path)
        with self.assertRaisesRegex(demos.DemoError, "p2_prefix7.pkl: cannot read"):
            demos.load_toto_pickle(os.path.join(self.dir, "p2_prefix7.pkl"))

    def test_wrong_types_are_named(self):
        steps = {"observations": np.zeros((2, 7)), "actions": np.zeros((2, 7)),
                 "rewards": np.zeros(2), "cam0c": ["a.jpg", "b.jpg"]}
        cases = [
            (1, "expected a non-empty list of trajectory dicts"),
            ([], "expected a non-empty list of trajectory dicts"),
            ([[1, 2]], "trajectory 0: not a dict"),
            ([{"observations": np.zeros((2, 7)), "rewards": np.zeros(2)}],
             "trajectory 0: no 'actions'"),
            ([dict(steps, observations="fast")], "'observations' is not an array of numbers"),
            ([dict(steps, observations=[[1.0], []])], "'observations' is not an array of numbers"),
            ([dict(steps, actions=np.zeros(2))], "actions \\[2\\] are not \\[H, action_dim\\]"),
            ([dict(steps, rewards=np.zeros(3))], "rewards \\[3\\] disagree"),
            ([dict(steps, observations=np.zeros((2, 5)))], "observations \\[2, 5\\]"),
            ([dict(steps, cam0c=None)], "neither 'cam0c' image paths nor 'embeddings'"),
            ([dict(steps, cam0c=["a.jpg"])], "1 cam0c paths for 2 steps"),
            ([dict(steps, cam0c=[3, 4])], "'cam0c' item 0 is a int, not a path"),
            ([dict(steps, cam0c=5)], "'cam0c' is not a list of image paths"),
            ([dict(steps, embeddings=np.zeros((3, 4)))], "embeddings \\[3, 4\\] for 2 steps"),
            ([dict(steps, embeddings={"a": 1})], "'embeddings' is not an array of numbers"),
            ([steps, dict(steps, actions=np.zeros((2, 6)))], "actions have \\[6, 7\\] columns"),
        ]
        for data, error in cases:
            path = self.write("bad.pkl", pickle.dumps(data, protocol=4))
            rc, err = convert([path, "--out", os.path.join(self.dir, "out"), "--no-frames"])
            self.assertEqual(rc, 1, error)
            self.assertRegex(err, f"toto_to_sim.py: error: {path}: .*{error}")
            self.assertFalse(os.path.exists(os.path.join(self.dir, "out")), error)


class ConvertTest(unittest.TestCase):
    def setUp(self):
        self.dir = tempfile.mkdtemp()
        self.addCleanup(shutil.rmtree, self.dir)

    def test_the_converted_fixtures_read_as_the_pickles_do(self):
        for protocol in (2, 4, 5):
            pkl = os.path.join(FIXTURES, f"toto_p{protocol}.pkl")
            out = os.path.join(self.dir, f"p{protocol}")
            rc, err = convert([pkl, "--out", out, "--no-frames"])
            self.assertEqual(rc, 0, err)
            # Trajectory 0 has only cam0c, which --no-frames leaves out.
            self.assertIn("note: 1 trajectories have neither frames nor embeddings", err)
            expected = demos.load_toto_pickle(pkl)
            got, meta = demos.load_sim_demos(out)
            self.assertEqual((meta["joint_dim"], meta["action_dim"], meta["frame_every"]),
                             (7, 7, 1))
            self.assertEqual(meta["source"], pkl)
            self.assertEqual([t.name for t in got], ["toto_00000", "toto_00001"])
            for a, b in zip(got, expected):
                for field in ("joints", "actions", "rewards", "frame_steps"):
                    np.testing.assert_array_equal(getattr(a, field), getattr(b, field), field)
                    self.assertEqual(getattr(a, field).dtype, getattr(b, field).dtype, field)
                self.assertEqual(a.frame_paths, [])  # --no-frames: no frames/ folder.
                self.assertIsNone(a.seed)
                self.assertIsNone(a.tank_position)
            self.assertIsNone(got[0].embeddings)
            np.testing.assert_array_equal(got[1].embeddings, expected[1].embeddings)
            self.assertTrue(got[1].embeddings.flags.c_contiguous)

    def test_frames_are_copied_linked_or_reencoded(self):
        jpeg = os.path.join(self.dir, "a.jpg")
        shutil.copyfile(os.path.join(REPO, "tests", "data", "sim", "pour_frame.jpg"), jpeg)
        Image.new("RGB", (16, 12), (200, 10, 30)).save(os.path.join(self.dir, "b.png"))
        data = [{"observations": np.ones((3, 9)), "actions": np.zeros((3, 7)),
                 "rewards": np.array([0.0, 1.0, 2.0]), "cam0c": ["a.jpg", "b.png", jpeg],
                 "embeddings": np.ones((3, 2), np.float64)}]
        pkl = os.path.join(self.dir, "t.pkl")
        with open(pkl, "wb") as f:
            pickle.dump(data, f)
        out = os.path.join(self.dir, "out")
        self.assertEqual(convert([pkl, "--out", out]), (0, ""))
        frames = os.path.join(out, "toto_00000", "frames")
        self.assertEqual(sorted(os.listdir(frames)), ["000000.jpg", "000001.jpg", "000002.jpg"])
        original = open(jpeg, "rb").read()
        self.assertEqual(open(os.path.join(frames, "000000.jpg"), "rb").read(), original)
        with Image.open(os.path.join(frames, "000001.jpg")) as image:
            self.assertEqual((image.format, image.size), ("JPEG", (16, 12)))
        trajs, meta = demos.load_sim_demos(out)
        self.assertEqual(meta["trajectories"][0]["frames"], 3)
        self.assertEqual(trajs[0].frame_paths[2], os.path.join(frames, "000002.jpg"))
        self.assertEqual(trajs[0].embeddings.dtype, np.float32)

        linked = os.path.join(self.dir, "linked")
        self.assertEqual(convert([pkl, "--out", linked, "--symlink-frames"]), (0, ""))
        first = os.path.join(linked, "toto_00000", "frames", "000000.jpg")
        self.assertEqual(os.readlink(first), jpeg)
        self.assertFalse(os.path.islink(os.path.join(linked, "toto_00000", "frames",
                                                     "000001.jpg")))

    def test_a_missing_image_or_a_used_folder_stops_it_and_leaves_nothing(self):
        data = [{"observations": np.ones((1, 7)), "actions": np.zeros((1, 7)),
                 "rewards": np.zeros(1), "cam0c": ["missing.jpg"]}]
        pkl = os.path.join(self.dir, "t.pkl")
        with open(pkl, "wb") as f:
            pickle.dump(data, f)
        out = os.path.join(self.dir, "out")
        rc, err = convert([pkl, "--out", out])
        self.assertEqual(rc, 1)
        self.assertIn("trajectory toto_00000 step 0: " + os.path.join(self.dir, "missing.jpg"),
                      err)
        self.assertEqual(sorted(os.listdir(self.dir)), ["t.pkl"])
        os.makedirs(out)
        open(os.path.join(out, "keep"), "w").close()
        rc, err = convert([pkl, "--out", out, "--no-frames"])
        self.assertEqual(rc, 1)
        self.assertIn("exists and is not an empty folder", err)
        self.assertEqual(os.listdir(out), ["keep"])

    def test_help_names_every_option_and_the_layout(self):
        r = subprocess.run([sys.executable, CONVERTER, "--help"], capture_output=True, text=True)
        self.assertEqual(r.returncode, 0, r.stderr)
        for text in ("--out", "--joint-dim", "--image-root", "--no-frames", "--symlink-frames",
                     "--jpeg-quality", "joint_positions.npy", "embeddings.npy", "dataset.json",
                     "diffclone_robot replay"):
            self.assertIn(text, r.stdout)
        r = subprocess.run([sys.executable, CONVERTER, "x.pkl", "--out", "o", "--joint-dim", "-1"],
                           capture_output=True, text=True)
        self.assertEqual(r.returncode, 2)
        self.assertIn("--joint-dim must be >= 0", r.stderr)

    def test_the_index_says_what_was_converted(self):
        out = os.path.join(self.dir, "out")
        pkl = os.path.join(FIXTURES, "toto_p4.pkl")
        self.assertEqual(convert([pkl, "--out", out, "--no-frames", "--joint-dim", "3"])[0], 0)
        with open(os.path.join(out, "dataset.json")) as f:
            meta = json.load(f)
        self.assertEqual(meta["format"], "diffclone-sim-demonstrations")
        self.assertEqual(meta["version"], 1)
        self.assertEqual(meta["joint_dim"], 3)
        self.assertEqual([e["length"] for e in meta["trajectories"]], [3, 2])
        self.assertEqual([e["frames"] for e in meta["trajectories"]], [0, 0])
        self.assertNotIn("seed", meta["trajectories"][0])
        trajs, _ = demos.load_sim_demos(out)
        self.assertEqual(trajs[0].joints.shape, (3, 3))


if __name__ == "__main__":
    unittest.main()
