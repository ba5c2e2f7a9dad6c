#!/usr/bin/env python3
"""Writes the state a train_diffclone.py run saved mid-run (OUT/train_state.pth) as an
Agent.pth, so export.py turns it into a weights file to evaluate before the run ends (the run
itself goes on undisturbed: the state is only read).

  snapshot.py OUT [--to FILE]     (default FILE: OUT/Agent-step<N>.pth)
"""
import argparse
import os
import pickle
import sys

import torch


def main(argv=None):
    p = argparse.ArgumentParser(prog="snapshot.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="the run's --out directory")
    p.add_argument("--to", help="the Agent.pth to write")
    args = p.parse_args(argv)
    state_path = os.path.join(args.out, "train_state.pth")
    try:
        state = torch.load(state_path, weights_only=False)
        with open(os.path.join(args.out, "policy_stats.pkl"), "rb") as f:
            stats = pickle.load(f)
    except OSError as e:
        sys.exit(f"snapshot.py: {e}")
    decoder = {k: v.clone() for k, v in stats.items()}
    decoder.update({f"model.{k}": v for k, v in state["model"].items()})
    agent = {"epoch": state["epoch"], "decoder": decoder}
    if state.get("ema") is not None:
        agent["ema"] = {f"model.{k}": v for k, v in state["ema"]["model"].items()}
        agent["ema_updates"] = state["ema"]["updates"]
    to = args.to or os.path.join(args.out, f"Agent-step{state['step']}.pth")
    torch.save(agent, to)
    print(f"snapshot.py: wrote {to} (step {state['step']}, epoch {state['epoch']})")


if __name__ == "__main__":
    main()
