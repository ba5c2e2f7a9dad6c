#!/usr/bin/env python3
"""Trains DiffClone's U-Net policy on demonstrations with precomputed image embeddings, with the
paper's recipe (shared spec "Training recipe"): trajectories filtered by final reward, mean/std
normalization, ConditionalUnet1D, DDPM with 100 training timesteps (epsilon, MSE), Adam 1e-4 with
weight decay 1e-6, cosine schedule with warm-up, batch 128, an 80/20 random split, seeded.

Writes the original's checkpoint layout, which model/python/export.py converts to a .bin:
  OUT/Agent.pth         {'epoch', 'optimizer', 'decoder': {inp_mean, inp_std, out_mean, out_std,
                         model.<U-Net keys>}}
  OUT/policy_stats.pkl  {inp_mean, inp_std, out_mean, out_std} (torch tensors)
  OUT/hydra.yaml        the run config export.py reads (agent, unet, scheduler)
  OUT/train_log.json, OUT/loss.png

  train_diffclone.py --demos DEMOS --embeddings EMB --out OUT [--epochs 80] [--down-dims 64,128,256]
"""
import argparse
import json
import os
import pickle
import sys

import numpy as np
import torch
import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from diffclone_ref import schedulers, unet as unet_lib  # noqa: E402
from train import common  # noqa: E402
from train import demos as demos_lib  # noqa: E402
from train import samples as samples_lib  # noqa: E402


def parse_args(argv):
    p = argparse.ArgumentParser(prog="train_diffclone.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_data_args(p)
    common.add_optim_args(p)
    p.add_argument("--down-dims", default="256,512,1024", help="U-Net widths (DiffClone's default)")
    p.add_argument("--step-embed-dim", type=int, default=256)
    p.add_argument("--kernel-size", type=int, default=5)
    p.add_argument("--n-groups", type=int, default=8)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    try:
        kept, trajs, obs, labels = common.load_samples(args)
    except demos_lib.DemoError as e:
        sys.exit(f"train_diffclone.py: {e}")
    n = len(obs)
    order = rng.permutation(n)
    n_val = int(round(args.val_fraction * n))
    val_idx, train_idx = order[:n_val], order[n_val:]
    stats = samples_lib.mean_std_stats(obs[train_idx], labels[train_idx])
    obs_n = torch.from_numpy((obs - stats["inp_mean"]) / stats["inp_std"])
    lab_n = torch.from_numpy((labels - stats["out_mean"]) / stats["out_std"])
    action_dim = kept[0].actions.shape[1]
    lab_n = lab_n.reshape(n, args.horizon, action_dim)
    print(f"{len(kept)}/{len(trajs)} trajectories kept (final reward > {args.min_reward}); "
          f"{len(train_idx)} training and {n_val} validation samples; obs dim {obs.shape[1]}",
          flush=True)

    down_dims = [int(d) for d in args.down_dims.split(",")]
    model = unet_lib.ConditionalUnet1D(
        input_dim=action_dim, global_cond_dim=obs.shape[1],
        diffusion_step_embed_dim=args.step_embed_dim, down_dims=down_dims,
        kernel_size=args.kernel_size, n_groups=args.n_groups, cond_predict_scale=True)
    n_params = sum(p.numel() for p in model.parameters())
    sched = dict(schedulers.DIFFCLONE_SCHEDULER)
    # DiffClone's sampler clamps the predicted x0 to [-1, 1] (diffusers' clip_sample), but its
    # labels are z-scores: a quarter of the pouring labels lie beyond 1, and the clamp cut off
    # every reach further than one standard deviation from the mean. Clamp at the training
    # labels' own range instead; it still stops a diverging sample.
    sched["clip_sample_range"] = float(np.ceil(np.abs(lab_n.numpy()).max()))
    abar = schedulers.alphas_cumprod_for(sched).float()
    n_train_t = int(sched["num_train_timesteps"])

    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    steps_per_epoch = max(1, len(train_idx) // args.batch_size)
    total = args.epochs * steps_per_epoch
    if args.max_steps:
        total = min(total, args.max_steps)
    lr_sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: common.cosine_with_warmup(s, total, args.warmup_steps))
    print(f"U-Net {down_dims}, {n_params / 1e6:.2f}M parameters; {total} steps "
          f"({steps_per_epoch} per epoch, batch {args.batch_size})", flush=True)

    def loss_on(idx, gen=None):
        x0 = lab_n[idx]
        cond = obs_n[idx]
        t = torch.randint(0, n_train_t, (len(idx),), generator=gen)
        eps = torch.randn(x0.shape, generator=gen)
        a = abar[t].view(-1, 1, 1)
        xt = a.sqrt() * x0 + (1 - a).sqrt() * eps
        return torch.nn.functional.mse_loss(model(xt, t, cond), eps)

    def validate():
        if not n_val:
            return None
        gen = torch.Generator().manual_seed(1234)  # The same noise each time: comparable.
        vl = [loss_on(torch.from_numpy(val_idx[i:i + 512]), gen).item() * len(val_idx[i:i + 512])
              for i in range(0, n_val, 512)]
        return sum(vl) / n_val

    log, epoch, elapsed = common.fit(model, opt, lr_sched, loss_on, train_idx, args, total,
                                     validate)
    log.update({"args": vars(args), "parameters": n_params, "seconds": elapsed})
    step = total  # fit runs every step of the schedule.
    print(f"trained {step} steps in {elapsed / 60:.1f} min", flush=True)

    os.makedirs(args.out, exist_ok=True)
    st = {k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in stats.items()}
    decoder = {k: v.clone() for k, v in st.items()}
    decoder.update({f"model.{k}": v for k, v in model.state_dict().items()})
    torch.save({"epoch": epoch, "optimizer": opt.state_dict(), "decoder": decoder},
               os.path.join(args.out, "Agent.pth"))
    with open(os.path.join(args.out, "policy_stats.pkl"), "wb") as f:
        pickle.dump(st, f)
    config = {"agent": {
        "type": "diffusion", "in_dim": int(obs.shape[1]), "out_dim": args.horizon * action_dim,
        "H": args.horizon, "n_obs_steps": 1, "execute_steps": args.execute_steps,
        "unet": {"down_dims": down_dims, "diffusion_step_embed_dim": args.step_embed_dim,
                 "kernel_size": args.kernel_size, "n_groups": args.n_groups,
                 "cond_predict_scale": True}},
        "scheduler": {k: v for k, v in sched.items()},
        "training": {"epochs": epoch, "steps": step, "batch_size": args.batch_size,
                     "lr": args.lr, "weight_decay": args.weight_decay,
                     "warmup_steps": args.warmup_steps, "seed": args.seed,
                     "trajectories": len(kept), "samples": n, "seconds": round(elapsed, 1)}}
    with open(os.path.join(args.out, "hydra.yaml"), "w", encoding="utf-8") as f:
        yaml.safe_dump(config, f, sort_keys=False)
    with open(os.path.join(args.out, "train_log.json"), "w", encoding="utf-8") as f:
        json.dump(log, f)
    common.plot_losses(log, os.path.join(args.out, "loss.png"), "DiffClone training",
                       "noise-prediction MSE")
    print(f"wrote {args.out}/Agent.pth, policy_stats.pkl, hydra.yaml, loss.png", flush=True)


if __name__ == "__main__":
    main()
