"""What the training scripts share: the data and recipe flags, loading the samples, the
learning-rate schedule and the loss plot."""
import math

from . import demos as demos_lib
from . import samples as samples_lib


def add_data_args(p):
    """--demos/--toto, --embeddings, --out, --horizon, --execute-steps, reward filtering,
    --val-fraction, --seed, --threads."""
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--demos", help="a diffclone_sim record directory")
    src.add_argument("--toto", help="TOTO's trajectory pickle (with embeddings, or see --embeddings)")
    p.add_argument("--embeddings", help="embeddings directory from train_encoder.py "
                   "(TRAJ.npy per trajectory, one row per frame); TOTO pickles may carry their own")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--execute-steps", type=int, default=8)
    p.add_argument("--min-reward", type=float, default=0.0,
                   help="keep trajectories whose final reward is above this (default 0)")
    p.add_argument("--top-k", type=int, help="keep the top-k trajectories by final reward instead")
    p.add_argument("--val-fraction", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all CPUs)")


def add_optim_args(p):
    """The paper's optimisation recipe: epochs, batch 128, Adam 1e-4 / 1e-6, 500 warm-up steps."""
    p.add_argument("--epochs", type=int, default=80)
    p.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (0: no cap)")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--weight-decay", type=float, default=1e-6)
    p.add_argument("--warmup-steps", type=int, default=500)
    p.add_argument("--log-every", type=int, default=50)


def load_samples(args):
    """(kept trajectories, all of them, obs [N, joint_dim + E], labels [N, horizon * A])."""
    if args.demos:
        trajs, _ = demos_lib.load_sim_demos(args.demos)
    else:
        trajs = demos_lib.load_toto_pickle(args.toto)
    if args.embeddings:
        samples_lib.attach_embeddings(trajs, args.embeddings)
    kept = demos_lib.filter_by_reward(trajs, args.min_reward, args.top_k)
    if not kept:
        raise demos_lib.DemoError(f"no trajectory has a final reward above {args.min_reward}")
    obs, labels = samples_lib.build_samples(kept, args.horizon)
    return kept, trajs, obs, labels


def cosine_with_warmup(step, total, warmup):
    """The learning-rate factor: linear warm-up, then a cosine down to 0 at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def plot_losses(log, path, title, ylabel):
    """log["train"], log["val"]: lists of (step, loss) -> a PNG with a log-scale loss axis."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot([s for s, _ in log["train"]], [v for _, v in log["train"]], label="train", lw=1)
    if log["val"]:
        ax.plot([s for s, _ in log["val"]], [v for _, v in log["val"]], "o-", label="validation")
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def fit(model, opt, lr_sched, loss_on, train_idx, args, total, validate=None):
    """The epoch loop the trainers share: shuffled batches of args.batch_size from train_idx
    until `total` steps, the running loss logged every args.log_every steps with the rate and
    the time left, and `validate()` (the mean validation loss, or None to skip) after each
    epoch. Returns (log {"train": [(step, loss)], "val": [(step, loss)]}, epochs, seconds)."""
    import time

    import numpy as np
    import torch

    log = {"train": [], "val": []}
    train_t = torch.from_numpy(train_idx)
    steps_per_epoch = max(1, len(train_idx) // args.batch_size)
    step, epoch, t0, running = 0, 0, time.time(), []
    while step < total:
        perm = train_t[torch.randperm(len(train_t))]
        model.train()
        for b in range(steps_per_epoch):
            if step >= total:
                break
            loss = loss_on(perm[b * args.batch_size:(b + 1) * args.batch_size])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            lr_sched.step()
            step += 1
            running.append(loss.item())
            if step % args.log_every == 0 or step == total:
                mean = float(np.mean(running))
                running = []
                log["train"].append((step, mean))
                rate = step / (time.time() - t0)
                print(f"epoch {epoch} step {step}/{total} loss {mean:.4f} "
                      f"lr {lr_sched.get_last_lr()[0]:.2e} {rate:.1f} steps/s "
                      f"{(total - step) / rate / 60:.1f} min left", flush=True)
        epoch += 1
        if validate is not None:
            model.eval()
            with torch.no_grad():
                val = validate()
            if val is not None:
                log["val"].append((step, float(val)))
                print(f"epoch {epoch - 1} validation loss {val:.4f}", flush=True)
    return log, epoch, time.time() - t0
