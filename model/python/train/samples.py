"""Training samples from trajectories: input = joints and image embedding at step s, label =
actions[s : s + horizon], padded with the last action past the end (the original's rule)."""
import os

import numpy as np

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


def build_samples(trajs, horizon):
    """(obs [N, joint_dim + E], labels [N, horizon * action_dim]) over every frame."""
    obs, labels = [], []
    for t in trajs:
        if t.embeddings is None:
            raise DemoError(f"{t.name}: no embeddings (run the encoder first)")
        for row, s in enumerate(t.frame_steps):
            obs.append(np.concatenate([t.joints[s], t.embeddings[row]]))
            labels.append(chunk(t.actions, s, horizon).reshape(-1))
    return np.stack(obs).astype(np.float32), np.stack(labels).astype(np.float32)


def mean_std_stats(obs, labels, min_std=1e-3):
    """The normalizer: per-dimension mean and std, std floored so constant inputs stay finite."""
    return {"inp_mean": obs.mean(0), "inp_std": np.maximum(obs.std(0), min_std),
            "out_mean": labels.mean(0), "out_std": np.maximum(labels.std(0), min_std)}
