#!/usr/bin/python3
"""Writes tests/data/toto/: small TOTO-format pickles for the converter's tests
(model/python/tests/test_toto_to_sim.py; tests/dataset_test.cc reads what it converts them to),
made with Debian's NumPy (run with /usr/bin/python3).

- toto_p2.pkl, toto_p4.pkl, toto_p5.pkl: the same two-trajectory dataset (dataset() below)
  under pickle protocols 2, 4 and 5. The values are arange-based and exact in float32, so the
  test asserts them exactly; change them here and there together.
- evil_os_system.pkl: a trajectory whose observations would be os.system("touch MARKER"),
  which a restricted reader must refuse without running.
- toto_replay.pkl: one 12-step trajectory of the Panda's shape (7 joints, 7 actions) whose
  frames are tests/data/sim/pour_frame.jpg, converted and replayed by `diffclone_robot replay`
  (tests/robot_test.cc).

Usage: /usr/bin/python3 model/python/tools/make_toto_fixtures.py [--out tests/data/toto]
"""
import argparse
import collections
import os
import pickle
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))
# The hostile pickle's command would create this file; the test checks it never appears.
EVIL_MARKER = "/tmp/diffclone_dataset_test_owned"


def dataset():
    """Trajectory 0: a plain dict, float64 observations with 9 columns (2 beyond the 7 joints),
    rewards as a list of NumPy scalars, cam0c a list of str (one a NumPy str, one absolute).
    Trajectory 1: an OrderedDict, int64 actions, [H, 1] rewards, cam0c a unicode array
    (non-ASCII), Fortran-order embeddings, and an 'info' entry of plain Python values the loader
    ignores."""
    t0 = {
        "observations": np.arange(27, dtype=np.float64).reshape(3, 9) * 0.5,
        "actions": np.arange(21, dtype=np.float32).reshape(3, 7) * 0.25 + 100,
        "rewards": [np.float64(20 * i) for i in range(3)],
        "cam0c": ["cam/0_0.jpg", np.str_("cam/0_1.jpg"), "/abs/0_2.jpg"],
    }
    t1 = collections.OrderedDict()
    t1["observations"] = np.arange(14, dtype=np.float32).reshape(2, 7) + 1000
    t1["actions"] = np.arange(14, dtype=np.int64).reshape(2, 7) - 7
    t1["rewards"] = np.array([[1.5], [2.5]], dtype=np.float32)
    t1["cam0c"] = np.array(["cam/1_0.jpg", "cam/1_\u00e9.jpg"])
    t1["embeddings"] = np.asfortranarray(np.arange(8, dtype=np.float32).reshape(2, 4) * 0.125)
    t1["info"] = {
        "seed": 7, "big": -(2 ** 40), "ok": True, "none": None,
        "tuple": (1, 2.5, "x", b"\x00\xff"),
        "flags": np.array([False, True]),
        "names": np.array(["a", "bc"], dtype=object),
    }
    return [t0, t1]


def replay_dataset():
    h = 12
    pre_pour = np.array([0.5257, 1.3943, -0.1974, -1.9540, -0.7723, 0.2825, 0.0])
    q = pre_pour + 0.01 * np.arange(h)[:, None]
    return [{
        "observations": q.astype(np.float32),
        "actions": (q + 0.005).astype(np.float32),
        "rewards": np.linspace(0, 100, h).astype(np.float32),
        "cam0c": ["../sim/pour_frame.jpg"] * h,
    }]


def evil_pickle():
    """[{"observations": os.system("touch MARKER")}] naming the global os.system itself
    (pickle.dump would write posix.system on Linux)."""

    class Evil:
        def __reduce__(self):
            return (os.system, ("touch " + EVIL_MARKER,))

    data = pickle.dumps([{"observations": Evil()}], protocol=2)
    assert data.count(b"cposix\nsystem\n") == 1, data
    return data.replace(b"cposix\nsystem\n", b"cos\nsystem\n")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=os.path.join(REPO, "tests", "data", "toto"))
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    data = dataset()
    for protocol in (2, 4, 5):
        path = os.path.join(args.out, f"toto_p{protocol}.pkl")
        with open(path, "wb") as f:
            pickle.dump(data, f, protocol=protocol)
        print(path, os.path.getsize(path), "bytes")
    path = os.path.join(args.out, "toto_replay.pkl")
    with open(path, "wb") as f:
        pickle.dump(replay_dataset(), f, protocol=4)
    print(path, os.path.getsize(path), "bytes")
    path = os.path.join(args.out, "evil_os_system.pkl")
    with open(path, "wb") as f:
        f.write(evil_pickle())
    print(path, os.path.getsize(path), "bytes")

    # The Python reference reads them all.
    sys.path.insert(0, os.path.join(REPO, "model", "python"))
    from train import demos
    for protocol in (2, 4, 5):
        trajs = demos.load_toto_pickle(os.path.join(args.out, f"toto_p{protocol}.pkl"))
        assert [t.length for t in trajs] == [3, 2]
        assert trajs[1].embeddings.shape == (2, 4)
    assert demos.load_toto_pickle(os.path.join(args.out, "toto_replay.pkl"))[0].length == 12
    try:
        demos.load_toto_pickle(os.path.join(args.out, "evil_os_system.pkl"))
        raise AssertionError("demos.py read the hostile pickle")
    except demos.DemoError as e:
        print("demos.py:", e)


if __name__ == "__main__":
    main()
