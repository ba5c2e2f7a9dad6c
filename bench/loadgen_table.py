#!/usr/bin/env python3
"""Markdown table rows of diffclone_loadgen JSON reports (--format json), for the server
benchmarks (bench/server_bench.sh, bench/batching_bench.sh).

  loadgen_table.py header [--steps] [--budget] [--codes] LEAD_NAME...
  loadgen_table.py row    [--steps] [--budget] [--codes] REPORT.json LEAD_VALUE...

Columns: the lead columns given, then calls, rps, p50/p90/p99 ms (OK calls), mean batch (over
responses), and with --steps the steps histogram ("10:312 6:24", most steps first, from
inferenceStepsDistribution), with --budget the share of all calls answered OK within
--latency_budget_ms ("61.5% (123/200)", from withinBudget; "-" without a budget), then the
errors (calls not OK; with --codes followed by their status codes).
"""
import argparse
import json
import sys


def columns(args):
    cols = ["calls", "rps", "p50 ms", "p90 ms", "p99 ms", "mean batch"]
    if args.steps:
        cols.append("steps")
    if args.budget:
        cols.append("within budget")
    return cols + ["errors"]


def cells(report, args):
    p = {d["percentage"]: d["latency"] / 1e6 for d in report.get("latencyDistribution") or []}
    batches = report.get("batchSizeDistribution") or {}
    n = sum(batches.values())
    mean_batch = sum(int(k) * v for k, v in batches.items()) / n if n else 0
    out = [str(report["count"]), f"{report['rps']:.1f}", f"{p.get(50, 0):.2f}",
           f"{p.get(90, 0):.2f}", f"{p.get(99, 0):.2f}", f"{mean_batch:.1f}"]
    if args.steps:
        steps = report.get("inferenceStepsDistribution") or {}
        out.append(" ".join(f"{k}:{steps[k]}" for k in sorted(steps, key=int, reverse=True))
                   or "-")
    if args.budget:
        b = report.get("withinBudget")
        out.append(f"{100 * b['fraction']:.1f}% ({b['within']}/{b['calls']})" if b else "-")
    failed = {k: v for k, v in report["statusCodeDistribution"].items() if k != "OK"}
    errors = str(sum(failed.values()))
    if args.codes and failed:
        errors += " (" + ", ".join(f"{k} {v}" for k, v in sorted(failed.items())) + ")"
    return out + [errors]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=("header", "row"))
    ap.add_argument("--steps", action="store_true", help="add the steps histogram")
    ap.add_argument("--budget", action="store_true", help="add the within-budget share")
    ap.add_argument("--codes", action="store_true", help="name the errors' status codes")
    ap.add_argument("rest", nargs="*", help="header: lead names; row: REPORT.json, lead values")
    args = ap.parse_intermixed_args()
    if args.what == "header":
        names = args.rest + columns(args)
        print("| " + " | ".join(names) + " |")
        print("|" + "---:|" * len(names))
        return
    if not args.rest:
        sys.exit("loadgen_table.py row: REPORT.json is missing")
    with open(args.rest[0]) as f:
        report = json.load(f)
    print("| " + " | ".join(args.rest[1:] + cells(report, args)) + " |")


if __name__ == "__main__":
    main()
