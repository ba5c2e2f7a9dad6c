"""What the training scripts share: the data and recipe flags, loading the samples, the
learning-rate schedule and the loss plot."""
import math

import numpy as np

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


def add_recipe_args(p):
    """The recipe departures the DiffClone and BC trainers share: --normalization, --ema-power."""
    p.add_argument("--normalization", choices=("zscore", "minmax"), default="zscore",
                   help="zscore: DiffClone's per-dimension mean/std (for diffusion, the x0 clamp "
                   "at the labels' largest |z|); minmax: Diffusion Policy's per-dimension range "
                   "onto [-1, 1] (the clamp at 1) (default zscore)")
    p.add_argument("--ema-power", type=float, default=0.0,
                   help="keep an EMA of the weights (Diffusion Policy's EMAModel, power 0.75 "
                   "there), exported instead of the raw weights; 0: none (the original)")


def check_recipe_args(p, args):
    if args.ema_power < 0:
        p.error(f"--ema-power {args.ema_power} must be >= 0")
    if len(args.start_demos) != len(args.start_embeddings):
        p.error(f"--start-demos has {len(args.start_demos)} directories, --start-embeddings "
                f"{len(args.start_embeddings)}: give each recording its embeddings")


def add_start_args(p):
    """--start-demos and --start-embeddings (part of the recipe: check_recipe_args checks them)."""
    p.add_argument("--start-demos", nargs="+", default=[], metavar="DIR",
                   help="recordings of episodes' starts only (diffclone_sim record --horizon H "
                   "on seeds of their own): their whole chunks join the training split (not "
                   "the validation split, not filtered by reward), so the policy sees many "
                   "more of the reset's start poses than the demonstrations hold (with "
                   "--start-frames/--start-weight their first frames are drawn more often too)")
    p.add_argument("--start-embeddings", nargs="+", default=[], metavar="DIR",
                   help="each --start-demos recording's embeddings (embed_demos.py with the "
                   "encoder of --embeddings), in the same order")


def label_stats(args, obs, labels):
    """The normalizer of the training split, by --normalization (mean/std form either way)."""
    stats_of = (samples_lib.min_max_stats if args.normalization == "minmax"
                else samples_lib.mean_std_stats)
    return stats_of(obs, labels)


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


def with_start_samples(args, obs, labels, train_idx):
    """The samples of args.start_demos (recordings of episodes' starts, `diffclone_sim record
    --horizon H`, each paired with its embeddings from embed_demos.py) appended to obs and
    labels and to the training split: every frame whose chunk the recording holds whole, none
    filtered by reward (a start has not poured yet). -> (obs, labels, train_idx, the start
    trajectories, their samples' frame numbers); unchanged without --start-demos."""
    if not args.start_demos:
        return obs, labels, train_idx, [], np.zeros(0, np.int64)
    s_obs, s_labels, trajs = [obs], [labels], []
    for demos, emb in zip(args.start_demos, args.start_embeddings):
        t, _ = demos_lib.load_sim_demos(demos)
        samples_lib.attach_embeddings(t, emb)
        try:
            o, l = samples_lib.build_samples(t, args.horizon, whole_chunks=True)
        except demos_lib.DemoError as e:
            raise demos_lib.DemoError(f"{demos}: {e}") from None
        if o.shape[1] != obs.shape[1] or l.shape[1] != labels.shape[1]:
            raise demos_lib.DemoError(
                f"{demos}: samples of {o.shape[1]} inputs and {l.shape[1]} labels; the "
                f"demonstrations' have {obs.shape[1]} and {labels.shape[1]}")
        s_obs.append(o)
        s_labels.append(l)
        trajs += t
    n = len(obs)
    obs, labels = np.concatenate(s_obs), np.concatenate(s_labels)
    train_idx = np.concatenate([train_idx, np.arange(n, len(obs))])
    return obs, labels, train_idx, trajs, samples_lib.frame_rows(trajs, args.horizon,
                                                                 whole_chunks=True)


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


class Ema:
    """An exponential moving average of a model's weights, as Diffusion Policy's EMAModel keeps
    it for every checkpoint it evaluates (raw weights sample noticeably noisier): after update
    k (1-based) the decay is 1 - k^-power (0 for the first update, which copies the weights),
    capped at max_decay. With power 0.75 it averages over about the last 4 k^0.75 / 3 steps
    (some 1,500 at step 10,000)."""

    def __init__(self, model, power=0.75, max_decay=0.9999):
        import copy

        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power, self.max_decay, self.updates = power, max_decay, 0

    def decay(self):
        """The decay the next update uses."""
        k = self.updates + 1
        return 0.0 if k <= 1 else min(self.max_decay, 1.0 - k ** -self.power)

    def update(self, model):
        import torch

        d = self.decay()
        with torch.no_grad():
            for e, p in zip(self.model.parameters(), model.parameters()):
                e.mul_(d).add_(p.detach(), alpha=1.0 - d)
        self.updates += 1

    def state_dict(self):
        return {"model": self.model.state_dict(), "power": self.power,
                "max_decay": self.max_decay, "updates": self.updates}

    def load_state_dict(self, state):
        self.model.load_state_dict(state["model"])
        self.power, self.max_decay = float(state["power"]), float(state["max_decay"])
        self.updates = int(state["updates"])


def fit(model, opt, lr_sched, loss_on, train_idx, args, total, validate=None, ema=None,
        state_path=None, fingerprint=None):
    """The epoch loop the trainers share: shuffled batches of args.batch_size from train_idx
    until `total` steps, the running loss logged every args.log_every steps with the rate and
    the time left, `ema.update(model)` after every step, and `validate()` (the mean validation
    loss, or None to skip) after each epoch, on the EMA weights when there are some.

    Resumable: with `state_path`, everything the rest of the run depends on (weights, EMA,
    optimizer, schedule, the epoch's shuffle and position in it, torch's RNG, the log) is
    written there every args.checkpoint_every steps, when args.stop_after steps are done, and
    on SIGTERM/SIGINT; with args.resume the run continues from it, and ends as the same run
    without the stop would have (bit for bit on one thread). `fingerprint` (the settings that
    decide the run) must match the saved one. Returns (log {"train": [(step, loss)], "val":
    [(step, loss)]}, epochs, seconds, stopped): `stopped` when the run ended before `total`."""
    import os
    import signal
    import time

    import torch

    log = {"train": [], "val": []}
    train_t = torch.from_numpy(train_idx)
    steps_per_epoch = max(1, len(train_idx) // args.batch_size)
    step, epoch, b0, perm, running, spent = 0, 0, 0, None, [], 0.0
    if state_path and getattr(args, "resume", False) and os.path.exists(state_path):
        s = torch.load(state_path, weights_only=False)
        if s["fingerprint"] != fingerprint:
            diff = {k: (s["fingerprint"].get(k), v) for k, v in fingerprint.items()
                    if s["fingerprint"].get(k) != v}
            raise ResumeError(f"{state_path} was written by a different run (saved, now): {diff}")
        model.load_state_dict(s["model"])
        opt.load_state_dict(s["optimizer"])
        lr_sched.load_state_dict(s["lr_sched"])
        if ema is not None:
            ema.load_state_dict(s["ema"])
        step, epoch, b0, perm = s["step"], s["epoch"], s["batch"], s["perm"]
        running, log, spent = s["running"], s["log"], s["seconds"]
        torch.set_rng_state(s["torch_rng"])
        print(f"resumed {state_path} at step {step}/{total} (epoch {epoch})", flush=True)

    def save():
        tmp = f"{state_path}.tmp{os.getpid()}"
        torch.save({"fingerprint": fingerprint, "model": model.state_dict(),
                    "optimizer": opt.state_dict(), "lr_sched": lr_sched.state_dict(),
                    "ema": ema.state_dict() if ema is not None else None, "step": step,
                    "epoch": epoch, "batch": b, "perm": perm, "running": running, "log": log,
                    "seconds": spent + time.time() - t0, "torch_rng": torch.get_rng_state()},
                   tmp)
        os.replace(tmp, state_path)

    interrupted = []
    old = {}
    if state_path:
        for sig in (signal.SIGTERM, signal.SIGINT):
            old[sig] = signal.signal(sig, lambda signum, _: interrupted.append(signum))
    every = getattr(args, "checkpoint_every", 0)
    stop_after = getattr(args, "stop_after", 0)
    t0, start_step, stopped = time.time(), step, False
    try:
        while step < total and not stopped:
            if perm is None:
                perm = train_t[torch.randperm(len(train_t))]
                b0 = 0
            model.train()
            for b in range(b0, steps_per_epoch):
                if step >= total:
                    break
                loss = loss_on(perm[b * args.batch_size:(b + 1) * args.batch_size])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                lr_sched.step()
                if ema is not None:
                    ema.update(model)
                step += 1
                running.append(loss.item())
                if step % args.log_every == 0 or step == total:
                    mean = float(np.mean(running))
                    running = []
                    log["train"].append((step, mean))
                    rate = (step - start_step) / (time.time() - t0)
                    print(f"epoch {epoch} step {step}/{total} loss {mean:.4f} "
                          f"lr {lr_sched.get_last_lr()[0]:.2e} {rate:.1f} steps/s "
                          f"{(total - step) / rate / 60:.1f} min left", flush=True)
                if state_path and (interrupted or step == stop_after or
                                   (every and step % every == 0 and step < total)):
                    b += 1  # The next batch to run.
                    save()
                    if interrupted or step == stop_after:
                        why = f"signal {interrupted[0]}" if interrupted else "--stop-after"
                        print(f"stopped at step {step}/{total} ({why}); {state_path} holds "
                              f"the run: rerun with --resume to continue", flush=True)
                        stopped = True
                        break
            if stopped:
                break
            epoch += 1
            perm = None
            if validate is not None:
                judged = ema.model if ema is not None else model
                judged.eval()
                with torch.no_grad():
                    val = validate(judged)
                if val is not None:
                    log["val"].append((step, float(val)))
                    print(f"epoch {epoch - 1} validation loss {val:.4f}", flush=True)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return log, epoch, spent + time.time() - t0, stopped


class ResumeError(Exception):
    """A saved training state that does not belong to this run."""
