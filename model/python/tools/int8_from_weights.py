#!/usr/bin/python3
"""Writes the int8 speed-mode file of an existing diffusion weights file (any dtype), as
`export.py --dtype int8` would from its checkpoints: the U-Net's weights of rank >= 2 in
symmetric int8 per output channel, and with --calibration the encoder's convolutions (but the
stem) too, with their activation ranges calibrated on the given camera frames
(model/python/encoder_int8.py). The U-Net layers --int8-keep names (default: its outermost
level) are stored f16 as export.py stores them, everything else keeps its stored type and the
metadata its values; provenance records the source file and the calibration.

For a shipped model whose checkpoints are not at hand, e.g.:
  diffclone_sim record --expert --episodes 4 --seed 9000 --frame_every 20 --out /tmp/calib
  /usr/bin/python3 model/python/tools/int8_from_weights.py models/pour.bin \\
      --out /tmp/pour_int8.bin --calibration /tmp/calib

Exit status 0 on success, 1 on an unreadable or unsuitable file (the message names it).
"""
import argparse
import copy
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import encoder_int8  # noqa: E402
import export  # noqa: E402
import weights_format  # noqa: E402


def convert(src, out, calibration, calibration_count, int8_keep):
    meta, arrays = weights_format.read(src, widen=True)
    if "unet" not in meta:
        raise export.ExportError(f"{src}: not a diffusion policy (no unet in its metadata): "
                                 f"int8 covers the U-Net and the encoder")
    keep = export.int8_keep_prefixes(int8_keep, meta["unet"])
    stored = {t["name"]: t["dtype"] for t in meta["tensors"]}
    scales = {t["scale"] for t in meta["tensors"] if t["dtype"] == "i8"}
    transposed = export.transposed_convolutions(meta["unet"])
    enc = meta["encoder"]
    kept_dtype = lambda name: "bf16" if stored[name] == "i8" else stored[name]  # noqa: E731

    folded = {n[len("encoder."):]: a for n, a in arrays.items() if n.startswith("encoder.")
              and n not in scales and not n.endswith(".output_max")}
    if calibration:
        if enc["arch"] == "none":
            raise export.ExportError(f"{src}: --calibration: the file has no encoder")
        images = encoder_int8.calibration_images(calibration, calibration_count, enc["resize"],
                                                 enc["crop"], enc["mean"], enc["std"])
        head_dtype = kept_dtype("encoder.conv1.weight")
        tensors = [("encoder." + n, a, d) for n, a, d in encoder_int8.quantize_encoder(
            folded, enc["arch"], enc["head"], enc["width"], images, head_dtype)]
    else:  # As stored: an int8 encoder stays int8, each conv with its range after it.
        raw = weights_format.read(src, widen=False)[1]
        tensors = []
        for n, a in folded.items():
            name = "encoder." + n
            tensors.append((name, raw[name], "i8") if stored[name] == "i8"
                           else (name, a, stored[name]))
            if n.endswith(".bias") and name[: -len(".bias")] + ".output_max" in arrays:
                peak = name[: -len(".bias")] + ".output_max"
                tensors.append((peak, arrays[peak], "f32"))
    for name, array in arrays.items():
        if name.startswith("encoder.") or name in scales:
            continue
        short = name[len("unet."):] if name.startswith("unet.") else None
        if short is not None and np.ndim(array) >= 2:
            tensors.append((name, *export.int8_unet_weight(short, array, keep, transposed)))
        else:
            tensors.append((name, array, kept_dtype(name)))

    meta = copy.deepcopy(meta)
    del meta["tensors"]
    prov = meta.setdefault("provenance", {})
    prov["dtype"] = "int8"
    prov["converted_from"] = {"path": src, "sha256": export.sha256(src),
                              "tool": "model/python/tools/int8_from_weights.py"}
    if calibration:
        prov["calibration"] = {"images": int(images.shape[0]), "sources": list(calibration)}
    tmp = f"{out}.tmp{os.getpid()}"
    try:
        weights_format.write(tmp, meta, tensors)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return len(tensors)


def main(argv=None):
    p = argparse.ArgumentParser(prog="int8_from_weights.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("weights", metavar="IN.bin", help="a diffusion policy's weights file")
    p.add_argument("--out", required=True, metavar="OUT.bin", help="the int8 file to write")
    p.add_argument("--calibration", nargs="+", metavar="IMAGES",
                   help="camera frames of the task (files, or directories of .jpg/.png): the "
                   "encoder goes int8 too (without: it keeps its stored type)")
    p.add_argument("--calibration-count", dest="calibration_count", type=int, default=64,
                   metavar="N", help="use at most N calibration images (default 64)")
    p.add_argument("--int8-keep", dest="int8_keep", default="auto", metavar="PREFIXES",
                   help="the U-Net layers stored f16, as export.py's (default "
                   "auto: the outermost level; none; or tensor-name prefixes without 'unet.')")
    args = p.parse_args(argv)
    if args.calibration_count < 1:
        p.error(f"--calibration-count {args.calibration_count} must be >= 1")
    try:
        n = convert(args.weights, args.out, args.calibration, args.calibration_count,
                    args.int8_keep)
    except (export.ExportError, encoder_int8.CalibrationError, weights_format.WeightsFormatError,
            OSError, KeyError) as e:
        print(f"int8_from_weights.py: error: {e}", file=sys.stderr)
        return 1
    print(f"int8_from_weights.py: wrote {args.out}: {n} tensors, "
          f"{os.path.getsize(args.out)} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
