"""The training recipe's parts: the EMA's decay schedule, min-max normalization onto [-1, 1],
and the action representations the server undoes (layout.actions)."""
import unittest

import numpy as np
import torch

from diffclone_ref import pipeline
from train import common, demos, samples


class EmaTest(unittest.TestCase):
    def test_decay_follows_diffusion_policys_schedule(self):
        net = torch.nn.Linear(2, 1)
        ema = common.Ema(net, power=0.75)
        self.assertEqual(ema.decay(), 0.0)  # The first update copies the weights.
        with torch.no_grad():
            net.weight.fill_(1.0)
        ema.update(net)
        self.assertTrue(torch.equal(ema.model.weight, net.weight))
        self.assertAlmostEqual(ema.decay(), 1 - 2 ** -0.75)
        with torch.no_grad():
            net.weight.fill_(3.0)
        ema.update(net)
        d = 1 - 2 ** -0.75
        self.assertTrue(torch.allclose(ema.model.weight, torch.full_like(net.weight, d + 3 * (1 - d))))
        ema.updates = 10 ** 9
        self.assertEqual(ema.decay(), 0.9999)  # Capped.

    def test_state_round_trips(self):
        net = torch.nn.Linear(3, 2)
        ema = common.Ema(net)
        ema.update(net)
        other = common.Ema(torch.nn.Linear(3, 2))
        other.load_state_dict(ema.state_dict())
        self.assertEqual(other.updates, 1)
        self.assertTrue(torch.equal(other.model.bias, net.bias))


class ActionsTest(unittest.TestCase):
    def setUp(self):
        rng = np.random.default_rng(0)
        self.obs = rng.normal(size=(6, 9)).astype(np.float32)
        self.labels = rng.normal(size=(6, 4 * 7)).astype(np.float32)  # horizon 4, 7 joints

    def test_min_max_maps_every_dimension_onto_minus_one_one(self):
        st = samples.min_max_stats(self.obs, self.labels)
        z = (self.labels - st["out_mean"]) / st["out_std"]
        np.testing.assert_allclose(z.min(0), -1, atol=1e-6)
        np.testing.assert_allclose(z.max(0), 1, atol=1e-6)

    def test_each_representation_comes_back_as_targets(self):
        """What the trainer learns, turned back by the reference pipeline's rule (the server's
        is model/normalizer.cc), is the targets again."""
        want = self.labels.reshape(6, 4, 7)
        obs = torch.from_numpy(self.obs)
        for actions in pipeline.ACTION_LAYOUTS:
            learned = samples.to_layout(self.labels, self.obs, actions, 4)
            got = pipeline.to_targets(torch.from_numpy(learned.reshape(6, 4, 7)), obs, actions)
            np.testing.assert_allclose(got.numpy(), want, atol=1e-5, err_msg=actions)


class DctTest(unittest.TestCase):
    def test_the_basis_is_orthonormal_and_row_zero_is_the_mean(self):
        d = pipeline.dct_matrix(16)
        np.testing.assert_allclose(d @ d.T, np.eye(16), atol=1e-12)
        rows = np.tile(np.linspace(-1, 2, 7), (16, 1)).reshape(1, -1)  # A chunk that stands still
        c = samples.to_dct(rows, 16).reshape(16, 7)
        np.testing.assert_allclose(c[0], 4 * rows[0, :7], atol=1e-12)  # sqrt(16) * the row
        np.testing.assert_allclose(c[1:], 0, atol=1e-12)
        ramp = np.repeat(np.arange(16.0)[:, None], 7, axis=1).reshape(1, -1)  # Smooth motion
        c = samples.to_dct(ramp, 16).reshape(16, 7)[:, 0]
        # ... lives in the slow coefficients: under 1% of its motion past the fourth.
        self.assertLess((c[4:] ** 2).sum(), 0.01 * (c[1:] ** 2).sum())


class StartsTest(unittest.TestCase):
    class Traj:
        def __init__(self, frames):
            self.frame_steps = list(range(0, 4 * frames, 4))

    def test_a_trajectorys_first_frames_are_drawn_weight_times(self):
        trajs = [self.Traj(5), self.Traj(3)]
        rows = samples.frame_rows(trajs)
        np.testing.assert_array_equal(rows, [0, 1, 2, 3, 4, 0, 1, 2])
        train_idx = np.array([7, 0, 3, 5, 1])  # 0, 1, 5 start frames at start_frames=2
        got = samples.with_starts_repeated(train_idx, rows, start_frames=2, weight=3)
        counts = np.bincount(got, minlength=8)
        np.testing.assert_array_equal(counts, [3, 3, 0, 1, 0, 3, 0, 1])
        np.testing.assert_array_equal(got[:5], train_idx)  # The split's own samples first.
        # Off by default: the same array, nothing added.
        self.assertIs(samples.with_starts_repeated(train_idx, rows, 0, 3), train_idx)
        self.assertIs(samples.with_starts_repeated(train_idx, rows, 2, 1), train_idx)

    def test_a_recording_cut_short_keeps_only_its_whole_chunks(self):
        # A start recording (record --horizon 10) ends mid-episode: its last frame's chunk would
        # need steps 8-11, and padding them with step 9's target would teach a stop.
        steps = 10
        t = demos.Trajectory(
            name="start", joints=np.arange(steps * 7, dtype=np.float32).reshape(steps, 7),
            actions=100 + np.arange(steps * 7, dtype=np.float32).reshape(steps, 7),
            rewards=np.zeros(steps, np.float32), frame_steps=np.array([0, 4, 8]),
            frame_paths=[], embeddings=np.array([[1.0], [2.0], [3.0]], np.float32))
        obs, labels = samples.build_samples([t], horizon=4, whole_chunks=True)
        self.assertEqual(obs.shape, (2, 8))
        np.testing.assert_array_equal(obs[:, 7], [1.0, 2.0])  # Frames 0 and 1's embeddings.
        np.testing.assert_array_equal(obs[1, :7], t.joints[4])
        np.testing.assert_array_equal(labels[1], t.actions[4:8].reshape(-1))
        np.testing.assert_array_equal(samples.frame_rows([t], 4, whole_chunks=True), [0, 1])
        # A whole episode pads (the original's rule), every frame a sample.
        obs, labels = samples.build_samples([t], horizon=4)
        self.assertEqual(len(obs), 3)
        np.testing.assert_array_equal(labels[2], t.actions[[8, 9, 9, 9]].reshape(-1))
        with self.assertRaisesRegex(demos.DemoError, "whole 16-step chunk"):
            samples.build_samples([t], horizon=16, whole_chunks=True)


class JointInputScaleTest(unittest.TestCase):
    def test_the_joints_normalized_inputs_grow_by_the_scale(self):
        obs = np.random.default_rng(0).normal(size=(50, 9)).astype(np.float32)
        stats = samples.min_max_stats(obs, obs[:, :4])
        scaled = samples.with_joint_inputs_scaled(stats, joint_dim=7, scale=8.0)
        before = (obs - stats["inp_mean"]) / stats["inp_std"]
        after = (obs - scaled["inp_mean"]) / scaled["inp_std"]
        np.testing.assert_allclose(after[:, :7], 8 * before[:, :7], rtol=1e-6)
        np.testing.assert_array_equal(after[:, 7:], before[:, 7:])  # The embedding's: as before.
        np.testing.assert_array_equal(scaled["out_std"], stats["out_std"])
        self.assertFalse(np.shares_memory(scaled["inp_std"], stats["inp_std"]))
        self.assertIs(samples.with_joint_inputs_scaled(stats, 7, 1.0), stats)


class StartShiftTest(unittest.TestCase):
    def test_a_shift_moves_the_joints_and_every_target_of_the_chunk_together(self):
        self.check_shift(joints=3, actions=3, stats_of=samples.min_max_stats, scale=1.0)
        # A gripper action past the joints stays (relative layouts need an action per joint and
        # none past them); z-scores; joint inputs scaled up.
        self.check_shift(joints=3, actions=4, stats_of=samples.mean_std_stats, scale=8.0)

    def check_shift(self, joints, actions, stats_of, scale):
        rng = np.random.default_rng(1)
        horizon, emb = 6, 2
        targets = rng.normal(size=(40, horizon * actions))
        obs = np.concatenate([targets[:, :joints] + 0.01 * rng.normal(size=(40, joints)),
                              rng.normal(size=(40, emb))], axis=1)
        delta = np.array([0.3, -0.2, 0.1])
        for layout in pipeline.ACTION_LAYOUTS:
            if actions > joints and layout in pipeline.RELATIVE_LAYOUTS:
                continue
            with self.subTest(layout=layout, actions=actions):
                labels = samples.to_layout(targets, obs, layout, horizon)
                stats = samples.with_joint_inputs_scaled(stats_of(obs, labels), joints, scale)
                obs_shift, label_shift = samples.shift_directions(stats, layout, horizon,
                                                                  joints, actions)
                obs_n = (obs - stats["inp_mean"]) / stats["inp_std"] + delta @ obs_shift
                lab_n = (labels - stats["out_mean"]) / stats["out_std"] + delta @ label_shift
                moved_obs = obs_n * stats["inp_std"] + stats["inp_mean"]
                np.testing.assert_allclose(moved_obs[:, :joints], obs[:, :joints] + delta,
                                           atol=1e-5)
                np.testing.assert_allclose(moved_obs[:, joints:], obs[:, joints:], atol=1e-5)
                moved = pipeline.to_targets(
                    torch.from_numpy(lab_n * stats["out_std"] + stats["out_mean"]).reshape(
                        40, horizon, actions), torch.from_numpy(moved_obs), layout)
                want = targets.reshape(40, horizon, actions).copy()
                want[:, :, :joints] += delta
                np.testing.assert_allclose(moved.numpy(), want, atol=1e-5)

    def test_a_joint_that_never_moves_is_never_shifted(self):
        joints = np.array([[0.0, 1.0, 0.0], [2.0, 1.2, 0.0], [1.0, 1.1, 0.0]])
        np.testing.assert_allclose(samples.shift_amplitudes(joints, 0.3), [0.3, 0.05, 0.0])


if __name__ == "__main__":
    unittest.main()
