#!/usr/bin/env python3
"""The pour, in Python: the simulated Panda's RobotBridge driven at 100 Hz through the server.

What diffclone_robot does (client/robot/robot_loop.cc), in a page of Python: each tick read the
joint state (with a camera frame when the executor wants an observation), send the observation
in the background, take this tick's target from the current chunk, clamp it, stream it to the
bridge. The loop never waits for the server: a late chunk runs on past execute_steps, then holds.

    build/server/diffclone_server --weights models/pour.bin --port 50051 &
    build/sim_client/diffclone_sim bridge --listen 127.0.0.1:50061 --episodes 1 &
    PYTHONPATH=... python3 examples/python/pour.py --server localhost:50051 --bridge localhost:50061

It prints one JSON line: the bridge's reason (the reward), ticks by target source, the calls'
latency, and the loop's timing (p50/p99/max, ms): each tick's work (GetState, with the bridge
rendering a frame on observation ticks, then the loop's own work), its own work alone (executor,
limiter, send), and the interval between tick starts: whether Python keeps 100 Hz. Exit status 0 when the bridge ended the session (the episode ran to its end).
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from typing import Optional

import numpy as np

from diffclone_client import (ChunkExecutor, JointLimiter, PolicyClient, PolicyError,
                              RobotBridge, TlsOptions)


def pour(server: str, bridge_target: str, *, rate_hz: float = 100.0,
         max_ticks: Optional[int] = None, continuation: str = "auto",
         transport: str = "control", scheduler: Optional[str] = None,
         steps: Optional[int] = None, seed: Optional[int] = 0, tls: Optional[TlsOptions] = None,
         token_file: Optional[str] = None) -> dict:
    """One session on the bridge, until it ends it (the episode is over) or max_ticks."""
    policy = PolicyClient(server, tls=tls, token_file=token_file)
    policy.wait_for_serving(timeout=60)
    bridge = RobotBridge(bridge_target)
    info = bridge.info(wait=10)
    executor = ChunkExecutor(policy, tick_period=1.0 / rate_hz, continuation=continuation,
                             transport=transport, seed=seed, scheduler=scheduler, steps=steps)
    limiter = JointLimiter.for_robot(info, rate_hz)
    limiter.start(bridge.state().joints)
    sources: collections.Counter = collections.Counter()
    latencies, errors = [], []
    retry_after, backoff = 0.0, 0.05
    session = bridge.session(hold_after_ms=500)
    wants = lambda tick: executor.wants_observation(tick) and time.monotonic() >= retry_after
    body_ms = []  # The loop's own work per tick, after GetState: executor, limiter, send.
    for tick, state in session.ticks(rate_hz, with_image=wants, max_ticks=max_ticks):
        body_start = time.perf_counter()
        if state.image is not None:
            executor.submit(tick, state.image, state.joints)
        t = executor.tick(tick)  # Never blocks.
        if t.call_latency_ms is not None:
            if t.call_error is None:
                latencies.append(t.call_latency_ms)
                backoff = 0.05
            else:  # The server lost or refusing: hold, ask again after a backoff.
                errors.append(str(t.call_error))
                retry_after, backoff = time.monotonic() + backoff, min(backoff * 2, 1.0)
        sources[t.source] += 1
        target = limiter.apply(t.target) if t.target is not None else limiter.hold()
        sent = session.send(target, tick, holding=t.target is None)
        body_ms.append((time.perf_counter() - body_start) * 1e3)
        if not sent:
            break  # The bridge ended the session: the episode is over.
    ended_by_bridge = session.ended
    summary = session.close()
    executor.close()
    lat = np.asarray(latencies) if latencies else np.zeros(1)
    return {"reason": summary.reason if summary else str(session.error),
            "ended_by_bridge": ended_by_bridge,
            "targets_received": summary.targets_received if summary else None,
            "continuation": executor.continuation, "transport": transport,
            "chunks": executor.chunks_received, "call_errors": len(errors),
            "first_errors": errors[:3], "sources": dict(sources),
            "latency_ms": {"p50": float(np.percentile(lat, 50)),
                           "p99": float(np.percentile(lat, 99))},
            "state_failures": session.state_failures, "loop": session.loop.report(),
            "body_ms": {"p50": float(np.percentile(body_ms, 50)),
                        "p99": float(np.percentile(body_ms, 99)), "max": float(max(body_ms))}}


def main(argv: list) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", default="localhost:50051")
    parser.add_argument("--bridge", default="localhost:50061")
    parser.add_argument("--rate_hz", type=float, default=100.0)
    parser.add_argument("--max_ticks", type=int, default=None)
    parser.add_argument("--continuation", default="auto", help="auto|none|blend|inpaint")
    parser.add_argument("--transport", default="control", help="control|act")
    parser.add_argument("--scheduler", default=None, help="ddim|ddpm (default: the model's)")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0, help="call i uses seed + i")
    parser.add_argument("--tls_ca", default=None)
    parser.add_argument("--token_file", default=None)
    args = parser.parse_args(argv)
    try:
        report = pour(args.server, args.bridge, rate_hz=args.rate_hz, max_ticks=args.max_ticks,
                      continuation=args.continuation, transport=args.transport,
                      scheduler=args.scheduler, steps=args.steps, seed=args.seed,
                      tls=TlsOptions(ca_file=args.tls_ca) if args.tls_ca else None,
                      token_file=args.token_file)
    except PolicyError as e:
        print(f"pour: {e}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    loop = report["loop"]
    print(f"pour: {report['reason']}; {loop['ticks']} ticks at {args.rate_hz:g} Hz, tick work "
          f"p99 {loop['work_ms'].get('p99', 0):.2f} ms (own work p99 "
          f"{report['body_ms']['p99']:.2f} ms), interval p99 "
          f"{loop['interval_ms'].get('p99', 0):.2f} ms, {loop['late_ticks']} late; "
          f"{report['chunks']} chunks, latency p50 {report['latency_ms']['p50']:.0f} ms",
          file=sys.stderr)
    return 0 if report["ended_by_bridge"] else 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
