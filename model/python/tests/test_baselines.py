"""The baselines (docs/baselines.md): the reference code, export.py --bc / --vinn and their
errors, and train_bc.py / build_vinn.py end to end on a small synthetic dataset."""
import json
import os
import subprocess
import sys
import tempfile
import unittest

import numpy as np
import torch

import weights_format
from diffclone_ref import baselines, encoders
from tests import helpers

WIDTH, K = 8, 4  # a narrow ResNet-18 with K spatial-softmax keypoints: 2K-d embeddings
EMB = 2 * K
JOINTS, HORIZON, ACTION = 7, 8, 7
TRAIN_DIR = os.path.join(helpers.PYTHON_DIR, "train")


def bc_checkpoint(hidden=(16, 12), seed=0, emb=EMB):
    torch.manual_seed(seed)
    obs, chunk = JOINTS + emb, HORIZON * ACTION
    model = baselines.BCMlp(obs, chunk, hidden)
    g = torch.Generator().manual_seed(seed)
    stats = {"inp_mean": torch.randn(obs, generator=g), "inp_std": torch.rand(obs, generator=g) + 0.5,
             "out_mean": torch.randn(chunk, generator=g),
             "out_std": torch.rand(chunk, generator=g) + 0.5}
    ck = {"kind": "bc_mlp", "hidden_dims": list(hidden), "joint_dim": JOINTS, "embedding_dim": emb,
          "horizon": HORIZON, "action_dim": ACTION, "execute_steps": 4,
          "model": dict(model.state_dict()), "stats": stats, "epoch": 3}
    return ck, model


def vinn_checkpoint(n=50, k=3, seed=0, emb=EMB):
    g = torch.Generator().manual_seed(seed)
    return {"kind": "vinn", "k": k, "joint_dim": JOINTS, "embedding_dim": emb, "horizon": HORIZON,
            "action_dim": ACTION, "execute_steps": 8, "keys": torch.rand(n, emb, generator=g) * 2 - 1,
            "values": torch.randn(n, HORIZON * ACTION, generator=g)}


class ReferenceTest(unittest.TestCase):
    def test_bc_shapes_and_predict(self):
        ck, model = bc_checkpoint()
        self.assertEqual({k: tuple(v.shape) for k, v in model.state_dict().items()},
                         baselines.bc_shapes(JOINTS + EMB, HORIZON * ACTION, [16, 12]))
        obs = torch.randn(3, JOINTS + EMB)
        st = ck["stats"]
        want = st["out_mean"] + st["out_std"] * model((obs - st["inp_mean"]) / st["inp_std"])
        np.testing.assert_allclose(baselines.bc_predict(model, st, obs).numpy(),
                                   want.detach().numpy(), rtol=1e-6)
        linear = baselines.BCMlp(5, 3, [])  # no hidden layer: one Linear
        self.assertEqual(len(linear.layers), 1)

    def test_vinn_weights_and_ties(self):
        keys = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [3.0, 3.0]])
        values = np.array([[1.0], [2.0], [3.0], [4.0]])
        idx, d2, w = baselines.vinn_neighbours(keys, [0.0, 0.0], 3)
        self.assertEqual(list(idx), [0, 1, 2])  # 1 and 2 tie at distance 1: lower index first
        np.testing.assert_allclose(d2, [0, 1, 1])
        e = np.exp(-np.array([0.0, 1.0, 1.0]))
        np.testing.assert_allclose(w, e / e.sum())
        np.testing.assert_allclose(baselines.vinn_predict(keys, values, [[0.0, 0.0]], 3)[0],
                                   [(e @ [1.0, 2.0, 3.0]) / e.sum()])
        # Far from every key: exp(-d^2) underflows, the shifted form does not.
        far = baselines.vinn_predict(keys, values, [[100.0, 100.0]], 2)[0]
        self.assertTrue(np.all(np.isfinite(far)))

    def test_batched_matches_exact(self):
        ck = vinn_checkpoint(n=200, k=5)
        q = ck["keys"][:10].numpy() + 0.05 * np.random.default_rng(0).standard_normal((10, EMB))
        exact = baselines.vinn_predict(ck["keys"].numpy(), ck["values"].numpy(), q, 5)
        fast = baselines.vinn_predict_batched(ck["keys"], ck["values"], q, 5)
        np.testing.assert_allclose(fast, exact, rtol=1e-4, atol=1e-5)


class BaselineExportTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.dir = tempfile.TemporaryDirectory()
        torch.manual_seed(3)
        enc = encoders.build_encoder("resnet18", "spatial_softmax", WIDTH, K).eval()
        cls.encoder = cls.path("spatial.pth")
        torch.save(enc.state_dict(), cls.encoder)
        cls.bc, cls.bc_model = bc_checkpoint()
        cls.bc_path = cls.path("bc.pth")
        torch.save(cls.bc, cls.bc_path)
        cls.vinn = vinn_checkpoint()
        cls.vinn_path = cls.path("vinn.pth")
        torch.save(cls.vinn, cls.vinn_path)

    @classmethod
    def tearDownClass(cls):
        cls.dir.cleanup()

    @classmethod
    def path(cls, name):
        return os.path.join(cls.dir.name, name)

    def save(self, name, obj):
        torch.save(obj, self.path(name))
        return self.path(name)

    def test_bc_export(self):
        rc, out = helpers.run_export("--bc", self.bc_path, "--encoder", self.encoder, "--dtype",
                                     "f16", "--task", "pour_bc", "--out", self.path("bc.bin"))
        self.assertEqual(rc, 0, out)
        self.assertIn("policy bc_mlp", out)
        meta, t = weights_format.read(self.path("bc.bin"))
        self.assertEqual(meta["policy"], {"kind": "bc_mlp", "hidden_dims": [16, 12]})
        self.assertNotIn("unet", meta)
        self.assertNotIn("scheduler", meta)
        self.assertEqual(meta["normalizer"], {"type": "mean_std"})
        self.assertEqual(meta["layout"], {"joint_dim": 7, "embedding_dim": EMB, "horizon": HORIZON,
                                          "action_dim": 7, "execute_steps": 4, "image_size": 224,
                                          "n_obs_steps": 1})
        self.assertEqual(meta["encoder"]["head"], "spatial_softmax")
        self.assertEqual({s["role"] for s in meta["provenance"]["sources"]}, {"bc_mlp", "encoder"})
        dtypes = {e["name"]: e["dtype"] for e in meta["tensors"]}
        self.assertEqual(dtypes["bc_mlp.layers.0.weight"], "f16")
        self.assertEqual(dtypes["bc_mlp.layers.0.bias"], "f32")
        self.assertEqual(dtypes["normalizer.out_std"], "f32")
        self.assertEqual(sorted(k for k in t if not k.startswith("encoder.")),
                         sorted(["bc_mlp.layers.%d.%s" % (i, p) for i in range(3)
                                 for p in ("weight", "bias")] +
                                ["normalizer." + k for k in baselines.STATS_KEYS]))
        # The file's MLP is the checkpoint's (f16-rounded weights).
        m = baselines.BCMlp(JOINTS + EMB, HORIZON * ACTION, [16, 12])
        m.load_state_dict({k[len("bc_mlp."):]: torch.from_numpy(v) for k, v in t.items()
                           if k.startswith("bc_mlp.")})
        obs = torch.randn(4, JOINTS + EMB)
        stats = {k: t["normalizer." + k] for k in baselines.STATS_KEYS}
        np.testing.assert_allclose(baselines.bc_predict(m, stats, obs).numpy(),
                                   baselines.bc_predict(self.bc_model, self.bc["stats"], obs).numpy(),
                                   rtol=2e-2, atol=2e-2)

    def test_vinn_export(self):
        rc, out = helpers.run_export("--vinn", self.vinn_path, "--encoder", self.encoder, "--k", "4",
                                     "--dtype", "bf16", "--out", self.path("vinn.bin"))
        self.assertEqual(rc, 0, out)
        self.assertIn("vinn.keys and vinn.values stay f32", out)
        meta, t = weights_format.read(self.path("vinn.bin"))
        self.assertEqual(meta["policy"], {"kind": "vinn", "k": 4, "num_keys": 50})
        self.assertNotIn("normalizer", meta)
        self.assertNotIn("unet", meta)
        dtypes = {e["name"]: e["dtype"] for e in meta["tensors"]}
        self.assertEqual(dtypes["vinn.keys"], "f32")
        self.assertEqual(dtypes["vinn.values"], "f32")
        self.assertEqual(dtypes["encoder.conv1.weight"], "bf16")
        np.testing.assert_array_equal(t["vinn.keys"], self.vinn["keys"].numpy())
        np.testing.assert_array_equal(t["vinn.values"], self.vinn["values"].numpy())

    def test_encoder_none_takes_the_checkpoints_embedding_dim(self):
        rc, out = helpers.run_export("--vinn", self.vinn_path, "--encoder", "none",
                                     "--out", self.path("vinn_none.bin"))
        self.assertEqual(rc, 0, out)
        meta, _ = weights_format.read(self.path("vinn_none.bin"))
        self.assertEqual(meta["encoder"]["arch"], "none")
        self.assertEqual(meta["layout"]["embedding_dim"], EMB)

    def test_errors(self):
        cases = [
            # The wrong flag for the checkpoint.
            (["--bc", self.vinn_path], "expected a checkpoint of kind 'bc_mlp', this is kind 'vinn'"),
            # Embeddings of another size than the encoder's.
            (["--bc", self.save("bc_emb.pth", bc_checkpoint(emb=12)[0])],
             "trained on 12-d embeddings, but the encoder (resnet18, head spatial_softmax) gives 8"),
            (["--vinn", self.save("v_k.pth", vinn_checkpoint(n=4, k=5))],
             "k is 5, expected an integer in [1, 4]"),
        ]
        bad = bc_checkpoint()[0]
        bad["model"] = dict(bad["model"])
        bad["model"]["layers.1.weight"] = torch.zeros(16, 16)
        del bad["model"]["layers.2.bias"]
        bad["stats"] = dict(bad["stats"], out_std=torch.ones(5))
        cases.append((["--bc", self.save("bc_bad.pth", bad)],
                      "layers.1.weight  expected [12, 16], got [16, 16]"))
        cases.append((["--bc", self.path("bc_bad.pth")], "layers.2.bias  expected shape [56]"))
        cases.append((["--bc", self.path("bc_bad.pth")], "out_std  expected [56], got [5]"))
        nan = vinn_checkpoint()
        nan["keys"][3, 1] = float("nan")
        cases.append((["--vinn", self.save("v_nan.pth", nan)], "keys has non-finite values"))
        vals = vinn_checkpoint()
        vals["values"] = vals["values"][:, :50]
        cases.append((["--vinn", self.save("v_vals.pth", vals)],
                      "values has shape [50, 50], expected [N 50, horizon 8 x action_dim 7 = 56]"))
        zero = bc_checkpoint()[0]
        zero["stats"] = dict(zero["stats"], inp_std=torch.zeros(JOINTS + EMB))
        cases.append((["--bc", self.save("bc_zero.pth", zero)], "every std must be finite and > 0"))
        for args, message in cases:
            with self.subTest(message=message):
                rc, out = helpers.run_export(*args, "--encoder", self.encoder,
                                             "--out", self.path("err.bin"))
                self.assertEqual(rc, 1, out)
                self.assertIn(message, out)
                self.assertFalse(os.path.exists(self.path("err.bin")))

    def test_checkpoints_are_loaded_weights_only(self):
        class Payload:  # anything that pickles as a global refuses to load
            def __reduce__(self):
                return (os.system, ("echo pwned",))
        ck = dict(self.vinn, extra=Payload())
        path = self.save("evil.pth", ck)
        rc, out = helpers.run_export("--vinn", path, "--encoder", self.encoder,
                                     "--out", self.path("evil.bin"))
        self.assertEqual(rc, 1, out)
        self.assertIn("weights-only", out)
        self.assertNotIn("pwned", out)

    def test_usage_errors(self):
        for args, message in [
                (["--bc", self.bc_path, "--stats", "x.pkl"], "--stats: only for --agent"),
                (["--vinn", self.vinn_path, "--scheduler", "ddim"], "--scheduler: only for --agent"),
                (["--bc", self.bc_path, "--k", "3"], "--k: only for --vinn"),
                (["--bc", self.bc_path, "--vinn", self.vinn_path], "not allowed with argument"),
        ]:
            with self.subTest(args=args):
                rc, out = helpers.run_export(*args, "--encoder", self.encoder, "--out",
                                             self.path("u.bin"))
                self.assertEqual(rc, 2, out)
                self.assertIn(message, out)
        rc, out = helpers.run_export("--help")
        self.assertEqual(rc, 0)
        for opt in ("--bc", "--vinn", "--k", "bc_mlp.layers", "vinn.keys"):
            self.assertIn(opt, out)


def write_sim_demos(root, n_traj=5, length=40, every=4, emb=EMB, seed=0):
    """A diffclone_sim-record-shaped dataset (no frames) plus an embeddings folder."""
    rng = np.random.default_rng(seed)
    entries = []
    os.makedirs(os.path.join(root, "emb"))
    for i in range(n_traj):
        name = f"traj_{i:03d}"
        d = os.path.join(root, "demos", name)
        os.makedirs(d)
        joints = np.cumsum(0.01 * rng.standard_normal((length, JOINTS)), 0).astype(np.float32)
        np.save(os.path.join(d, "joint_positions.npy"), joints)
        np.save(os.path.join(d, "joint_targets.npy"), joints + np.float32(0.01))
        rewards = np.zeros(length, np.float32)
        rewards[-1] = 0.0 if i == 0 else 1.0  # trajectory 0 fails: filtered out
        np.save(os.path.join(d, "rewards.npy"), rewards)
        np.save(os.path.join(d, "terminated.npy"), np.zeros(length, bool))
        frames = len(range(0, length, every))
        np.save(os.path.join(root, "emb", name + ".npy"),
                rng.uniform(-1, 1, (frames, emb)).astype(np.float32))
        entries.append({"dir": name, "length": length, "seed": i,
                        "tank_position": [0.5, 0.0, 0.0]})
    with open(os.path.join(root, "demos", "dataset.json"), "w") as f:
        json.dump({"format": "diffclone-sim-demonstrations", "version": 1, "joint_dim": JOINTS,
                   "action_dim": ACTION, "frame_every": every, "trajectories": entries}, f)
    return os.path.join(root, "demos"), os.path.join(root, "emb")


class TrainingScriptsTest(unittest.TestCase):
    def run_script(self, script, *args):
        p = subprocess.run([sys.executable, os.path.join(TRAIN_DIR, script), *args],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        return p.returncode, p.stdout

    def test_train_bc_and_build_vinn_then_export(self):
        with tempfile.TemporaryDirectory() as d:
            demos, emb = write_sim_demos(d)
            torch.manual_seed(0)
            enc = encoders.build_encoder("resnet18", "spatial_softmax", WIDTH, K).eval()
            torch.save(enc.state_dict(), os.path.join(d, "enc.pth"))
            rc, out = self.run_script("train_bc.py", "--demos", demos, "--embeddings", emb,
                                      "--out", os.path.join(d, "bc"), "--hidden-dims", "32,32",
                                      "--epochs", "3", "--batch-size", "8", "--threads", "1",
                                      "--warmup-steps", "2", "--horizon", str(HORIZON),
                                      "--execute-steps", "4", "--log-every", "2")
            self.assertEqual(rc, 0, out)
            self.assertIn("4/5 trajectories kept", out)  # 4 x 10 frames = 40 samples
            self.assertIn("validation loss", out)
            self.assertIn("min left", out)
            for f in ("bc.pth", "loss.png", "train_log.json"):
                self.assertTrue(os.path.exists(os.path.join(d, "bc", f)), f)
            ck = torch.load(os.path.join(d, "bc", "bc.pth"), weights_only=True)
            self.assertEqual(ck["hidden_dims"], [32, 32])
            self.assertEqual(ck["embedding_dim"], EMB)
            rc, out = helpers.run_export("--bc", os.path.join(d, "bc", "bc.pth"), "--encoder",
                                         os.path.join(d, "enc.pth"), "--out",
                                         os.path.join(d, "bc.bin"))
            self.assertEqual(rc, 0, out)

            rc, out = self.run_script("build_vinn.py", "--demos", demos, "--embeddings", emb,
                                      "--out", os.path.join(d, "vinn"), "--k", "3", "--horizon",
                                      str(HORIZON), "--report-k", "1,3", "--threads", "1")
            self.assertEqual(rc, 0, out)
            self.assertIn("40 keys of 8 dims", out)
            self.assertIn("k = 3: RMSE", out)
            ck = torch.load(os.path.join(d, "vinn", "vinn.pth"), weights_only=True)
            self.assertEqual(list(ck["keys"].shape), [40, EMB])
            self.assertEqual(list(ck["values"].shape), [40, HORIZON * ACTION])
            # A key's value is its frame's chunk: actions[s : s + H], padded with the last.
            traj1 = np.load(os.path.join(demos, "traj_001", "joint_targets.npy"))
            np.testing.assert_array_equal(ck["values"][0].numpy().reshape(HORIZON, ACTION),
                                          traj1[:HORIZON])
            last = ck["values"][9].numpy().reshape(HORIZON, ACTION)  # s = 36 of 40
            np.testing.assert_array_equal(last[4:], np.repeat(traj1[-1:], HORIZON - 4, 0))
            np.testing.assert_array_equal(ck["keys"][0].numpy(),
                                          np.load(os.path.join(emb, "traj_001.npy"))[0])
            rc, out = helpers.run_export("--vinn", os.path.join(d, "vinn", "vinn.pth"),
                                         "--encoder", os.path.join(d, "enc.pth"), "--out",
                                         os.path.join(d, "vinn.bin"))
            self.assertEqual(rc, 0, out)
            meta, _ = weights_format.read(os.path.join(d, "vinn.bin"))
            self.assertEqual(meta["policy"], {"kind": "vinn", "k": 3, "num_keys": 40})

    def test_train_bc_takes_diffclones_recipe_departures(self):
        """--normalization minmax and --ema-power: the stats are mid-range / half-range (every
        training label within [-1, 1], some at the ends), the checkpoint's model is the EMA."""
        with tempfile.TemporaryDirectory() as d:
            demos, emb = write_sim_demos(d)
            common = ["--demos", demos, "--embeddings", emb, "--hidden-dims", "16",
                      "--epochs", "2", "--batch-size", "8", "--threads", "1", "--warmup-steps",
                      "2", "--horizon", str(HORIZON), "--execute-steps", "4", "--val-fraction",
                      "0"]
            rc, out = self.run_script("train_bc.py", *common, "--out", os.path.join(d, "bc"),
                                      "--normalization", "minmax", "--ema-power", "0.75")
            self.assertEqual(rc, 0, out)
            ck = torch.load(os.path.join(d, "bc", "bc.pth"), weights_only=True)
            self.assertEqual(ck["training"]["normalization"], "minmax")
            self.assertEqual(ck["training"]["ema_updates"], ck["training"]["steps"])
            labels = np.concatenate([
                np.stack([np.load(os.path.join(demos, t, "joint_targets.npy"))[np.minimum(
                    np.arange(s, s + HORIZON), 39)].reshape(-1) for s in range(0, 40, 4)])
                for t in [f"traj_{i:03d}" for i in range(1, 5)]])  # the kept ones
            st = ck["stats"]
            z = (labels - st["out_mean"].numpy()) / st["out_std"].numpy()
            self.assertLessEqual(np.abs(z).max(), 1 + 1e-5)
            self.assertGreater(z.max(), 1 - 1e-5)
            rc, out = self.run_script("train_bc.py", *common, "--out", os.path.join(d, "raw"))
            self.assertEqual(rc, 0, out)
            raw = torch.load(os.path.join(d, "raw", "bc.pth"), weights_only=True)
            self.assertEqual(raw["training"]["ema_updates"], 0)
            self.assertFalse(torch.equal(raw["stats"]["out_std"], st["out_std"]))
            rc, out = self.run_script("train_bc.py", *common, "--out", d, "--ema-power", "-1")
            self.assertNotEqual(rc, 0)
            self.assertIn("--ema-power -1.0 must be >= 0", out)


if __name__ == "__main__":
    unittest.main()
