#!/usr/bin/env python3
"""Builds the VINN baseline (docs/baselines.md) from the same inputs as train_diffclone.py:
every frame of the kept trajectories (final reward filter) becomes one key, its image
embedding (raw, not normalized; the joints are not part of the key), with its action chunk
actions[s : s + horizon] (padded with the last action; raw absolute joint targets) as value.
At inference the chunk is sum_i w_i a_i / sum_i w_i over the k nearest keys, with
w_i = exp(-||e - e_i||^2). Nothing is trained.

Before writing, it reports how well k neighbours predict held-out trajectories' chunks (keys
from the other trajectories, --val-fraction of them held out, for each k of --report-k), so k
can be chosen; the written checkpoint uses every kept trajectory.

Writes a checkpoint that model/python/export.py --vinn converts to a .bin:
  OUT/vinn.pth        {'kind': 'vinn', 'k', 'joint_dim', 'embedding_dim', 'horizon',
                       'action_dim', 'execute_steps', 'keys': [N, E], 'values': [N, H * A]}
  OUT/vinn_log.json   the validation report

  build_vinn.py --demos DEMOS --embeddings EMB --out OUT [--k 5]
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from diffclone_ref import baselines  # noqa: E402
from train import common  # noqa: E402
from train import demos as demos_lib  # noqa: E402
from train import samples as samples_lib  # noqa: E402


def parse_args(argv):
    p = argparse.ArgumentParser(prog="build_vinn.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_data_args(p)  # --val-fraction: trajectories held out for the report (0: none).
    p.add_argument("--k", type=int, default=5, help="neighbours averaged (default 5)")
    p.add_argument("--report-k", default="1,3,5,10,20", help="k values the report tries")
    return p.parse_args(argv)


def keys_and_values(trajs, horizon):
    obs, labels = samples_lib.build_samples(trajs, horizon)
    joint_dim = trajs[0].joints.shape[1]
    return np.ascontiguousarray(obs[:, joint_dim:]), labels


def report(kept, args, ks):
    """{k: held-out RMSE (rad)} with keys from the other trajectories."""
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(kept))
    n_val = int(round(args.val_fraction * len(kept)))
    if n_val < 1 or n_val >= len(kept):
        return {}
    val = [kept[i] for i in order[:n_val]]
    train = [kept[i] for i in order[n_val:]]
    keys, values = keys_and_values(train, args.horizon)
    queries, truth = keys_and_values(val, args.horizon)
    out = {}
    for k in ks:
        if k > len(keys):
            continue
        pred = baselines.vinn_predict_batched(keys, values, queries, k)
        out[k] = float(np.sqrt(np.mean((pred - truth) ** 2)))
    # The trivial predictor, for scale: the mean chunk of the training keys.
    out["mean_chunk"] = float(np.sqrt(np.mean((values.mean(0) - truth) ** 2)))
    print(f"held-out report: {n_val} of {len(kept)} trajectories, {len(queries)} queries against "
          f"{len(keys)} keys", flush=True)
    for k, v in out.items():
        print(f"  {'k = ' + str(k) if k != 'mean_chunk' else 'mean chunk':>12}: RMSE {v:.4f} rad",
              flush=True)
    return out


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not 1 <= args.execute_steps <= args.horizon:
        sys.exit(f"build_vinn.py: --execute-steps must be in [1, --horizon {args.horizon}]")
    try:
        ks = [int(k) for k in args.report_k.split(",") if k.strip()]
    except ValueError:
        sys.exit(f"build_vinn.py: --report-k {args.report_k!r}: expected integers like 1,5,10")
    t0 = time.time()
    try:
        kept, trajs, _, _ = common.load_samples(args)
        keys, values = keys_and_values(kept, args.horizon)
    except demos_lib.DemoError as e:
        sys.exit(f"build_vinn.py: {e}")
    if not 1 <= args.k <= min(len(keys), baselines.MAX_VINN_K):
        sys.exit(f"build_vinn.py: --k {args.k} must be in [1, {min(len(keys), baselines.MAX_VINN_K)}]")
    if len(keys) > baselines.MAX_VINN_KEYS:
        sys.exit(f"build_vinn.py: {len(keys)} keys, more than the format's {baselines.MAX_VINN_KEYS}")
    joint_dim = kept[0].joints.shape[1]
    action_dim = kept[0].actions.shape[1]
    print(f"{len(kept)}/{len(trajs)} trajectories kept (final reward > {args.min_reward}); "
          f"{len(keys)} keys of {keys.shape[1]} dims, values of {values.shape[1]} "
          f"(horizon {args.horizon} x {action_dim})", flush=True)
    log = {"args": vars(args), "keys": int(len(keys)), "embedding_dim": int(keys.shape[1])}
    if args.val_fraction > 0:
        log["heldout_rmse_rad"] = {str(k): v for k, v in report(kept, args, ks).items()}

    os.makedirs(args.out, exist_ok=True)
    checkpoint = {
        "kind": baselines.VINN_KIND, "k": args.k, "joint_dim": int(joint_dim),
        "embedding_dim": int(keys.shape[1]), "horizon": args.horizon,
        "action_dim": int(action_dim), "execute_steps": args.execute_steps,
        "keys": torch.from_numpy(keys.astype(np.float32)),
        "values": torch.from_numpy(values.astype(np.float32)),
        "trajectories": len(kept),
    }
    torch.save(checkpoint, os.path.join(args.out, "vinn.pth"))
    log["seconds"] = time.time() - t0
    with open(os.path.join(args.out, "vinn_log.json"), "w", encoding="utf-8") as f:
        json.dump(log, f)
    print(f"wrote {args.out}/vinn.pth ({len(keys)} keys, k = {args.k}), vinn_log.json in "
          f"{log['seconds']:.1f} s", flush=True)


if __name__ == "__main__":
    main()
