#!/usr/bin/env python3
"""Converts TOTO's trajectory pickle to the simulation's dataset layout, the one format the C++
side reads (`diffclone_robot replay --dataset DIR`) and one the training code reads
(`--demos DIR`); docs/simulation.md, "Demonstrations".

The pickle is read by demos.py's restricted unpickler (numpy arrays and plain containers
only): a hostile file is refused without running anything. Nothing in C++ reads pickles.

Per trajectory i of the pickle, OUT/toto_NNNNN/ holds:
  joint_positions.npy  float32 [H, joint_dim]   observations[:, :joint_dim]
  joint_targets.npy    float32 [H, action_dim]  actions
  rewards.npy          float32 [H]              rewards
  frames/NNNNNN.jpg    step t's cam0c image (every step: frame_every is 1). JPEG files are
                       copied byte for byte (or symlinked, --symlink-frames); other images are
                       re-encoded as JPEG (--jpeg-quality)
  embeddings.npy       float32 [H, E]           embeddings, when the pickle has them
and OUT/dataset.json indexes them (format diffclone-sim-demonstrations, version 1).

embeddings.npy and a trajectory without frames/ (no cam0c, or --no-frames) are the two parts
of the layout that only converted datasets use; both readers take them (replay then sends the
embeddings instead of images). What the layout has no place for is dropped: observation
columns beyond --joint-dim and any other keys of a trajectory's dict. TOTO has no counterpart
of the simulation's seed, tank_position and terminated.npy, so they are left out; neither
reader needs them.

  /usr/bin/python3 model/python/train/toto_to_sim.py data.pkl --out data_sim
  build/client/robot/diffclone_robot replay --server HOST:PORT --dataset data_sim

Exit status: 0 on success, 1 if the pickle or an image cannot be converted (the message names
the file and the trajectory), 2 for bad arguments.
"""
import argparse
import json
import os
import shutil
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from train import demos  # noqa: E402

INDEX_FORMAT = "diffclone-sim-demonstrations"
JPEG_MAGIC = b"\xff\xd8\xff"


def parse_args(argv):
    p = argparse.ArgumentParser(prog="toto_to_sim.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("pickle", help="TOTO's pickle: a list of trajectory dicts")
    p.add_argument("--out", required=True,
                   help="the dataset folder to create (it must not exist, or be empty)")
    p.add_argument("--joint-dim", type=int, default=7,
                   help="how many leading observation columns are joint positions (default 7)")
    p.add_argument("--image-root",
                   help="where relative cam0c paths start (default: the pickle's folder)")
    frames = p.add_mutually_exclusive_group()
    frames.add_argument("--no-frames", action="store_true",
                        help="write no frames, only the arrays (and embeddings)")
    frames.add_argument("--symlink-frames", action="store_true",
                        help="link JPEG frames to their cam0c files instead of copying them")
    p.add_argument("--jpeg-quality", type=int, default=95,
                   help="quality for images that are not JPEG already (default 95)")
    args = p.parse_args(argv)
    if args.joint_dim < 0:
        p.error(f"--joint-dim must be >= 0, not {args.joint_dim}")
    if not 1 <= args.jpeg_quality <= 100:
        p.error(f"--jpeg-quality must be in [1, 100], not {args.jpeg_quality}")
    return args


def write_frame(source, dest, where, args):
    """cam0c's image `source` as the JPEG `dest`."""
    try:
        with open(source, "rb") as f:
            is_jpeg = f.read(3) == JPEG_MAGIC
        if is_jpeg and args.symlink_frames:
            os.symlink(os.path.abspath(source), dest)
        elif is_jpeg:
            shutil.copyfile(source, dest)
        else:
            from PIL import Image
            with Image.open(source) as image:
                image.convert("RGB").save(dest, "JPEG", quality=args.jpeg_quality)
    except OSError as e:  # PIL's "cannot identify image file" is an OSError too.
        raise demos.DemoError(f"{where}: {source}: cannot convert the image: {e}") from None


def write_trajectory(traj, directory, args):
    """One trajectory's folder; returns its dataset.json entry."""
    os.makedirs(directory)
    np.save(os.path.join(directory, "joint_positions.npy"), np.ascontiguousarray(traj.joints))
    np.save(os.path.join(directory, "joint_targets.npy"), np.ascontiguousarray(traj.actions))
    np.save(os.path.join(directory, "rewards.npy"), np.ascontiguousarray(traj.rewards))
    if traj.embeddings is not None:
        np.save(os.path.join(directory, "embeddings.npy"), np.ascontiguousarray(traj.embeddings))
    frames = 0
    if traj.frame_paths and not args.no_frames:
        os.makedirs(os.path.join(directory, "frames"))
        for step, source in zip(traj.frame_steps, traj.frame_paths):
            dest = os.path.join(directory, "frames", "%06d.jpg" % step)
            write_frame(source, dest, f"{args.pickle}: trajectory {traj.name} step {step}", args)
            frames += 1
    return {"dir": traj.name, "length": traj.length, "final_reward": traj.final_reward,
            "frames": frames}


def convert(args):
    """Writes the dataset into a temporary folder beside --out, then renames it, so a failed
    conversion leaves nothing half-written."""
    trajs = demos.load_toto_pickle(args.pickle, joint_dim=args.joint_dim,
                                   image_root=args.image_root)
    action_dims = sorted({t.actions.shape[1] for t in trajs})
    if len(action_dims) != 1:
        raise demos.DemoError(f"{args.pickle}: the trajectories' actions have {action_dims} "
                              "columns; a dataset has one action_dim")
    out = os.path.abspath(args.out)
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise demos.DemoError(f"{args.out}: exists and is not an empty folder")
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    work = tempfile.mkdtemp(prefix=".toto_to_sim-", dir=parent)
    try:
        entries = [write_trajectory(t, os.path.join(work, t.name), args) for t in trajs]
        meta = {
            "format": INDEX_FORMAT, "version": 1,
            "driver": "toto", "source": os.path.abspath(args.pickle),
            "joint_dim": args.joint_dim, "action_dim": int(action_dims[0]),
            "actions": "TOTO's actions", "frame_every": 1, "trajectories": entries,
        }
        with open(os.path.join(work, "dataset.json"), "w", encoding="utf-8") as f:
            f.write(json.dumps(meta, indent=2) + "\n")
        if os.path.isdir(out):
            os.rmdir(out)  # Empty, checked above.
        os.rename(work, out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return trajs, entries


def main(argv=None):
    args = parse_args(argv)
    try:
        trajs, entries = convert(args)
    except (demos.DemoError, OSError) as e:
        print(f"toto_to_sim.py: error: {e}", file=sys.stderr)
        return 1
    blind = sum(1 for t, e in zip(trajs, entries) if e["frames"] == 0 and t.embeddings is None)
    print(f"wrote {len(entries)} trajectories ({sum(e['length'] for e in entries)} steps, "
          f"{sum(e['frames'] for e in entries)} frames) to {args.out}")
    if blind:
        print(f"note: {blind} trajectories have neither frames nor embeddings; replay and "
              "training need one of them", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
