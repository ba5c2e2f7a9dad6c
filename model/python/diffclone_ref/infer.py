"""Architecture inference from tensor shapes, and key/shape comparison against a reference.

Everything here works on {name: shape tuple}, so it never needs the weights themselves. The
inference is deliberately tolerant (each value has fallbacks) so that a checkpoint with a few
missing or broken tensors still yields a configuration, and the comparison can then list every
problem at once instead of failing on the first.
"""
import re

import torch

from . import encoders
from .unet import ConditionalUnet1D

UNET_DEFAULTS = {"input_dim": 7, "global_cond_dim": 2055, "diffusion_step_embed_dim": 256,
                 "down_dims": [256, 512, 1024], "kernel_size": 5, "n_groups": 8,
                 "cond_predict_scale": True}


def _first(shapes, candidates):
    """(shape of the first candidate key present, key) or (None, None)."""
    for key, dim in candidates:
        shape = shapes.get(key)
        if shape is not None and len(shape) > dim:
            return shape[dim]
    return None


def infer_unet_config(shapes, fallback):
    """U-Net config from `shapes` (U-Net state-dict names, no `model.` prefix).

    `fallback` supplies what shapes cannot tell (n_groups) and values for missing tensors.
    """
    cfg = dict(UNET_DEFAULTS)
    cfg.update({k: v for k, v in fallback.items() if v is not None})

    dsed = _first(shapes, [("diffusion_step_encoder.1.weight", 1),
                           ("diffusion_step_encoder.3.weight", 0),
                           ("diffusion_step_encoder.3.bias", 0)])
    if dsed is not None:
        cfg["diffusion_step_embed_dim"] = int(dsed)

    levels = sorted({int(m.group(1)) for k in shapes
                     for m in [re.match(r"down_modules\.(\d+)\.", k)] if m})
    if levels:
        dims = []
        for lvl in range(max(levels) + 1):
            d = _first(shapes, [(f"down_modules.{lvl}.0.blocks.0.block.0.weight", 0),
                                (f"down_modules.{lvl}.0.blocks.0.block.0.bias", 0),
                                (f"down_modules.{lvl}.1.blocks.0.block.0.weight", 0),
                                (f"down_modules.{lvl}.1.blocks.1.block.0.weight", 0)])
            if d is None:
                old = cfg["down_dims"]
                d = old[lvl] if lvl < len(old) else None
            if d is None:
                break
            dims.append(int(d))
        cfg["down_dims"] = dims

    k = _first(shapes, [("down_modules.0.0.blocks.0.block.0.weight", 2),
                        ("final_conv.0.block.0.weight", 2)])
    if k is not None:
        cfg["kernel_size"] = int(k)
    c = _first(shapes, [("down_modules.0.0.blocks.0.block.0.weight", 1),
                        ("final_conv.1.weight", 0), ("final_conv.1.bias", 0)])
    if c is not None:
        cfg["input_dim"] = int(c)

    # cond_dim = step embedding + global cond; any block's cond_encoder tells it, and comparing
    # its output size with the block's channels tells whether FiLM predicts a scale.
    for key in sorted(shapes):
        m = re.fullmatch(r"(.*)\.cond_encoder\.1\.weight", key)
        if not m or len(shapes[key]) != 2:
            continue
        cfg["global_cond_dim"] = int(shapes[key][1]) - cfg["diffusion_step_embed_dim"]
        conv = shapes.get(m.group(1) + ".blocks.0.block.0.weight")
        if conv is not None and shapes[key][0] in (conv[0], 2 * conv[0]):
            cfg["cond_predict_scale"] = shapes[key][0] == 2 * conv[0]
            break
    return cfg


def unet_shapes(cfg):
    """Expected {name: shape} of ConditionalUnet1D(cfg), built on the meta device (no memory)."""
    model = ConditionalUnet1D(**cfg, device="meta")
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def infer_encoder(shapes):
    """{arch, head, width, num_keypoints} of a torchvision-named ResNet state dict (fc already
    handled by the caller). width is conv1's output channels (64 when conv1.weight is missing,
    so the comparison reports it); num_keypoints (spatial_softmax only, else None) is the
    keypoint conv's output channels."""
    if any(k.startswith("spatial_softmax.") for k in shapes):
        head = "spatial_softmax"
    elif any(k.startswith("fc.0.") or k.startswith("fc.2.") for k in shapes):
        head = "deltas_mlp"
    else:
        head = "none"
    if any(re.fullmatch(r"layer\d\.\d+\.conv3\.weight", k) for k in shapes):
        arch = "resnet50"
    else:
        blocks = [len({m.group(1) for k in shapes
                       for m in [re.match(rf"layer{i}\.(\d+)\.", k)] if m})
                  for i in range(1, 5)]
        arch = "resnet18" if max(blocks, default=0) <= 2 else "resnet34"
    width = _first(shapes, [("conv1.weight", 0), ("bn1.weight", 0), ("bn1.running_var", 0)])
    width = int(width) if width is not None and 1 <= width <= encoders.MAX_WIDTH else 64
    keypoints = None
    if head == "spatial_softmax":
        keypoints = _first(shapes, [("spatial_softmax.keypoints.weight", 0),
                                    ("spatial_softmax.keypoints.bias", 0)])
        keypoints = int(keypoints) if keypoints else 32
    return {"arch": arch, "head": head, "width": width, "num_keypoints": keypoints}


def infer_encoder_arch(shapes):
    """(arch, head) of a torchvision-named ResNet state dict (see infer_encoder)."""
    cfg = infer_encoder(shapes)
    return cfg["arch"], cfg["head"]


def encoder_shapes(arch, head, width=64, num_keypoints=None):
    model = encoders.build_encoder(arch, head, width, num_keypoints)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def compare(expected, actual, optional=()):
    """(missing [(key, exp)], unexpected [(key, act)], misshaped [(key, exp, act)])."""
    missing = [(k, s) for k, s in expected.items()
               if k not in actual and not any(k.endswith(o) for o in optional)]
    unexpected = [(k, s) for k, s in actual.items() if k not in expected]
    misshaped = [(k, expected[k], s) for k, s in actual.items()
                 if k in expected and tuple(expected[k]) != tuple(s)]
    return missing, unexpected, misshaped


def format_problems(what, missing, unexpected, misshaped, prefix=""):
    """Human-readable listing; empty string when there is no problem."""
    if not (missing or unexpected or misshaped):
        return ""
    fmt = lambda s: "[" + ", ".join(str(int(d)) for d in s) + "]"  # noqa: E731
    lines = [f"{what}:"]
    if missing:
        lines.append(f"  missing keys ({len(missing)}):")
        lines += [f"    {prefix}{k}  expected shape {fmt(s)}" for k, s in missing]
    if unexpected:
        lines.append(f"  unexpected keys ({len(unexpected)}):")
        lines += [f"    {prefix}{k}  shape {fmt(s)}" for k, s in unexpected]
    if misshaped:
        lines.append(f"  mis-shaped keys ({len(misshaped)}):")
        lines += [f"    {prefix}{k}  expected {fmt(e)}, got {fmt(a)}" for k, e, a in misshaped]
    return "\n".join(lines)


def shapes_of(state_dict):
    return {k: tuple(v.shape) for k, v in state_dict.items() if isinstance(v, torch.Tensor)}
