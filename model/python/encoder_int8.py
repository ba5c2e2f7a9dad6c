"""The visual encoder in int8: weights per output channel, activation ranges from calibration.

The C++ encoder runs an int8 file's convolutions on oneDNN with uint8 activations: every
convolution's stored output (after its ReLU, and after the residual sum for a block's last
convolution) is quantized over [0, max] with one scale per tensor, a downsample's (no ReLU) over
[-max, max]. Those maxima are static, so they come from calibration: the folded float encoder
run on a set of images (the task's own camera frames: a recorded expert run, the training data),
recording the largest value each convolution writes. They are stored per convolution as the f32
tensor `encoder.<conv>.output_max` ([1]); docs/weights-format.md, "int8".

The stem (conv1: 3 input channels, 3% of a ResNet-50's work) stays bf16: its output is quantized
once after the max pool. The heads (fc, spatial softmax keypoints) keep their dtype.
"""
import glob
import os

import numpy as np
import torch
from PIL import Image
from torchvision import transforms

from diffclone_ref import encoders
import weights_format

STEM = "conv1"
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")


class CalibrationError(Exception):
    pass


def image_paths(paths, limit):
    """Image files named by `paths` (files, or directories searched recursively for .jpg/.jpeg/
    .png), sorted, at most `limit` of them evenly spaced over the whole set."""
    found = []
    for p in paths:
        if os.path.isdir(p):
            found += [f for f in glob.glob(os.path.join(p, "**", "*"), recursive=True)
                      if f.lower().endswith(IMAGE_EXTENSIONS)]
        elif os.path.isfile(p):
            found.append(p)
        else:
            raise CalibrationError(f"{p}: no such calibration image or directory")
    found = sorted(set(found))
    if not found:
        raise CalibrationError(f"no .jpg/.jpeg/.png calibration images under {', '.join(paths)}")
    if len(found) > limit:
        found = [found[i] for i in np.linspace(0, len(found) - 1, limit).round().astype(int)]
    return found


def load_images(paths, resize, crop, mean, std):
    """[N, 3, crop, crop] float32: the server's preprocessing (Resize(resize), CenterCrop(crop),
    normalize) of each file, in PyTorch's form."""
    tf = transforms.Compose([transforms.Resize(resize), transforms.CenterCrop(crop),
                             transforms.ToTensor(), transforms.Normalize(mean, std)])
    out = []
    for p in paths:
        try:
            with Image.open(p) as im:
                out.append(tf(im.convert("RGB")))
        except (OSError, ValueError) as e:
            raise CalibrationError(f"{p}: cannot read it as an image: {e}") from e
    return torch.stack(out)


def calibration_images(paths, limit, resize, crop, mean, std):
    """load_images of image_paths(paths, limit): what --calibration names, preprocessed."""
    return load_images(image_paths(paths, limit), resize, crop, mean, std)


def output_maxima(folded, arch, head, width, images, batch=16):
    """{conv name: the largest value it stores} over `images` ([N, 3, H, W] normalized), the
    folded float encoder (encoders.FoldedResNet) in float32. Conv names are the folded ones
    ("conv1", "layer1.0.conv1", "layer2.0.downsample", ...)."""
    model = encoders.FoldedResNet(arch, head, folded, width).eval()
    net = model.net
    maxima = {}

    def record(name, signed):
        def hook(_module, _inputs, out):
            v = float(out.detach().abs().max() if signed else out.detach().clamp(min=0).max())
            maxima[name] = max(maxima.get(name, 0.0), v)
        return hook

    handles = []
    bottleneck = arch == "resnet50"
    for layer in range(1, 5):
        for i, block in enumerate(getattr(net, f"layer{layer}")):
            name = f"layer{layer}.{i}"
            last = "conv3" if bottleneck else "conv2"
            for conv in ("conv1", "conv2", "conv3") if bottleneck else ("conv1", "conv2"):
                if conv != last:  # Followed by its ReLU: the positive part is stored.
                    handles.append(getattr(block, conv).register_forward_hook(
                        record(f"{name}.{conv}", signed=False)))
            # The last conv stores the block's output: relu(conv + residual).
            handles.append(block.register_forward_hook(record(f"{name}.{last}", signed=False)))
            if block.downsample is not None:
                handles.append(block.downsample.register_forward_hook(
                    record(f"{name}.downsample", signed=True)))
    handles.append(net.conv1.register_forward_hook(record(STEM, signed=False)))
    try:
        with torch.no_grad():
            for start in range(0, images.shape[0], batch):
                model(images[start:start + batch])
    finally:
        for h in handles:
            h.remove()
    return maxima


def quantize_encoder(folded, arch, head, width, images, keep_dtype):
    """The encoder tensors of an int8 file: [(name without "encoder.", array, dtype)].

    Every convolution but the stem as symmetric int8 per output channel, each with its
    `output_max` from calibration on `images`; the stem and the heads' weights of rank >= 2 in
    `keep_dtype` (bf16 for a new export), biases f32."""
    maxima = output_maxima(folded, arch, head, width, images)
    out = []
    for name, array in folded.items():
        conv, _, leaf = name.rpartition(".")
        if leaf == "weight" and conv in maxima and conv != STEM:
            out.append((name, weights_format.quantize_int8(array, 0), "i8"))
        else:
            out.append((name, array, keep_dtype if np.ndim(array) >= 2 else "f32"))
        if leaf == "bias" and conv in maxima:  # The range follows the conv's bias.
            peak = maxima[conv]
            if not np.isfinite(peak) or peak <= 0:
                raise CalibrationError(
                    f"encoder {conv}: its output is {peak} on every calibration image, so no "
                    f"int8 range can be set: calibrate on images of the task")
            out.append((conv + ".output_max", np.array([peak], np.float32), "f32"))
    return out
