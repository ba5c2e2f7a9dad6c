"""Camera frames as the server preprocesses them (docs/weights-format.md, encoder resize/crop):
torchvision Resize(short side, PIL bilinear with antialiasing) + CenterCrop + ToTensor +
ImageNet normalization. Training must see exactly what serving computes, so this is the one
place that turns frames into encoder inputs.
"""
import os

import numpy as np
import torch
from PIL import Image
from torchvision import transforms

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def crop_transform(resize, crop):
    return transforms.Compose([transforms.Resize(resize), transforms.CenterCrop(crop)])


def load_frames_uint8(paths, resize, crop, log_every=0):
    """[N, 3, crop, crop] uint8: resized and cropped, not yet normalized (4x smaller in memory)."""
    tf = crop_transform(resize, crop)
    out = np.empty((len(paths), 3, crop, crop), np.uint8)
    for i, p in enumerate(paths):
        with Image.open(p) as im:
            out[i] = np.asarray(tf(im.convert("RGB")), np.uint8).transpose(2, 0, 1)
        if log_every and (i + 1) % log_every == 0:
            print(f"  frames {i + 1}/{len(paths)}", flush=True)
    return torch.from_numpy(out)


_MEAN = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
_STD = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)


def normalize_uint8(batch):
    """uint8 [B, 3, H, W] -> the normalized float32 encoder input."""
    return (batch.float() / 255.0 - _MEAN) / _STD


def embed_frames(net, frames, batch_size=256):
    """uint8 frames [N, 3, H, W] -> float32 embeddings [N, D] of `net` in eval mode, no grad."""
    net.eval()
    out = None
    with torch.no_grad():
        for i in range(0, len(frames), batch_size):
            e = net(normalize_uint8(frames[i:i + batch_size])).numpy()
            if out is None:
                out = np.empty((len(frames), e.shape[1]), np.float32)
            out[i:i + len(e)] = e
    return out if out is not None else np.empty((0, 0), np.float32)


def save_embeddings(trajs, emb, directory):
    """Writes DIRECTORY/<trajectory name>.npy, one row per frame, splitting `emb` (every
    trajectory's frames in order) as samples.attach_embeddings reads it back."""
    os.makedirs(directory, exist_ok=True)
    at = 0
    for t in trajs:
        n = len(t.frame_paths)
        np.save(os.path.join(directory, t.name + ".npy"), emb[at:at + n])
        at += n
