#!/usr/bin/env python3
"""Trains the visual encoder on a dataset's frames, freezes it, and precomputes the embeddings
DiffClone trains on (the paper's recipe: a ResNet trained on the dataset's own images, frozen).

Two objectives:
  --objective moco   MoCo v2 (momentum encoder, a queue of negatives, InfoNCE) on augmented
                     views: self-supervised, as the paper. Works on any dataset.
  --objective tank   supervised: the embedding must predict the tank's position (simulation
                     only; the tank position is privileged state the recorder keeps). For when
                     self-supervised features do not locate the tank well enough.

Either way the script ends with a linear probe: ridge regression from the frozen embedding to
the tank's (x, y) on held-out trajectories, in centimetres, so the choice rests on a number.

Writes OUT/encoder.pth (a plain state dict: torchvision names plus spatial_softmax.*, what
export.py --encoder reads), OUT/embeddings/<trajectory>.npy (one row per frame) and
OUT/encoder_report.json.
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from diffclone_ref import encoders  # noqa: E402
from train import demos as demos_lib  # noqa: E402
from train import images  # noqa: E402

# The tank's spawn range (docs/simulation.md): targets are scaled to about [-1, 1].
TANK_CENTRE = np.array([0.4, 0.0], np.float32)
TANK_SCALE = np.array([0.1, 0.25], np.float32)


def parse_args(argv):
    p = argparse.ArgumentParser(prog="train_encoder.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", required=True, help="a diffclone_sim record directory")
    p.add_argument("--out", required=True)
    p.add_argument("--objective", choices=("moco", "tank"), default="moco")
    p.add_argument("--arch", default="resnet18")
    p.add_argument("--width", type=int, default=32, help="ResNet base width (torchvision: 64)")
    p.add_argument("--keypoints", type=int, default=32, help="spatial-softmax keypoints (2 values each)")
    p.add_argument("--resize", type=int, default=128, help="short side after Resize")
    p.add_argument("--crop", type=int, default=128, help="CenterCrop size")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--frame-stride", type=int, default=1,
                   help="train on every n-th frame of a trajectory (embeddings cover all)")
    p.add_argument("--probe-fraction", type=float, default=0.2,
                   help="trajectories held out for the linear probe")
    p.add_argument("--moco-queue", type=int, default=4096)
    p.add_argument("--moco-momentum", type=float, default=0.99)
    p.add_argument("--moco-temperature", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0)
    return p.parse_args(argv)


def augment(x, gen):
    """MoCo's views, batched on tensors: a random crop of 80-100% rescaled back, colour jitter."""
    b, _, h, w = x.shape
    s = 0.8 + 0.2 * torch.rand(b, generator=gen)
    tx = (1 - s) * (2 * torch.rand(b, generator=gen) - 1)
    ty = (1 - s) * (2 * torch.rand(b, generator=gen) - 1)
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 1, 1], theta[:, 0, 2], theta[:, 1, 2] = s, s, tx, ty
    grid = F.affine_grid(theta, x.shape, align_corners=False)
    x = F.grid_sample(x, grid, align_corners=False, padding_mode="border")
    bright = 1 + 0.4 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5)
    contrast = 1 + 0.4 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    return (x - mean) * contrast + mean * bright


def probe(emb_train, y_train, emb_test, y_test, ridge=1e-3):
    """Ridge regression embedding -> tank (x, y); mean error on the held-out set in cm."""
    def design(e):
        return np.concatenate([e, np.ones((len(e), 1), e.dtype)], 1).astype(np.float64)
    a = design(emb_train)
    w = np.linalg.solve(a.T @ a + ridge * len(a) * np.eye(a.shape[1]), a.T @ y_train)
    err = design(emb_test) @ w - y_test
    return float(np.mean(np.linalg.norm(err, axis=1)) * 100)


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    trajs, _ = demos_lib.load_sim_demos(args.demos)

    t0 = time.time()
    paths = [p for t in trajs for p in t.frame_paths]
    owner = np.concatenate([np.full(len(t.frame_paths), i) for i, t in enumerate(trajs)])
    print(f"{len(trajs)} trajectories, {len(paths)} frames: decoding at {args.crop}x{args.crop}",
          flush=True)
    frames = images.load_frames_uint8(paths, args.resize, args.crop, log_every=5000)
    tank = np.stack([trajs[i].tank_position[:2] for i in owner]).astype(np.float32)
    print(f"decoded in {time.time() - t0:.0f} s", flush=True)

    order = rng.permutation(len(trajs))
    n_probe = max(1, int(round(args.probe_fraction * len(trajs))))
    probe_trajs = set(order[:n_probe].tolist())
    is_probe = np.array([i in probe_trajs for i in owner])
    frame_in_traj = np.concatenate([np.arange(len(t.frame_paths)) for t in trajs])
    train_rows = np.nonzero(~is_probe & (frame_in_traj % args.frame_stride == 0))[0]

    net = encoders.build_spatial_softmax_encoder(args.arch, args.width, args.keypoints)
    dim = 2 * args.keypoints
    if args.objective == "tank":
        head = torch.nn.Linear(dim, 2)
        params = list(net.parameters()) + list(head.parameters())
        target = torch.from_numpy((tank - TANK_CENTRE) / TANK_SCALE)
    else:
        proj = torch.nn.Sequential(torch.nn.Linear(dim, 256), torch.nn.ReLU(), torch.nn.Linear(256, 128))
        key_net = encoders.build_spatial_softmax_encoder(args.arch, args.width, args.keypoints)
        key_proj = torch.nn.Sequential(torch.nn.Linear(dim, 256), torch.nn.ReLU(), torch.nn.Linear(256, 128))
        key_net.load_state_dict(net.state_dict())
        key_proj.load_state_dict(proj.state_dict())
        for p in list(key_net.parameters()) + list(key_proj.parameters()):
            p.requires_grad_(False)
        queue = F.normalize(torch.randn(args.moco_queue, 128, generator=gen), dim=1)
        queue_at = 0
        params = list(net.parameters()) + list(proj.parameters())
    opt = torch.optim.Adam(params, lr=args.lr)
    steps_per_epoch = max(1, len(train_rows) // args.batch_size)
    total = args.epochs * steps_per_epoch
    lr_at = lambda s: 0.5 * (1 + math.cos(math.pi * s / total))  # noqa: E731
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    print(f"{args.objective}: {args.arch} width {args.width}, {args.keypoints} keypoints, "
          f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f}M parameters; "
          f"{len(train_rows)} training frames, {total} steps", flush=True)

    step, t1, losses = 0, time.time(), []
    for epoch in range(args.epochs):
        net.train()
        perm = torch.from_numpy(train_rows)[torch.randperm(len(train_rows), generator=gen)]
        for b in range(steps_per_epoch):
            idx = perm[b * args.batch_size:(b + 1) * args.batch_size]
            x = images.normalize_uint8(frames[idx])
            if args.objective == "tank":
                loss = F.mse_loss(head(net(x)), target[idx])
            else:
                q = F.normalize(proj(net(augment(x, gen))), dim=1)
                with torch.no_grad():
                    m = args.moco_momentum
                    for pk, pq in zip(list(key_net.parameters()) + list(key_proj.parameters()),
                                      list(net.parameters()) + list(proj.parameters())):
                        pk.mul_(m).add_(pq.detach(), alpha=1 - m)
                    k = F.normalize(key_proj(key_net(augment(x, gen))), dim=1)
                logits = torch.cat([(q * k).sum(1, keepdim=True), q @ queue.T], 1)
                loss = F.cross_entropy(logits / args.moco_temperature,
                                       torch.zeros(len(q), dtype=torch.long))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if args.objective == "moco":  # Enqueue the keys after backward used the old queue.
                at = (queue_at + torch.arange(len(k))) % args.moco_queue
                queue[at] = k
                queue_at = int((queue_at + len(k)) % args.moco_queue)
            sched.step()
            step += 1
            losses.append(loss.item())
            if step % 50 == 0 or step == total:
                rate = step / (time.time() - t1)
                print(f"epoch {epoch} step {step}/{total} loss {np.mean(losses[-50:]):.4f} "
                      f"{rate:.2f} steps/s {(total - step) / rate / 60:.1f} min left", flush=True)

    emb = images.embed_frames(net, frames)
    probe_cm = probe(emb[~is_probe], tank[~is_probe], emb[is_probe], tank[is_probe])
    spread_cm = float(np.mean(np.linalg.norm(tank[is_probe] - tank[~is_probe].mean(0), axis=1)) * 100)
    print(f"linear probe, held-out trajectories: tank position error {probe_cm:.2f} cm "
          f"(predicting the mean: {spread_cm:.2f} cm)", flush=True)

    os.makedirs(args.out, exist_ok=True)
    torch.save(net.state_dict(), os.path.join(args.out, "encoder.pth"))
    images.save_embeddings(trajs, emb, os.path.join(args.out, "embeddings"))
    report = {"objective": args.objective, "arch": args.arch, "width": args.width,
              "keypoints": args.keypoints, "resize": args.resize, "crop": args.crop,
              "epochs": args.epochs, "steps": step, "frames": len(paths),
              "train_frames": int(len(train_rows)), "final_loss": float(np.mean(losses[-50:])),
              "probe_tank_error_cm": probe_cm, "probe_baseline_cm": spread_cm,
              "seconds": round(time.time() - t0, 1)}
    with open(os.path.join(args.out, "encoder_report.json"), "w", encoding="utf-8") as f:
        json.dump(report, f, indent=2)
    print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main()
