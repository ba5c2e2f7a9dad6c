#!/usr/bin/env python3
"""PyTorch's figures for the rows model_bench prints, on the same weights.

Runs the original-style modules (diffclone_ref's ConditionalUnet1D with the full FiLM Linear
every step, torchvision's ResNet with its BatchNorms in eval mode) from DiffClone-format
checkpoints, single process, torch.set_num_threads(--threads). Prints JSON rows:
[{"name", "batch", "ms"}].
"""
import argparse
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "model", "python"))
from diffclone_ref import encoders, infer, pipeline, safe_load, schedulers  # noqa: E402
from diffclone_ref.unet import ConditionalUnet1D  # noqa: E402


def median_ms(fn, min_seconds, min_iters):
    fn()
    times = []
    start = time.perf_counter()
    while len(times) < min_iters or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--checkpoints", required=True,
                    help="folder with Agent.pth and encoder.pth.tar (tests/fixtures.md layout)")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--min_seconds", type=float, default=1.0)
    ap.add_argument("--min_iters", type=int, default=3)
    ap.add_argument("--only", default="", help="comma-separated subset: encoder,unet,chunk")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    wanted = lambda what: not args.only or what in args.only  # noqa: E731
    rows = []

    def report(name, batch, ms):
        rows.append({"name": name, "batch": batch, "ms": ms})
        print(f"{name:28s} B={batch:<3d} {ms:10.2f} ms", file=sys.stderr, flush=True)

    agent = safe_load.load_torch_file(os.path.join(args.checkpoints, "Agent.pth"))["decoder"]
    unet_sd = {k[len("model."):]: v for k, v in agent.items() if k.startswith("model.")}
    stats = {k: agent[k] for k in ("inp_mean", "inp_std", "out_mean", "out_std")}
    cfg = infer.infer_unet_config(infer.shapes_of(unet_sd), {})
    unet = ConditionalUnet1D(**cfg).eval()
    unet.load_state_dict(unet_sd)
    obs_dim = cfg["global_cond_dim"]

    with torch.no_grad():
        enc_path = os.path.join(args.checkpoints, "encoder.pth.tar")
        if wanted("encoder") and os.path.exists(enc_path):
            raw = safe_load.load_torch_file(enc_path)
            sd = raw.get("state_dict", raw)
            prefix = "module.encoder_q."
            if any(k.startswith(prefix) for k in sd):
                sd = {k[len(prefix):]: v for k, v in sd.items()
                      if k.startswith(prefix) and not k.startswith(prefix + "fc")}
            arch, head = infer.infer_encoder_arch(infer.shapes_of(sd))
            enc = encoders.build_encoder(arch, head).eval()
            enc.load_state_dict(sd)
            for b in (1, 8):
                x = torch.randn(b, 3, 224, 224)
                report(f"{arch} 224x224", b, median_ms(lambda: enc(x), args.min_seconds,
                                                         args.min_iters))
        if wanted("unet"):
            for b in (1, 8, 16, 32):
                x, cond = torch.randn(b, 16, 7), torch.randn(b, obs_dim)
                t = torch.tensor(37)
                report("unet step", b, median_ms(lambda: unet(x, t, cond), args.min_seconds,
                                                 args.min_iters))
        if wanted("chunk"):
            sched_cfg = dict(schedulers.DIFFCLONE_SCHEDULER)
            for kind, steps in (("ddpm", 50), ("ddim", 10)):
                for b in (1, 16):
                    obs = torch.randn(b, obs_dim)
                    x_t = torch.randn(b, 16, 7)
                    noise = torch.randn(steps, b, 16, 7)
                    fn = lambda: pipeline.sample_actions(  # noqa: E731
                        unet, sched_cfg, kind, steps, obs, stats, x_t, noise)
                    report(f"chunk {kind}-{steps}", b, median_ms(fn, args.min_seconds,
                                                                args.min_iters))
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
