#!/usr/bin/env python3
"""Trains DiffClone's U-Net policy on demonstrations with precomputed image embeddings, with the
paper's recipe (shared spec "Training recipe"): trajectories filtered by final reward, mean/std
normalization, ConditionalUnet1D, DDPM with 100 training timesteps (epsilon, MSE), Adam 1e-4 with
weight decay 1e-6, cosine schedule with warm-up, batch 128, an 80/20 random split, seeded.

Departures, each a flag (the original's setting by default): --normalization minmax
(Diffusion Policy's [-1, 1] range, where the clamp at 1 is exact), --actions relative (targets
relative to the observed joints), increments (row 0 the target, later rows steps), dct (the
rows' DCT-II coefficients, each normalized on its own) or dct_relative (the same, of the targets
relative to the observed joints), --ema-power
(an EMA of the weights, exported instead of them), --prediction sample (the U-Net predicts
the clean chunk, x0, instead of the noise), --start-frames/--start-weight (each trajectory's
first frames drawn more often), --start-demos/--start-embeddings (recordings of many more
episodes' starts, training split only).

Writes the original's checkpoint layout, which model/python/export.py converts to a .bin:
  OUT/Agent.pth         {'epoch', 'optimizer', 'decoder': {inp_mean, inp_std, out_mean, out_std,
                         model.<U-Net keys>}}, with an EMA also 'ema': {model.<U-Net keys>}
                         and 'ema_updates'
  OUT/train_state.pth   the run so far (every --checkpoint-every steps, on --stop-after and on
                         SIGTERM/SIGINT): --resume continues it to the same end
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
from diffclone_ref import pipeline, schedulers, unet as unet_lib  # noqa: E402
from train import common  # noqa: E402
from train import demos as demos_lib  # noqa: E402
from train import samples as samples_lib  # noqa: E402


def parse_args(argv):
    p = argparse.ArgumentParser(prog="train_diffclone.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_data_args(p)
    common.add_optim_args(p)
    common.add_recipe_args(p)
    common.add_start_args(p)
    p.add_argument("--down-dims", default="256,512,1024", help="U-Net widths (DiffClone's default)")
    p.add_argument("--step-embed-dim", type=int, default=256)
    p.add_argument("--kernel-size", type=int, default=5)
    p.add_argument("--n-groups", type=int, default=8)
    p.add_argument("--prediction", choices=("epsilon", "sample"), default="epsilon",
                   help="what the U-Net predicts from a noisy chunk: its noise (epsilon, the "
                   "original's) or the clean chunk itself (sample: x0-prediction; the sampler's "
                   "last step returns the network's output, not a noisy sample minus predicted "
                   "noise)")
    p.add_argument("--actions", choices=pipeline.ACTION_LAYOUTS,
                   default="absolute",
                   help="what the U-Net learns: absolute joint targets (the original); targets "
                   "relative to the observed joint positions (the server adds them back); "
                   "increments: row 0 the target, each later row its step from the one before "
                   "(the server sums them up); dct: the chunk's DCT-II coefficients per "
                   "joint, each normalized on its own (the server transforms them back); or "
                   "dct_relative: the same of the targets relative to the observed joints, so "
                   "a chunk starts where the arm is")
    p.add_argument("--start-frames", type=int, default=0,
                   help="with --start-weight or --start-shift: how many of each trajectory's "
                   "first frames count as its start (0: none)")
    p.add_argument("--start-weight", type=int, default=1,
                   help="draw each training sample among a trajectory's first --start-frames "
                   "frames this many times as often as the others (1: all alike); an epoch "
                   "then has more steps, so a run bounded by --epochs runs longer")
    p.add_argument("--start-shift", type=float, default=0.0, metavar="RAD",
                   help="with --start-frames: each drawn sample among a trajectory's first "
                   "--start-frames frames has, with probability 1/2, its joint inputs and every "
                   "row of its chunk moved together by the same offset per joint, uniform in "
                   "+-RAD (at most a quarter of the joint's range in the data), the image "
                   "unchanged, so that where the first chunk starts can only be read from the "
                   "joints (0: off)")
    p.add_argument("--joint-input-scale", type=float, default=1.0,
                   help="the joint positions' normalized inputs are this many times larger "
                   "(their inp_std divided by it, which the weights file carries): a larger "
                   "share of the conditioning for the joints against the image embedding")
    p.add_argument("--checkpoint-every", type=int, default=500,
                   help="write OUT/train_state.pth every N steps (0: only on stop/signal)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/train_state.pth when it exists")
    p.add_argument("--stop-after", type=int, default=0,
                   help="stop after this many steps, keeping the state for --resume (0: run on)")
    args = p.parse_args(argv)
    common.check_recipe_args(p, args)
    if not (args.joint_input_scale > 0):
        p.error(f"--joint-input-scale {args.joint_input_scale} must be > 0")
    if not (args.start_shift >= 0):
        p.error(f"--start-shift {args.start_shift} must be >= 0")
    if args.start_shift > 0 and args.start_frames == 0:
        p.error("--start-shift needs --start-frames (which frames are a trajectory's start)")
    if args.start_frames < 0 or args.start_weight < 1:
        p.error(f"--start-frames {args.start_frames} must be >= 0 and --start-weight "
                f"{args.start_weight} >= 1")
    return args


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
    n_demo = len(obs)
    order = rng.permutation(n_demo)
    n_val = int(round(args.val_fraction * n_demo))
    val_idx, train_idx = order[:n_val], order[n_val:]
    try:
        obs, labels, train_idx, start_trajs, start_rows = common.with_start_samples(
            args, obs, labels, train_idx)
    except demos_lib.DemoError as e:
        sys.exit(f"train_diffclone.py: {e}")
    rows = np.concatenate([samples_lib.frame_rows(kept), start_rows])
    n = len(obs)
    action_dim = kept[0].actions.shape[1]
    joint_dim = kept[0].joints.shape[1]
    if args.actions in pipeline.RELATIVE_LAYOUTS and action_dim > joint_dim:
        sys.exit(f"train_diffclone.py: --actions {args.actions} needs an action per joint; "
                 f"the actions have {action_dim} values, the joints {joint_dim}")
    labels = samples_lib.to_layout(labels, obs, args.actions, args.horizon).astype(np.float32)
    stats = common.label_stats(args, obs[train_idx], labels[train_idx])
    stats = samples_lib.with_joint_inputs_scaled(stats, joint_dim, args.joint_input_scale)
    # (After the stats: repeating samples draws them more often, not onto another range.)
    distinct = len(train_idx)
    starts_drawn_more = args.start_frames > 0 and args.start_weight > 1
    if starts_drawn_more:
        train_idx = samples_lib.with_starts_repeated(
            train_idx, rows, args.start_frames, args.start_weight)
    obs_n = torch.from_numpy(((obs - stats["inp_mean"]) / stats["inp_std"]).astype(np.float32))
    lab_n = torch.from_numpy(((labels - stats["out_mean"]) / stats["out_std"]).astype(np.float32))
    lab_n = lab_n.reshape(n, args.horizon, action_dim)
    if args.start_shift > 0:
        obs_shift, label_shift = (torch.from_numpy(d) for d in samples_lib.shift_directions(
            stats, args.actions, args.horizon, joint_dim, action_dim))
        shift = torch.from_numpy(samples_lib.shift_amplitudes(obs[train_idx, :joint_dim],
                                                              args.start_shift))
        at_start = torch.from_numpy(rows < args.start_frames)
    print(f"{len(kept)}/{len(trajs)} trajectories kept (final reward > {args.min_reward})"
          + (f" and {len(start_trajs)} start episodes ({n - n_demo} samples)"
             if start_trajs else "")
          + f"; {distinct} training ({len(train_idx)} drawn an epoch) and {n_val} validation "
          f"samples; obs dim {obs.shape[1]}",
          flush=True)

    down_dims = [int(d) for d in args.down_dims.split(",")]
    model = unet_lib.ConditionalUnet1D(
        input_dim=action_dim, global_cond_dim=obs.shape[1],
        diffusion_step_embed_dim=args.step_embed_dim, down_dims=down_dims,
        kernel_size=args.kernel_size, n_groups=args.n_groups, cond_predict_scale=True)
    n_params = sum(p.numel() for p in model.parameters())
    sched = dict(schedulers.DIFFCLONE_SCHEDULER)
    sched["prediction_type"] = args.prediction
    # DiffClone's sampler clamps the predicted x0 to [-1, 1] (diffusers' clip_sample), but its
    # labels are z-scores: a quarter of the pouring labels lie beyond 1, and the clamp cut off
    # every reach further than one standard deviation from the mean. Clamp at the training
    # labels' own range instead; it still stops a diverging sample.
    # (Min-max labels of the training split lie in [-1, 1]; validation ones may lie a little past,
    # and so may --start-shift's moved ones, at a start pose near the edge of a joint's range.)
    sched["clip_sample_range"] = (1.0 if args.normalization == "minmax"
                                  else float(np.ceil(np.abs(lab_n.numpy()).max())))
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

    def loss_on(idx, gen=None, net=model, augment=True):
        x0 = lab_n[idx]
        cond = obs_n[idx]
        if args.start_shift > 0 and augment:
            # Half the start samples moved: the same image, joints and chunk together.
            moved = at_start[idx] & (torch.rand(len(idx), generator=gen) < 0.5)
            delta = (2 * torch.rand(len(idx), joint_dim, generator=gen) - 1) * shift
            delta = delta * moved[:, None]
            cond = cond + delta @ obs_shift
            x0 = x0 + (delta @ label_shift).view_as(x0)
        t = torch.randint(0, n_train_t, (len(idx),), generator=gen)
        eps = torch.randn(x0.shape, generator=gen)
        a = abar[t].view(-1, 1, 1)
        xt = a.sqrt() * x0 + (1 - a).sqrt() * eps
        target = eps if args.prediction == "epsilon" else x0
        return torch.nn.functional.mse_loss(net(xt, t, cond), target)

    def validate(net):
        if not n_val:
            return None
        gen = torch.Generator().manual_seed(1234)  # The same noise each time: comparable.
        vl = [loss_on(torch.from_numpy(val_idx[i:i + 512]), gen, net, augment=False).item() * len(val_idx[i:i + 512])
              for i in range(0, n_val, 512)]
        return sum(vl) / n_val

    ema = common.Ema(model, power=args.ema_power) if args.ema_power > 0 else None
    os.makedirs(args.out, exist_ok=True)
    def write_config(epochs, steps, seconds):
        config = {"agent": {
            "type": "diffusion", "in_dim": int(obs.shape[1]), "out_dim": args.horizon * action_dim,
            "H": args.horizon, "n_obs_steps": 1, "execute_steps": args.execute_steps,
            "actions": args.actions, "normalization": args.normalization,
            "unet": {"down_dims": down_dims, "diffusion_step_embed_dim": args.step_embed_dim,
                     "kernel_size": args.kernel_size, "n_groups": args.n_groups,
                     "cond_predict_scale": True}},
            "scheduler": {k: v for k, v in sched.items()},
            "training": {"epochs": epochs, "steps": steps, "batch_size": args.batch_size,
                         "lr": args.lr, "weight_decay": args.weight_decay,
                         "warmup_steps": args.warmup_steps, "seed": args.seed,
                         "ema_power": args.ema_power, "start_frames": args.start_frames,
                         "start_weight": args.start_weight,
                         "joint_input_scale": args.joint_input_scale,
                         "start_shift": args.start_shift,
                         "start_episodes": len(start_trajs), "start_samples": n - n_demo,
                         "trajectories": len(kept), "samples": n, "seconds": round(seconds, 1)}}
        with open(os.path.join(args.out, "hydra.yaml"), "w", encoding="utf-8") as f:
            yaml.safe_dump(config, f, sort_keys=False)

    # The stats and the config are known before the first step: a state saved mid-run can be
    # exported (snapshot.py). Both are written again, complete, at the end.
    st = {k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in stats.items()}
    with open(os.path.join(args.out, "policy_stats.pkl"), "wb") as f:
        pickle.dump(st, f)
    write_config(0, 0, 0)
    # What decides the run: a saved state of another run is refused rather than continued.
    fingerprint = {k: getattr(args, k) for k in (
        "demos", "toto", "embeddings", "horizon", "min_reward", "top_k", "val_fraction", "seed",
        "epochs", "max_steps", "batch_size", "lr", "weight_decay", "warmup_steps", "down_dims",
        "step_embed_dim", "kernel_size", "n_groups", "normalization", "actions", "ema_power")}
    if args.prediction != "epsilon":  # (States saved before the flag existed stay resumable.)
        fingerprint["prediction"] = args.prediction
    fingerprint["samples"] = n
    if args.joint_input_scale != 1.0:
        fingerprint["joint_input_scale"] = args.joint_input_scale
    if args.start_demos:  # (Only then: older states stay resumable.)
        fingerprint["start_demos"] = args.start_demos
        fingerprint["start_embeddings"] = args.start_embeddings
    if args.start_shift > 0:  # (Only then: older states stay resumable.)
        fingerprint["start_frames"], fingerprint["start_shift"] = args.start_frames, args.start_shift
    if starts_drawn_more:  # (Only then: older states stay resumable.)
        fingerprint["start_frames"], fingerprint["start_weight"] = args.start_frames, args.start_weight
    try:
        log, epoch, elapsed, stopped = common.fit(
            model, opt, lr_sched, loss_on, train_idx, args, total, validate, ema=ema,
            state_path=os.path.join(args.out, "train_state.pth"), fingerprint=fingerprint)
    except common.ResumeError as e:
        sys.exit(f"train_diffclone.py: {e}")
    if stopped:
        return
    log.update({"args": vars(args), "parameters": n_params, "seconds": elapsed})
    step = total  # fit runs every step of the schedule.
    print(f"trained {step} steps in {elapsed / 60:.1f} min", flush=True)

    decoder = {k: v.clone() for k, v in st.items()}
    decoder.update({f"model.{k}": v for k, v in model.state_dict().items()})
    agent = {"epoch": epoch, "optimizer": opt.state_dict(), "decoder": decoder}
    if ema is not None:
        # The original's layout plus the averaged U-Net weights, which export.py prefers.
        agent["ema"] = {f"model.{k}": v for k, v in ema.model.state_dict().items()}
        agent["ema_updates"] = ema.updates  # (A float here would defeat weights-only loading.)
    torch.save(agent, os.path.join(args.out, "Agent.pth"))
    write_config(epoch, step, elapsed)
    with open(os.path.join(args.out, "train_log.json"), "w", encoding="utf-8") as f:
        json.dump(log, f)
    common.plot_losses(log, os.path.join(args.out, "loss.png"), "DiffClone training",
                       "noise-prediction MSE" if args.prediction == "epsilon"
                       else "x0-prediction MSE")
    print(f"wrote {args.out}/Agent.pth, policy_stats.pkl, hydra.yaml, loss.png", flush=True)


if __name__ == "__main__":
    main()
