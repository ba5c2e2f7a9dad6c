"""The demonstration readers: the simulation's recordings and TOTO's pickle, on real files."""
import json
import os
import pickle
import tempfile
import unittest

import numpy as np
from PIL import Image

from train import demos, samples


def write_sim_demos(root, lengths=(5, 3), frame_every=2):
    trajectories = []
    for i, h in enumerate(lengths):
        d = os.path.join(root, f"traj_{i:05d}")
        os.makedirs(os.path.join(d, "frames"))
        q = np.arange(h * 7, dtype=np.float32).reshape(h, 7) + 100 * i
        np.save(os.path.join(d, "joint_positions.npy"), q)
        np.save(os.path.join(d, "joint_targets.npy"), q + 0.5)
        np.save(os.path.join(d, "rewards.npy"), np.linspace(0, 100 * (i == 0), h, dtype=np.float32))
        np.save(os.path.join(d, "terminated.npy"), np.zeros(h, np.uint8))
        for s in range(0, h, frame_every):
            Image.new("RGB", (32, 24), (s, i, 0)).save(os.path.join(d, "frames", "%06d.jpg" % s))
        trajectories.append({"dir": f"traj_{i:05d}", "seed": 10 + i, "length": h,
                             "final_reward": 100.0 * (i == 0), "tank_position": [0.4, 0.1 * i, 0.555],
                             "frames": len(range(0, h, frame_every))})
    meta = {"format": "diffclone-sim-demonstrations", "version": 1, "joint_dim": 7,
            "action_dim": 7, "frame_every": frame_every, "trajectories": trajectories}
    with open(os.path.join(root, "dataset.json"), "w") as f:
        json.dump(meta, f)


class SimDemosTest(unittest.TestCase):
    def test_reads_arrays_frames_and_tank(self):
        with tempfile.TemporaryDirectory() as root:
            write_sim_demos(root)
            trajs, meta = demos.load_sim_demos(root)
            self.assertEqual(len(trajs), 2)
            self.assertEqual(trajs[0].length, 5)
            np.testing.assert_array_equal(trajs[0].frame_steps, [0, 2, 4])
            self.assertTrue(all(os.path.exists(p) for p in trajs[0].frame_paths))
            self.assertEqual(trajs[1].actions[0, 0], 100.5)
            self.assertAlmostEqual(float(trajs[1].tank_position[1]), 0.1, places=6)
            self.assertEqual([t.name for t in demos.filter_by_reward(trajs)], ["traj_00000"])
            self.assertEqual(len(demos.filter_by_reward(trajs, top_k=2)), 2)

    def test_samples_pad_with_the_last_action(self):
        with tempfile.TemporaryDirectory() as root:
            write_sim_demos(root)
            trajs, _ = demos.load_sim_demos(root)
            for t in trajs:
                t.embeddings = np.full((len(t.frame_steps), 3), 7.0, np.float32)
            obs, labels = samples.build_samples(trajs[:1], horizon=4)
            self.assertEqual(obs.shape, (3, 10))
            self.assertEqual(labels.shape, (3, 28))
            chunk = labels[2].reshape(4, 7)  # From step 4 of 5: rows 4, 4, 4, 4.
            np.testing.assert_array_equal(chunk, np.tile(trajs[0].actions[4], (4, 1)))
            np.testing.assert_array_equal(obs[1, :7], trajs[0].joints[2])

    def test_a_wrong_array_is_named(self):
        with tempfile.TemporaryDirectory() as root:
            write_sim_demos(root)
            np.save(os.path.join(root, "traj_00001", "joint_targets.npy"), np.zeros((3, 6), np.float32))
            with self.assertRaisesRegex(demos.DemoError, "traj_00001.*joint_targets.npy"):
                demos.load_sim_demos(root)


class TotoPickleTest(unittest.TestCase):
    def test_reads_trajectories_with_images_or_embeddings(self):
        with tempfile.TemporaryDirectory() as root:
            Image.new("RGB", (8, 8)).save(os.path.join(root, "a.jpg"))
            data = [
                {"observations": np.ones((2, 9)), "actions": np.zeros((2, 7)),
                 "rewards": np.array([0.0, 40.0]), "cam0c": ["a.jpg", "a.jpg"]},
                {"observations": np.ones((3, 7)), "actions": np.zeros((3, 7)),
                 "rewards": np.zeros(3), "embeddings": np.ones((3, 2048))},
            ]
            path = os.path.join(root, "toto.pkl")
            with open(path, "wb") as f:
                pickle.dump(data, f)
            trajs = demos.load_toto_pickle(path)
            self.assertEqual(trajs[0].joints.shape, (2, 7))
            self.assertEqual(trajs[0].frame_paths[0], os.path.join(root, "a.jpg"))
            self.assertEqual(trajs[0].final_reward, 40.0)
            self.assertEqual(trajs[1].embeddings.shape, (3, 2048))
            self.assertEqual(len(demos.filter_by_reward(trajs)), 1)

    def test_a_pickle_that_would_run_code_is_refused(self):
        class Evil:
            def __reduce__(self):
                return (os.system, ("echo owned",))
        with tempfile.TemporaryDirectory() as root:
            path = os.path.join(root, "evil.pkl")
            with open(path, "wb") as f:
                pickle.dump([{"observations": Evil()}], f)
            with self.assertRaisesRegex(demos.DemoError, "refusing to unpickle"):
                demos.load_toto_pickle(path)

    def test_every_pickle_protocol_numpy_writes_reads_the_same(self):
        # The converter's fixtures (tests/data/toto, model/python/tools/make_toto_fixtures.py):
        # the same dataset under protocols 2, 4 and 5.
        root = os.path.join(os.path.dirname(__file__), "..", "..", "..", "tests", "data", "toto")
        loaded = {p: demos.load_toto_pickle(os.path.join(root, f"toto_p{p}.pkl")) for p in (2, 4, 5)}
        for p in (2, 5):
            self.assertEqual(len(loaded[p]), len(loaded[4]))
            for a, b in zip(loaded[p], loaded[4]):
                np.testing.assert_array_equal(a.joints, b.joints)
                np.testing.assert_array_equal(a.actions, b.actions)
                np.testing.assert_array_equal(a.rewards, b.rewards)
                self.assertEqual(a.frame_paths, b.frame_paths)

    def test_missing_keys_are_named(self):
        with tempfile.TemporaryDirectory() as root:
            path = os.path.join(root, "bad.pkl")
            with open(path, "wb") as f:
                pickle.dump([{"observations": np.ones((2, 7)), "rewards": np.zeros(2)}], f)
            with self.assertRaisesRegex(demos.DemoError, "trajectory 0: no 'actions'"):
                demos.load_toto_pickle(path)


if __name__ == "__main__":
    unittest.main()
