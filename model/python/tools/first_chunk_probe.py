#!/usr/bin/env python3
"""How a trained DiffClone run places a chunk's first row, on its own demonstrations: the
reference sampler (DDIM-10, seeded) on the frames FRAME of the first N trajectories.

Prints, for each frame: the largest joint error of row 0 against its label (median, p90), the
mean error per joint, and per joint how far row 0 moves when that joint's input moves by 0.1
rad with the image unchanged (about 0.1 for a joint the U-Net reads, about 0 for one it
predicts from the rest of the observation; docs/results.md, "More start poses").

  first_chunk_probe.py RUN_DIR --demos DEMOS --embeddings EMB [--agent Agent.pth]
                       [--trajectories 120] [--frames 0,60]
"""
import argparse
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from diffclone_ref import checkpoints, pipeline, run_config, unet as unet_lib  # noqa: E402
from train import demos as demos_lib  # noqa: E402
from train import samples as samples_lib  # noqa: E402


def load_run(run, agent_path):
    """The run's U-Net (its EMA where there is one, as export.py exports), config and stats,
    read with the exporter's own checkpoint readers."""
    agent_path = agent_path or os.path.join(run, "Agent.pth")
    cfg = run_config.load(os.path.join(run, "hydra.yaml"))
    stats = checkpoints.load_stats(os.path.join(run, "policy_stats.pkl"))
    weights, _ = checkpoints.load_ema(agent_path)
    if weights is None:
        weights = checkpoints.load_decoder(agent_path)
    a = cfg["agent"]
    action_dim = a["out_dim"] // a["H"]
    net = unet_lib.ConditionalUnet1D(input_dim=action_dim, global_cond_dim=a["in_dim"],
                                     **run_config.unet_settings(cfg))
    net.load_state_dict({k[len("model."):]: v for k, v in weights.items()
                         if k.startswith("model.")})
    net.eval()
    return net, cfg, stats, a["H"], action_dim


def main(argv=None):
    p = argparse.ArgumentParser(prog="first_chunk_probe.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a train_diffclone.py --out directory")
    p.add_argument("--demos", required=True)
    p.add_argument("--embeddings", required=True)
    p.add_argument("--agent", help="an Agent.pth other than RUN/Agent.pth (snapshot.py's)")
    p.add_argument("--trajectories", type=int, default=120)
    p.add_argument("--frames", default="0,60")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    net, cfg, stats, horizon, action_dim = load_run(args.run, args.agent)
    try:
        trajs, _ = demos_lib.load_sim_demos(args.demos)
        trajs = trajs[:args.trajectories]
        samples_lib.attach_embeddings(trajs, args.embeddings)
    except demos_lib.DemoError as e:
        sys.exit(f"first_chunk_probe.py: {e}")

    def sample(obs):
        x = torch.randn((len(obs), horizon, action_dim), generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            return pipeline.sample_actions(
                net, cfg["scheduler"], "ddim", 10, torch.from_numpy(obs), stats, x,
                horizon=horizon, action_dim=action_dim, actions=cfg["agent"]["actions"]).numpy()

    np.set_printoptions(precision=3, suppress=True)
    for frame in (int(f) for f in args.frames.split(",")):
        picked = [(t, t.frame_steps[frame]) for t in trajs if frame < len(t.frame_steps)
                  and t.frame_steps[frame] + horizon <= len(t.actions)]
        if not picked:
            print(f"frame {frame}: no trajectory has it with a whole chunk")
            continue
        obs = np.stack([np.concatenate([t.joints[s], t.embeddings[frame]])
                        for t, s in picked]).astype(np.float32)
        label0 = np.stack([t.actions[s] for t, s in picked])
        base = sample(obs)
        err = np.abs(base[:, 0] - label0)
        worst = err.max(1)
        moved = []
        for j in range(action_dim):
            shifted = obs.copy()
            shifted[:, j] += 0.1
            moved.append(float((sample(shifted)[:, 0, j] - base[:, 0, j]).mean()))
        print(f"frame {frame} ({len(picked)} trajectories): row 0 from its label, largest joint "
              f"p50 {np.median(worst):.3f} p90 {np.percentile(worst, 90):.3f} rad; per joint "
              f"mean {err.mean(0)}; row 0 per 0.1 rad of the joint's input {np.array(moved)}")


if __name__ == "__main__":
    main()
