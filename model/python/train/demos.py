"""Demonstration datasets as one in-memory form, from either source the project trains on.

- The simulation's recordings (`diffclone_sim record`, docs/simulation.md "Demonstrations"):
  DIR/dataset.json plus per trajectory joint_positions.npy, joint_targets.npy, rewards.npy,
  terminated.npy and frames/NNNNNN.jpg every `frame_every` steps. Datasets converted to this
  layout (toto_to_sim.py) may add a trajectory's embeddings.npy [frames, E], leave out frames/
  (embeddings only), and have no seed or tank_position.
- TOTO's pickle: a list of trajectory dicts with `observations` [H, >= joint_dim] (the first
  joint_dim columns are the joint positions), `actions` [H, action_dim], `rewards` [H],
  `cam0c` (H image paths, relative to the pickle's folder unless absolute) and optionally
  `embeddings` [H, E] (precomputed, e.g. MoCo features).

The TOTO pickle is read with a restricted unpickler (numpy_pickle.py: numpy arrays and plain
containers only, their state checked): a dataset file never runs code. The C++ side reads only
the simulation's layout; toto_to_sim.py converts a pickle to it.
"""
import dataclasses
import json
import os
import pickle

import numpy as np

from . import numpy_pickle


class DemoError(Exception):
    pass


@dataclasses.dataclass
class Trajectory:
    name: str
    joints: np.ndarray   # [H, joint_dim] float32: the observation before step t.
    actions: np.ndarray  # [H, action_dim] float32: absolute joint targets sent at step t.
    rewards: np.ndarray  # [H] float32: the reward after step t.
    # Steps that have a camera frame, and the frame files (same length).
    frame_steps: np.ndarray
    frame_paths: list
    embeddings: np.ndarray = None  # [len(frame_steps), E] when precomputed.
    tank_position: np.ndarray = None  # [3], simulation only (privileged).
    seed: int = None

    @property
    def length(self):
        return len(self.actions)

    @property
    def final_reward(self):
        return float(self.rewards[-1]) if len(self.rewards) else 0.0


def _npy(path, shape_tail, dtype):
    """The array at `path`, of `dtype` and shape [H, *shape_tail] (any shape if None)."""
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DemoError(f"{path}: cannot read: {e}") from None
    if a.dtype != dtype or (shape_tail is not None and a.shape[1:] != shape_tail):
        tail = ", ..." if shape_tail is None else "".join(", %d" % d for d in shape_tail)
        raise DemoError(f"{path}: expected {dtype} [H{tail}], got {a.dtype} {list(a.shape)}")
    return a


def load_sim_demos(root):
    """The trajectories of a `diffclone_sim record` directory, in dataset.json's order."""
    index = os.path.join(root, "dataset.json")
    try:
        with open(index, "r", encoding="utf-8") as f:
            meta = json.load(f)
    except (OSError, ValueError) as e:
        raise DemoError(f"{index}: cannot read: {e}") from None
    if meta.get("format") != "diffclone-sim-demonstrations" or meta.get("version") != 1:
        raise DemoError(f"{index}: not a diffclone-sim-demonstrations version 1 index")
    jd, ad = int(meta["joint_dim"]), int(meta["action_dim"])
    every = int(meta["frame_every"])
    trajs = []
    for entry in meta["trajectories"]:
        d = os.path.join(root, entry["dir"])
        joints = _npy(os.path.join(d, "joint_positions.npy"), (jd,), np.float32)
        actions = _npy(os.path.join(d, "joint_targets.npy"), (ad,), np.float32)
        rewards = _npy(os.path.join(d, "rewards.npy"), (), np.float32)
        h = int(entry["length"])
        if not (len(joints) == len(actions) == len(rewards) == h):
            raise DemoError(f"{d}: arrays disagree with dataset.json's length {h}")
        steps = np.arange(0, h, every)
        # A converted trajectory with only embeddings has no frames/ folder.
        paths = ([os.path.join(d, "frames", "%06d.jpg" % s) for s in steps]
                 if os.path.isdir(os.path.join(d, "frames")) else [])
        emb = None
        if os.path.exists(os.path.join(d, "embeddings.npy")):
            emb = _npy(os.path.join(d, "embeddings.npy"), None, np.float32)
            if emb.ndim != 2 or len(emb) != len(steps):
                raise DemoError(f"{d}/embeddings.npy: {list(emb.shape)} for {len(steps)} frames")
        # The simulation's privileged state and seed; converted datasets have neither.
        tank, seed = entry.get("tank_position"), entry.get("seed")
        if tank is not None:
            tank = np.asarray(tank, np.float32)
        trajs.append(Trajectory(name=entry["dir"], joints=joints, actions=actions,
                                rewards=rewards, frame_steps=steps, frame_paths=paths,
                                embeddings=emb, tank_position=tank,
                                seed=None if seed is None else int(seed)))
    return trajs, meta


def _floats(t, key, where):
    """np.asarray(t[key], np.float32), or a DemoError naming the key."""
    try:
        return np.asarray(t[key], np.float32)
    except (TypeError, ValueError, OverflowError) as e:
        raise DemoError(f"{where}: '{key}' is not an array of numbers: {e}") from None


def load_toto_pickle(path, joint_dim=7, image_root=None):
    """TOTO's list-of-trajectories pickle (see the module doc)."""
    try:
        with open(path, "rb") as f:
            data = numpy_pickle.load(f)
    except numpy_pickle.UnsafePickleError as e:
        raise DemoError(f"{path}: {e}") from None
    except (OSError, pickle.UnpicklingError, EOFError) as e:
        raise DemoError(f"{path}: cannot read: {e}") from None
    except Exception as e:  # noqa: BLE001
        # A malformed stream can make the allowed globals (numpy's rebuilders) raise anything.
        raise DemoError(f"{path}: cannot read: not a valid pickle "
                        f"({type(e).__name__}: {e})") from None
    if not isinstance(data, list) or not data:
        raise DemoError(f"{path}: expected a non-empty list of trajectory dicts")
    root = image_root or os.path.dirname(os.path.abspath(path))
    trajs = []
    for i, t in enumerate(data):
        where = f"{path}: trajectory {i}"
        if not isinstance(t, dict):
            raise DemoError(f"{where}: not a dict")
        for key in ("observations", "actions", "rewards"):
            if key not in t:
                raise DemoError(f"{where}: no '{key}'")
        obs = _floats(t, "observations", where)
        actions = _floats(t, "actions", where)
        rewards = _floats(t, "rewards", where).reshape(-1)
        if actions.ndim != 2:
            raise DemoError(f"{where}: actions {list(actions.shape)} are not [H, action_dim]")
        h = len(actions)
        if obs.ndim != 2 or obs.shape[1] < joint_dim or len(obs) != h or len(rewards) != h:
            raise DemoError(f"{where}: observations {list(obs.shape)}, actions "
                            f"{list(actions.shape)} and rewards {list(rewards.shape)} disagree")
        emb = t.get("embeddings")
        paths = t.get("cam0c")
        if emb is None and paths is None:
            raise DemoError(f"{where}: neither 'cam0c' image paths nor 'embeddings'")
        if paths is not None:
            if not (isinstance(paths, (list, tuple)) or
                    (isinstance(paths, np.ndarray) and paths.ndim == 1)):
                raise DemoError(f"{where}: 'cam0c' is not a list of image paths")
            if len(paths) != h:
                raise DemoError(f"{where}: {len(paths)} cam0c paths for {h} steps")
            for k, p in enumerate(paths):
                if not isinstance(p, str):
                    raise DemoError(f"{where}: 'cam0c' item {k} is a {type(p).__name__}, "
                                    "not a path")
            paths = [p if os.path.isabs(p) else os.path.join(root, p) for p in map(str, paths)]
        if emb is not None:
            emb = _floats(t, "embeddings", where)
            if emb.ndim != 2 or len(emb) != h:
                raise DemoError(f"{where}: embeddings {list(emb.shape)} for {h} steps")
        trajs.append(Trajectory(name=f"toto_{i:05d}", joints=obs[:, :joint_dim].copy(),
                                actions=actions, rewards=rewards, frame_steps=np.arange(h),
                                frame_paths=paths or [], embeddings=emb))
    return trajs


def filter_by_reward(trajs, min_final_reward=0.0, top_k=None):
    """DiffClone keeps trajectories whose final reward is above `min_final_reward` (> 0), or the
    top_k by final reward."""
    if top_k is not None:
        return sorted(trajs, key=lambda t: -t.final_reward)[:top_k]
    return [t for t in trajs if t.final_reward > min_final_reward]
