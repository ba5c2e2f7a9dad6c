"""Visual encoders (torchvision ResNets), their preprocessing, and BatchNorm folding.

DiffClone's encoder is torchvision's resnet50 with fc = Identity (MoCo v2 weights), or the
fine-tuned Deltas variant whose fc is an MLP [Linear, ReLU, Linear, ReLU]. The C++ side has no
BatchNorm: the exporter folds every BN into the convolution before it, in float64.
"""
import numpy as np
import torch
import torchvision
from torch import nn
from torchvision import transforms

ARCHS = ("resnet18", "resnet34", "resnet50")
HEADS = ("none", "deltas_mlp")
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
RESIZE, CROP = 256, 224
BN_EPS = 1e-5  # torchvision's default; every BN of these ResNets uses it.


def output_dim(arch):
    return 2048 if arch == "resnet50" else 512


def build_encoder(arch, head="none"):
    """A torchvision ResNet (random init, no download) with DiffClone's fc replacement."""
    if arch not in ARCHS:
        raise ValueError(f"unknown encoder arch {arch!r} (expected one of {ARCHS})")
    model = getattr(torchvision.models, arch)(weights=None)
    d = output_dim(arch)
    if head == "none":
        model.fc = nn.Identity()
    elif head == "deltas_mlp":
        model.fc = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU())
    else:
        raise ValueError(f"unknown encoder head {head!r} (expected one of {HEADS})")
    return model


def preprocess_pil(image):
    """torchvision Resize(256) (PIL bilinear, antialiased) + CenterCrop(224) + ToTensor."""
    tf = transforms.Compose([transforms.Resize(RESIZE), transforms.CenterCrop(CROP),
                             transforms.ToTensor()])
    return tf(image.convert("RGB"))


def normalize(pre):
    return transforms.Normalize(IMAGENET_MEAN, IMAGENET_STD)(pre)


def conv_bn_pairs(state_dict):
    """(conv prefix, bn prefix, folded name) for every BatchNorm in a torchvision ResNet."""
    pairs = []
    for key in state_dict:
        if not key.endswith(".running_var"):
            continue
        bn = key[: -len(".running_var")]
        if bn == "bn1":
            pairs.append(("conv1", bn, "conv1"))
        elif bn.endswith(".downsample.1"):
            base = bn[: -len(".1")]
            pairs.append((base + ".0", bn, base))
        else:
            head, _, leaf = bn.rpartition(".")
            if not leaf.startswith("bn"):
                raise ValueError(f"BatchNorm {bn!r} does not follow a known convolution")
            conv = f"{head}.conv{leaf[2:]}"
            pairs.append((conv, bn, conv))
    return pairs


def fold_bn(conv_w, gamma, beta, mean, var, eps=BN_EPS):
    """Eval-mode BN after a bias-free conv, as one conv: float64 in, float64 out."""
    conv_w, gamma, beta, mean, var = (np.asarray(a, dtype=np.float64)
                                      for a in (conv_w, gamma, beta, mean, var))
    scale = gamma / np.sqrt(var + eps)
    w = conv_w * scale.reshape((-1,) + (1,) * (conv_w.ndim - 1))
    b = beta - mean * scale
    return w, b


def fold_state_dict(state_dict):
    """torchvision ResNet state dict -> {folded name: float32 array}, in network order.

    Convs become `<conv>.weight` + `<conv>.bias` (downsample.0 + downsample.1 -> `downsample`);
    fc tensors (Deltas head) pass through. `num_batches_tracked` is dropped (eval mode).
    """
    sd = {k: v.detach().cpu().double().numpy() for k, v in state_dict.items()
          if not k.endswith("num_batches_tracked")}
    by_conv = {conv: (bn, name) for conv, bn, name in conv_bn_pairs(sd)}
    out = {}
    for key in sd:
        if key.endswith(".weight") and key[: -len(".weight")] in by_conv:
            conv = key[: -len(".weight")]
            bn, name = by_conv[conv]
            w, b = fold_bn(sd[key], sd[bn + ".weight"], sd[bn + ".bias"],
                           sd[bn + ".running_mean"], sd[bn + ".running_var"])
            out[name + ".weight"] = w.astype(np.float32)
            out[name + ".bias"] = b.astype(np.float32)
        elif key.startswith("fc."):
            out[key] = sd[key].astype(np.float32)
    return out


class FoldedResNet(nn.Module):
    """Runs a folded state dict with torchvision's ResNet topology (BN -> Identity, conv biased).

    Used by the tests to show that folding changes nothing but rounding.
    """

    def __init__(self, arch, head, folded):
        super().__init__()
        self.net = build_encoder(arch, head)
        for conv, bn, name in conv_bn_pairs(self.net.state_dict()):
            old = self.net.get_submodule(conv)
            new = nn.Conv2d(old.in_channels, old.out_channels, old.kernel_size, old.stride,
                            old.padding, bias=True)
            new.weight.data = torch.from_numpy(np.ascontiguousarray(folded[name + ".weight"]))
            new.bias.data = torch.from_numpy(np.ascontiguousarray(folded[name + ".bias"]))
            _set_submodule(self.net, conv, new)
            _set_submodule(self.net, bn, nn.Identity())
        for key, value in folded.items():
            if key.startswith("fc."):
                self.net.get_parameter(key).data = torch.from_numpy(np.array(value))

    def forward(self, x):
        return self.net(x)


def _set_submodule(root, path, module):
    parent, _, leaf = path.rpartition(".")
    setattr(root.get_submodule(parent) if parent else root, leaf, module)
