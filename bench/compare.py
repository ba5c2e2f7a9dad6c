#!/usr/bin/env python3
"""Joins model_bench's and torch_bench's JSON rows into one markdown table with the ratios.

Arguments: ours_f32.json ours_bf16.json torch.json [torch.json ...]. With several PyTorch runs
(different thread settings) each row takes PyTorch's fastest.
"""
import json
import sys


def load(path):
    with open(path) as f:
        return {(r["name"], r["batch"]): r for r in json.load(f)}


def main():
    ours_f32, ours_bf16 = load(sys.argv[1]), load(sys.argv[2])
    torch_rows = {}
    for path in sys.argv[3:]:
        for key, row in load(path).items():
            if key not in torch_rows or row["ms"] < torch_rows[key]["ms"]:
                torch_rows[key] = row
    print("| measurement | batch | PyTorch ms | ours f32 ms | speed-up | ours bf16 ms | speed-up | ours f32 GFLOP/s |")
    print("|---|---|---|---|---|---|---|---|")
    for key, mine in ours_f32.items():
        ref = torch_rows.get(key)
        half = ours_bf16.get(key)
        t = f"{ref['ms']:.2f}" if ref else "-"
        r32 = f"{ref['ms'] / mine['ms']:.2f}x" if ref else "-"
        h = f"{half['ms']:.2f}" if half else "-"
        r16 = f"{ref['ms'] / half['ms']:.2f}x" if ref and half else "-"
        g = f"{mine['gflops']:.0f}" if "gflops" in mine else "-"
        print(f"| {key[0]} | {key[1]} | {t} | {mine['ms']:.2f} | {r32} | {h} | {r16} | {g} |")


if __name__ == "__main__":
    main()
