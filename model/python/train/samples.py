"""Training samples from trajectories: input = joints and image embedding at step s, label =
actions[s : s + horizon], padded with the last action past the end (the original's rule; a
recording cut short keeps only the frames whose chunk it holds whole, `whole_chunks`)."""
import os

import numpy as np

from diffclone_ref.pipeline import DCT_LAYOUTS, RELATIVE_LAYOUTS, dct_matrix

from .demos import DemoError


def attach_embeddings(trajs, directory):
    """Reads DIR/<trajectory name>.npy (one row per frame) into each trajectory."""
    for t in trajs:
        path = os.path.join(directory, t.name + ".npy")
        try:
            e = np.load(path, allow_pickle=False)
        except OSError as err:
            raise DemoError(f"{path}: cannot read the embeddings: {err}") from None
        if e.ndim != 2 or len(e) != len(t.frame_steps):
            raise DemoError(f"{path}: {list(e.shape)} for {len(t.frame_steps)} frames")
        t.embeddings = e.astype(np.float32)


def chunk(actions, s, horizon):
    idx = np.minimum(np.arange(s, s + horizon), len(actions) - 1)
    return actions[idx]


def _sampled_frames(t, horizon, whole_chunks):
    """(frame number, step) of each of t's samples: every frame, or with `whole_chunks` only
    those whose chunk ends inside the recording (a recording cut short is not an episode's
    end, so padding its chunks with the last action would teach a stop that never happened)."""
    return [(row, s) for row, s in enumerate(t.frame_steps)
            if not whole_chunks or s + horizon <= len(t.actions)]


def build_samples(trajs, horizon, whole_chunks=False):
    """(obs [N, joint_dim + E], labels [N, horizon * action_dim]) over every frame (with
    `whole_chunks`, every frame whose chunk the recording holds whole)."""
    obs, labels = [], []
    for t in trajs:
        if t.embeddings is None:
            raise DemoError(f"{t.name}: no embeddings (run the encoder first)")
        for row, s in _sampled_frames(t, horizon, whole_chunks):
            obs.append(np.concatenate([t.joints[s], t.embeddings[row]]))
            labels.append(chunk(t.actions, s, horizon).reshape(-1))
    if not obs:
        raise DemoError(f"no frame of {len(trajs)} trajectories has a whole {horizon}-step chunk"
                        if whole_chunks else f"{len(trajs)} trajectories have no frames")
    return np.stack(obs).astype(np.float32), np.stack(labels).astype(np.float32)


def frame_rows(trajs, horizon=None, whole_chunks=False):
    """Each sample's frame number within its trajectory, in the order of build_samples given
    the same horizon and whole_chunks (horizon only matters, and is needed, with whole_chunks)."""
    if whole_chunks and horizon is None:
        raise ValueError("frame_rows: whole_chunks needs the horizon")
    return np.array([row for t in trajs for row, _ in _sampled_frames(t, horizon, whole_chunks)],
                    np.int64)


def with_starts_repeated(train_idx, rows, start_frames, weight):
    """train_idx with every sample among a trajectory's first `start_frames` frames listed
    `weight` times: an episode's start (the arm still, at its random pose, the chunk's first
    rows at the arm) is one frame in ~185 of a demonstration, and a policy trained on each
    frame once places its first chunk up to 0.47 rad from the arm there."""
    if start_frames <= 0 or weight <= 1:
        return train_idx
    starts = train_idx[rows[train_idx] < start_frames]
    return np.concatenate([train_idx] + [starts] * (weight - 1))


def mean_std_stats(obs, labels, min_std=1e-3):
    """The normalizer: per-dimension mean and std, std floored so constant inputs stay finite."""
    return {"inp_mean": obs.mean(0), "inp_std": np.maximum(obs.std(0), min_std),
            "out_mean": labels.mean(0), "out_std": np.maximum(labels.std(0), min_std)}


def min_max_stats(obs, labels, min_half_range=1e-3):
    """Diffusion Policy's normalization, per dimension, onto [-1, 1], written in the mean/std
    form the weights file holds: mean = the range's middle, std = half its width (floored as
    mean_std_stats floors the std). The sampler's clamp at 1 is then exact: no training label
    lies beyond it."""
    def mid_half(x):
        lo, hi = x.min(0), x.max(0)
        return (hi + lo) / 2, np.maximum((hi - lo) / 2, min_half_range)
    inp_mid, inp_half = mid_half(obs)
    out_mid, out_half = mid_half(labels)
    return {"inp_mean": inp_mid, "inp_std": inp_half, "out_mean": out_mid, "out_std": out_half}


def with_joint_inputs_scaled(stats, joint_dim, scale):
    """stats with the first joint_dim inputs' std divided by `scale`: their normalized values
    (obs - inp_mean) / inp_std are `scale` times larger, a larger share of the U-Net's
    conditioning against the image embedding. The weights file carries the stats, so the
    server applies the same scaling. scale 1: stats unchanged (the same object)."""
    if scale == 1.0:
        return stats
    out = dict(stats)
    out["inp_std"] = np.array(stats["inp_std"], copy=True)
    out["inp_std"][:joint_dim] = out["inp_std"][:joint_dim] / scale
    return out


def shift_directions(stats, layout, horizon, joint_dim, action_dim):
    """What moving the arm by 1 rad on joint j, and the whole chunk with it, does to a sample in
    the normalized space the U-Net sees: (obs_shift [joint_dim, obs_dim], label_shift
    [joint_dim, horizon * action_dim]), both linear in the move. Start-shift augmentation adds
    delta @ these: the same image with joints and chunk moved together, so the chunk's place
    at the arm can only be read from the joints. Actions past joint_dim (a gripper) stay;
    with a layout relative to the joints the label does not change at all."""
    obs_dim = len(stats["inp_std"])
    moves = np.zeros((joint_dim, obs_dim))
    moves[:, :joint_dim] = np.eye(joint_dim)
    chunks = np.zeros((joint_dim, horizon, action_dim))
    for j in range(min(joint_dim, action_dim)):
        chunks[j, :, j] = 1.0
    labels = to_layout(chunks.reshape(joint_dim, -1), moves, layout, horizon)
    return ((moves / np.asarray(stats["inp_std"], np.float64)).astype(np.float32),
            (labels / np.asarray(stats["out_std"], np.float64)).astype(np.float32))


def shift_amplitudes(joints, rad):
    """Per joint, how far start-shift augmentation may move it: `rad`, but never more than a
    quarter of the joint's range in the data (joints [N, joint_dim]), so a joint that never
    moves (a wrist held at 0) is never moved onto values no observation has."""
    return np.minimum(rad, (joints.max(0) - joints.min(0)) / 4).astype(np.float32)


def to_layout(labels, obs, layout, horizon):
    """Labels [N, horizon * A] of absolute joint targets -> what a model of layout.actions
    `layout` learns (pipeline.to_targets undoes it): relative to the observed joints obs[:, :A]
    for the relative layouts, then as increments or DCT-II coefficients."""
    if layout in RELATIVE_LAYOUTS:
        labels = relative_to_joints(labels, obs, horizon)
    if layout == "increments":
        return to_increments(labels, horizon)
    if layout in DCT_LAYOUTS:
        return to_dct(labels, horizon)
    return labels


def to_increments(labels, horizon):
    """Labels [N, horizon * A] of joint targets -> row 0 the target, row r > 0 the step from
    row r - 1: a chunk's rows are then small numbers whose errors are its jitter, and its
    start stays anchored to where the arm should be."""
    chunks = labels.reshape(len(labels), horizon, -1)
    out = chunks.copy()
    out[:, 1:] = chunks[:, 1:] - chunks[:, :-1]
    return out.reshape(len(labels), -1)


def relative_to_joints(labels, obs, horizon):
    """Labels [N, horizon * A] of absolute joint targets -> each minus the sample's observed
    joint positions (obs[:, :A]): the chunk as motion from where the arm is."""
    a = labels.shape[1] // horizon
    return labels - np.tile(obs[:, :a], (1, horizon))


def to_dct(labels, horizon):
    """Labels [N, horizon * A] of joint targets -> row k the k-th DCT-II coefficient of each
    action dimension's rows (orthonormal: pipeline.to_targets inverts it). Normalized per
    coefficient, a fast coefficient's error is then as small as the data's fast motion, where
    row by row every row's error is as large as the whole motion's range."""
    chunks = labels.reshape(len(labels), horizon, -1).astype(np.float64)
    return np.einsum("kr,nra->nka", dct_matrix(horizon), chunks).reshape(len(labels), -1)
