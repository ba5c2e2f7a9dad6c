#!/usr/bin/env python3
"""Trains the BC baseline (TOTO's, docs/baselines.md) on the same inputs as train_diffclone.py:
an MLP from the normalized observation (joints + image embedding at a frame step) to the
normalized action chunk (actions[s : s + horizon], padded with the last action), ReLU hidden
layers, MSE. Same data handling as DiffClone: trajectories filtered by final reward, mean/std
normalization from the training split, Adam with weight decay, a cosine schedule with warm-up,
an 80/20 random split, seeded; and the same recipe departures where they apply
(--normalization minmax; --ema-power: the EMA's weights are the checkpoint's model;
--start-demos: recordings of more episodes' starts in the training split).

Writes a checkpoint that model/python/export.py --bc converts to a .bin:
  OUT/bc.pth          {'kind': 'bc_mlp', 'hidden_dims', 'joint_dim', 'embedding_dim',
                       'horizon', 'action_dim', 'execute_steps', 'model': state_dict,
                       'stats': {inp_mean, inp_std, out_mean, out_std}, 'epoch', 'training'}
                      (plain ints, strings, lists and tensors: torch.load(weights_only=True))
  OUT/train_log.json, OUT/loss.png

  train_bc.py --demos DEMOS --embeddings EMB --out OUT [--hidden-dims 512,512] [--epochs 80]
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from diffclone_ref import baselines  # noqa: E402
from train import demos as demos_lib  # noqa: E402
from train import common  # noqa: E402


def parse_args(argv):
    p = argparse.ArgumentParser(prog="train_bc.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_data_args(p)
    common.add_optim_args(p)
    common.add_recipe_args(p)
    common.add_start_args(p)
    p.add_argument("--hidden-dims", default="512,512", help="hidden layer widths (default 512,512)")
    args = p.parse_args(argv)
    common.check_recipe_args(p, args)
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    try:
        hidden = [int(d) for d in args.hidden_dims.split(",") if d.strip()]
    except ValueError:
        sys.exit(f"train_bc.py: --hidden-dims {args.hidden_dims!r}: expected integers like 512,512")
    if any(h < 1 for h in hidden) or len(hidden) > baselines.MAX_HIDDEN_LAYERS:
        sys.exit(f"train_bc.py: --hidden-dims: 0 to {baselines.MAX_HIDDEN_LAYERS} positive widths")
    if not 1 <= args.execute_steps <= args.horizon:
        sys.exit(f"train_bc.py: --execute-steps must be in [1, --horizon {args.horizon}]")
    try:
        kept, trajs, obs, labels = common.load_samples(args)
    except demos_lib.DemoError as e:
        sys.exit(f"train_bc.py: {e}")
    joint_dim = kept[0].joints.shape[1]
    action_dim = kept[0].actions.shape[1]
    n_demo = len(obs)
    order = rng.permutation(n_demo)
    n_val = int(round(args.val_fraction * n_demo))
    val_idx, train_idx = order[:n_val], order[n_val:]
    try:
        obs, labels, train_idx, start_trajs, _ = common.with_start_samples(
            args, obs, labels, train_idx)
    except demos_lib.DemoError as e:
        sys.exit(f"train_bc.py: {e}")
    stats = common.label_stats(args, obs[train_idx], labels[train_idx])
    obs_n = torch.from_numpy(((obs - stats["inp_mean"]) / stats["inp_std"]).astype(np.float32))
    lab_n = torch.from_numpy(((labels - stats["out_mean"]) / stats["out_std"]).astype(np.float32))
    print(f"{len(kept)}/{len(trajs)} trajectories kept (final reward > {args.min_reward})"
          + (f" and {len(start_trajs)} start episodes ({len(obs) - n_demo} samples)"
             if start_trajs else "")
          + f"; {len(train_idx)} training and {n_val} validation samples; obs dim {obs.shape[1]} "
          f"(joints {joint_dim} + embedding {obs.shape[1] - joint_dim}), chunk {labels.shape[1]}",
          flush=True)

    model = baselines.BCMlp(obs.shape[1], labels.shape[1], hidden)
    n_params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch = max(1, len(train_idx) // args.batch_size)
    total = args.epochs * steps_per_epoch
    if args.max_steps:
        total = min(total, args.max_steps)
    lr_sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: common.cosine_with_warmup(s, total, args.warmup_steps))
    print(f"MLP {obs.shape[1]} -> {' -> '.join(map(str, hidden + [labels.shape[1]]))}, "
          f"{n_params / 1e6:.2f}M parameters; {total} steps ({steps_per_epoch} per epoch, "
          f"batch {args.batch_size})", flush=True)

    def loss_on(idx, net=model):
        return torch.nn.functional.mse_loss(net(obs_n[idx]), lab_n[idx])

    def validate(net):
        if not n_val:
            return None
        vl = [loss_on(torch.from_numpy(val_idx[i:i + 4096]), net).item() * len(val_idx[i:i + 4096])
              for i in range(0, n_val, 4096)]
        return sum(vl) / n_val

    ema = common.Ema(model, power=args.ema_power) if args.ema_power > 0 else None
    log, epoch, elapsed, _ = common.fit(model, opt, lr_sched, loss_on, train_idx, args, total,
                                        validate, ema=ema)
    if ema is not None:
        model = ema.model  # What is validated, measured and exported.
    log.update({"args": vars(args), "parameters": n_params, "seconds": elapsed})
    step = total  # fit runs every step of the schedule.
    if n_val:  # In the robot's units: what the exported model will get wrong.
        model.eval()
        pred = baselines.bc_predict(model, stats, obs[val_idx]).numpy()
        log["val_rmse_rad"] = float(np.sqrt(np.mean((pred - labels[val_idx]) ** 2)))
        print(f"validation RMSE {log['val_rmse_rad']:.4f} rad over the chunk", flush=True)
    print(f"trained {step} steps in {elapsed / 60:.1f} min", flush=True)

    os.makedirs(args.out, exist_ok=True)
    checkpoint = {
        "kind": baselines.BC_KIND, "hidden_dims": hidden, "joint_dim": int(joint_dim),
        "embedding_dim": int(obs.shape[1] - joint_dim), "horizon": args.horizon,
        "action_dim": int(action_dim), "execute_steps": args.execute_steps,
        "model": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "stats": {k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in stats.items()},
        # Integers only: torch 1.13's weights-only unpickler has no floats (the learning rate,
        # losses and timings are in train_log.json).
        "epoch": epoch,
        "training": {"steps": step, "batch_size": args.batch_size,
                     "warmup_steps": args.warmup_steps, "seed": args.seed,
                     "normalization": args.normalization, "ema_updates": ema.updates if ema else 0,
                     "trajectories": len(kept), "samples": int(len(obs))},
    }
    torch.save(checkpoint, os.path.join(args.out, "bc.pth"))
    with open(os.path.join(args.out, "train_log.json"), "w", encoding="utf-8") as f:
        json.dump(log, f)
    common.plot_losses(log, os.path.join(args.out, "loss.png"), "BC (MLP) training",
                       "normalized action-chunk MSE")
    print(f"wrote {args.out}/bc.pth, train_log.json, loss.png", flush=True)


if __name__ == "__main__":
    main()
