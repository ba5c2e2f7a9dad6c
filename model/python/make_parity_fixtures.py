#!/usr/bin/env python3
"""Builds the parity fixtures of tests/fixtures.md: random-weight DiffClone checkpoints in
DiffClone's own formats, the .bin files the real exporter makes of them (run as a subprocess,
as a user would), and PyTorch reference outputs (float32, eval mode, 2 threads).

  make_parity_fixtures.py --size tiny|full --out DIR --photos tests/data/photos

Idempotent: DIR/STAMP holds the sha256 of the generator, exporter and reference sources (every
.py under model/python/ but the tests), the size and the photos; when it matches, the script exits
before importing torch. STAMP is written last, so an interrupted run is redone.
"""
import argparse
import glob
import hashlib
import os
import shutil
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
SIZES = ("tiny", "full")
# Everything the builder writes; only these are removed before a rebuild, never the whole DIR.
OUTPUTS = ["STAMP", "checkpoints", "ref", "images", "model.bin", "model_bf16.bin",
           "model_f16.bin", "model_int8.bin", "model_deltas.bin", "model_scoop.bin",
           "model_spatial.bin", "model_spatial_r50.bin", "model_bc.bin", "model_vinn.bin"]


def stamp_of(size, photos):
    h = hashlib.sha256(f"size={size}\n".encode())
    sources = sorted(glob.glob(os.path.join(HERE, "*.py")))
    sources += sorted(glob.glob(os.path.join(HERE, "diffclone_ref", "*.py")))
    sources += sorted(glob.glob(os.path.join(photos, "*.jpg")))
    for path in sources:
        h.update(os.path.relpath(path, HERE if path.startswith(HERE) else photos).encode() + b"\0")
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", choices=SIZES, required=True)
    ap.add_argument("--out", required=True, help="fixture directory (DIR)")
    ap.add_argument("--photos", required=True, help="the shipped photos, tests/data/photos")
    args = ap.parse_args()
    out = os.path.abspath(args.out)
    if not glob.glob(os.path.join(args.photos, "*.jpg")):
        sys.exit(f"{args.photos}: no .jpg photos")
    stamp = stamp_of(args.size, args.photos)
    stamp_path = os.path.join(out, "STAMP")
    if os.path.exists(stamp_path):
        with open(stamp_path) as f:
            if f.read().strip() == stamp:
                print(f"{out}: up to date")
                return
    for name in OUTPUTS:
        p = os.path.join(out, name)
        if os.path.isdir(p):
            shutil.rmtree(p)
        elif os.path.exists(p):
            os.remove(p)
    sys.path.insert(0, HERE)
    import fixture_builder  # noqa: E402 (heavy: torch, only when there is work to do)
    fixture_builder.build(args.size, out, args.photos)
    with open(stamp_path, "w") as f:
        f.write(stamp + "\n")
    print(f"{out}: done")


if __name__ == "__main__":
    main()
