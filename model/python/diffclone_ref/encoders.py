"""Visual encoders (torchvision ResNets), their preprocessing, and BatchNorm folding.

DiffClone's encoder is torchvision's resnet50 with fc = Identity (MoCo v2 weights), or the
fine-tuned Deltas variant whose fc is an MLP [Linear, ReLU, Linear, ReLU]. The C++ side has no
BatchNorm: the exporter folds every BN into the convolution before it, in float64.

Two general options beyond DiffClone's (docs/weights-format.md):
- narrow ResNets: torchvision's ResNet-18/34/50 with base width w instead of 64 (conv1 w
  channels, stages w, 2w, 4w, 8w planes, Bottleneck outputs 4x), same state-dict names;
- the spatial softmax head (robomimic / Diffusion Policy): on layer4's feature map, a 1x1 conv
  to K keypoint maps, divided by a learned temperature, a softmax over the positions of each
  map, and its expected (x, y) in [-1, 1]: 2K values [x_0, y_0, x_1, y_1, ...].

Training code builds the encoder with `ResNetSpatialSoftmax(arch, width, num_keypoints)` (or
`build_spatial_softmax_encoder(arch, width, num_keypoints)`, or
`build_encoder(arch, "spatial_softmax", width, num_keypoints)`) and saves its `state_dict()`,
which export.py --encoder reads.
"""
import numpy as np
import torch
import torchvision
from torch import nn
from torchvision import transforms

ARCHS = ("resnet18", "resnet34", "resnet50")
HEADS = ("none", "deltas_mlp", "spatial_softmax")
IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
RESIZE, CROP = 256, 224
BN_EPS = 1e-5  # torchvision's default; every BN of these ResNets uses it.


MAX_WIDTH = 1024  # the C++ reader's bound on encoder.width
_BLOCKS = {
    "resnet18": (torchvision.models.resnet.BasicBlock, (2, 2, 2, 2)),
    "resnet34": (torchvision.models.resnet.BasicBlock, (3, 4, 6, 3)),
    "resnet50": (torchvision.models.resnet.Bottleneck, (3, 4, 6, 3)),
}


def feature_dim(arch, width=64):
    """Channels of layer4's output: 8w (BasicBlock) or 32w (Bottleneck)."""
    return 8 * width * (4 if arch == "resnet50" else 1)


def output_dim(arch, width=64, head="none", num_keypoints=None):
    """Size of the encoder's output vector (the embedding)."""
    if head == "spatial_softmax":
        return 2 * int(num_keypoints)
    return feature_dim(arch, width)


class NarrowResNet(torchvision.models.resnet.ResNet):
    """torchvision's ResNet with base width `width` instead of 64; the same module (and so
    state-dict) names, the same forward, the same initialization. fc is Identity."""

    def __init__(self, arch, width=64):
        if arch not in ARCHS:
            raise ValueError(f"unknown encoder arch {arch!r} (expected one of {ARCHS})")
        if not 1 <= int(width) <= MAX_WIDTH:
            raise ValueError(f"encoder width {width} is outside [1, {MAX_WIDTH}]")
        block, layers = _BLOCKS[arch]
        nn.Module.__init__(self)
        # What torchvision's ResNet.__init__ sets up, with `width` for its hard-coded 64
        # (base_width stays 64: torchvision's width_per_group, the Bottleneck's inner factor).
        self._norm_layer = nn.BatchNorm2d
        self.inplanes, self.dilation, self.groups, self.base_width = int(width), 1, 1, 64
        self.conv1 = nn.Conv2d(3, self.inplanes, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(self.inplanes)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(block, width, layers[0])
        self.layer2 = self._make_layer(block, 2 * width, layers[1], stride=2)
        self.layer3 = self._make_layer(block, 4 * width, layers[2], stride=2)
        self.layer4 = self._make_layer(block, 8 * width, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        # Made and dropped so that the random stream, and so the initialization for a seed, is
        # torchvision's (NarrowResNet(arch, 64) equals torchvision's model).
        self.fc = nn.Linear(feature_dim(arch, width), 1000)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)
        self.fc = nn.Identity()

    def features(self, x):
        """layer4's output (after its final ReLU): [B, feature_dim, H/32, W/32]."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def spatial_grid(height, width, dtype=torch.float32, device=None):
    """(pos_x, pos_y), each [H * W] in row-major position order: pos_x = linspace(-1, 1, W)
    along the width, pos_y = linspace(-1, 1, H) along the height (-1 where the size is 1)."""
    xs = torch.linspace(-1.0, 1.0, width, dtype=dtype, device=device)
    ys = torch.linspace(-1.0, 1.0, height, dtype=dtype, device=device)
    return xs.repeat(height), ys.repeat_interleave(width)


class SpatialSoftmax(nn.Module):
    """Keypoints of a feature map [B, C, H, W] -> [B, 2K] = [x_0, y_0, x_1, y_1, ...].

    keypoints: 1x1 conv C -> K (weight [K, C, 1, 1], bias [K]); temperature: a learned scalar
    ([1], initialised to 1) that divides the keypoint logits; softmax over the H * W positions
    of each map; the expected coordinates under spatial_grid. Any H, W works.
    """

    def __init__(self, in_channels, num_keypoints, temperature=1.0):
        super().__init__()
        self.num_keypoints = int(num_keypoints)
        self.keypoints = nn.Conv2d(in_channels, self.num_keypoints, kernel_size=1)
        self.temperature = nn.Parameter(torch.full((1,), float(temperature)))

    def forward(self, fmap):
        b, _, h, w = fmap.shape
        logits = (self.keypoints(fmap) / self.temperature).flatten(2)  # [B, K, H*W]
        attention = torch.softmax(logits, dim=-1)
        pos_x, pos_y = spatial_grid(h, w, fmap.dtype, fmap.device)
        x = (attention * pos_x).sum(-1)
        y = (attention * pos_y).sum(-1)
        return torch.stack([x, y], dim=-1).reshape(b, 2 * self.num_keypoints)


class ResNetSpatialSoftmax(NarrowResNet):
    """A (narrow) torchvision-named ResNet whose head is SpatialSoftmax on layer4's map (no
    average pooling). forward(image [B, 3, H, W], normalized) -> [B, 2 * num_keypoints].
    state_dict(): torchvision keys + spatial_softmax.{keypoints.weight, keypoints.bias,
    temperature}: what export.py --encoder takes."""

    def __init__(self, arch="resnet18", width=64, num_keypoints=32, temperature=1.0):
        super().__init__(arch, width)
        if int(num_keypoints) < 1:
            raise ValueError(f"num_keypoints must be >= 1, got {num_keypoints}")
        del self.avgpool, self.fc  # not part of this encoder
        self.spatial_softmax = SpatialSoftmax(feature_dim(arch, width), num_keypoints,
                                              temperature)

    def forward(self, x):
        return self.spatial_softmax(self.features(x))


def build_spatial_softmax_encoder(arch="resnet18", width=32, num_keypoints=32):
    """ResNetSpatialSoftmax(arch, width, num_keypoints): the encoder training code builds,
    forward(image [B, 3, H, W] normalized) -> [B, 2 * num_keypoints]."""
    return ResNetSpatialSoftmax(arch, width, num_keypoints)


def build_encoder(arch, head="none", width=64, num_keypoints=None):
    """A torchvision-named ResNet (random init, no download) with DiffClone's fc replacement,
    or the spatial softmax head. width 64 with heads none / deltas_mlp is torchvision's own
    model, unchanged."""
    if arch not in ARCHS:
        raise ValueError(f"unknown encoder arch {arch!r} (expected one of {ARCHS})")
    if head not in HEADS:
        raise ValueError(f"unknown encoder head {head!r} (expected one of {HEADS})")
    if head == "spatial_softmax":
        return ResNetSpatialSoftmax(arch, width, 32 if num_keypoints is None else num_keypoints)
    if width == 64:
        model = getattr(torchvision.models, arch)(weights=None)
    else:
        model = NarrowResNet(arch, width)
    d = feature_dim(arch, width)
    if head == "none":
        model.fc = nn.Identity()
    else:
        model.fc = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU())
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


SPATIAL_KEYS = ("spatial_softmax.keypoints.weight", "spatial_softmax.keypoints.bias",
                "spatial_softmax.temperature")


def fold_temperature(weight, bias, temperature):
    """keypoints(x) / T as one 1x1 conv: (weight / T, bias / T), float64 in and out."""
    t = float(np.asarray(temperature, dtype=np.float64).reshape(-1)[0])
    if not np.isfinite(t) or t == 0.0:
        raise ValueError(f"spatial_softmax.temperature is {t}: it must be finite and non-zero")
    return np.asarray(weight, dtype=np.float64) / t, np.asarray(bias, dtype=np.float64) / t


def fold_state_dict(state_dict):
    """torchvision ResNet state dict -> {folded name: float32 array}, in network order.

    Convs become `<conv>.weight` + `<conv>.bias` (downsample.0 + downsample.1 -> `downsample`);
    fc tensors (Deltas head) pass through; the spatial softmax head becomes
    `spatial_softmax.keypoints.{weight,bias}` with the temperature divided in (no temperature
    tensor). `num_batches_tracked` is dropped (eval mode).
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
    if any(k in sd for k in SPATIAL_KEYS):
        w, b = fold_temperature(*(sd[k] for k in SPATIAL_KEYS))
        out["spatial_softmax.keypoints.weight"] = w.astype(np.float32)
        out["spatial_softmax.keypoints.bias"] = b.astype(np.float32)
    return out


class FoldedResNet(nn.Module):
    """Runs a folded state dict with torchvision's ResNet topology (BN -> Identity, conv biased).

    Used by the tests to show that folding changes nothing but rounding. The spatial softmax
    head takes the folded keypoints with temperature 1.
    """

    def __init__(self, arch, head, folded, width=64, num_keypoints=None):
        super().__init__()
        if head == "spatial_softmax" and num_keypoints is None:
            num_keypoints = folded["spatial_softmax.keypoints.bias"].shape[0]
        self.net = build_encoder(arch, head, width, num_keypoints)
        for conv, bn, name in conv_bn_pairs(self.net.state_dict()):
            old = self.net.get_submodule(conv)
            new = nn.Conv2d(old.in_channels, old.out_channels, old.kernel_size, old.stride,
                            old.padding, bias=True)
            new.weight.data = torch.from_numpy(np.ascontiguousarray(folded[name + ".weight"]))
            new.bias.data = torch.from_numpy(np.ascontiguousarray(folded[name + ".bias"]))
            _set_submodule(self.net, conv, new)
            _set_submodule(self.net, bn, nn.Identity())
        for key, value in folded.items():
            if key.startswith("fc.") or key.startswith("spatial_softmax."):
                self.net.get_parameter(key).data = torch.from_numpy(np.array(value))

    def forward(self, x):
        return self.net(x)


def _set_submodule(root, path, module):
    parent, _, leaf = path.rpartition(".")
    setattr(root.get_submodule(parent) if parent else root, leaf, module)
