#!/usr/bin/env python3
"""Embeds a recording's frames with an encoder train_encoder.py has already trained and frozen:
for demonstrations recorded after the encoder (train_diffclone.py --start-demos), which must
be seen through the same encoder as the data it was trained on.

Reads ENCODER/encoder.pth and ENCODER/encoder_report.json (arch, width, keypoints, resize,
crop); writes OUT/<trajectory>.npy, one row per frame, as train_encoder.py's embeddings/.

  embed_demos.py --encoder ENCODER_DIR --demos DEMOS --out OUT [--threads N]
"""
import argparse
import json
import os
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from diffclone_ref import encoders, safe_load  # noqa: E402
from train import demos as demos_lib  # noqa: E402
from train import images  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(prog="embed_demos.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoder", required=True, help="train_encoder.py's output directory")
    p.add_argument("--demos", required=True, help="a diffclone_sim record directory")
    p.add_argument("--out", required=True, help="directory for the <trajectory>.npy files")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all CPUs)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    report_path = os.path.join(args.encoder, "encoder_report.json")
    try:
        with open(report_path, "r", encoding="utf-8") as f:
            report = json.load(f)
        arch, width, keypoints = report["arch"], int(report["width"]), int(report["keypoints"])
        resize, crop = int(report["resize"]), int(report["crop"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        sys.exit(f"embed_demos.py: {report_path}: not train_encoder.py's report: {e}")
    net = encoders.build_spatial_softmax_encoder(arch, width, keypoints)
    net.load_state_dict(safe_load.load_torch_file(os.path.join(args.encoder, "encoder.pth")))
    try:
        trajs, _ = demos_lib.load_sim_demos(args.demos)
    except demos_lib.DemoError as e:
        sys.exit(f"embed_demos.py: {e}")
    paths = [p for t in trajs for p in t.frame_paths]
    if not paths:
        sys.exit(f"embed_demos.py: {args.demos}: no frames to embed")
    t0 = time.time()
    emb = images.embed_frames(net, images.load_frames_uint8(paths, resize, crop, log_every=5000))
    images.save_embeddings(trajs, emb, args.out)
    print(f"embed_demos.py: {len(trajs)} trajectories, {len(paths)} frames embedded into "
          f"{args.out} in {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
