"""ConditionalUnet1D, the CNN U-Net of Diffusion Policy that DiffClone trains.

Written from the model spec (shared/docs/diffclone-model.md). The module tree is laid out so that
`state_dict()` has exactly the names of the original (e.g. `down_modules.0.0.blocks.0.block.0.weight`,
`mid_modules.0.cond_encoder.1.weight`), because trained checkpoints are loaded by those names.
Every constructor takes `device` so that the exporter can build it on the `meta` device to learn
the expected shapes without allocating 380 MB.
"""
import math

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """[sin(t f_j), cos(t f_j)], f_j = exp(-j ln(10000) / (half - 1)); the sin half comes first."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, t):
        half = self.dim // 2
        f = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=t.device) * -f)
        arg = t[:, None] * freqs[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish; `block.0` / `block.1` are the names a checkpoint uses."""

    def __init__(self, cin, cout, kernel_size, n_groups=8, device=None):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(cin, cout, kernel_size, padding=kernel_size // 2, device=device),
            nn.GroupNorm(n_groups, cout, device=device),
            nn.Mish(),
        )

    def forward(self, x):
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM from the condition in between, plus a residual path.

    cond_predict_scale=True: cond_encoder emits 2*cout = [scale, bias], out = scale*out + bias
    (plain scale, as the original). False: it emits cout and out = out + bias.
    """

    def __init__(self, cin, cout, cond_dim, kernel_size=5, n_groups=8, cond_predict_scale=True,
                 device=None):
        super().__init__()
        self.blocks = nn.ModuleList([
            Conv1dBlock(cin, cout, kernel_size, n_groups, device=device),
            Conv1dBlock(cout, cout, kernel_size, n_groups, device=device),
        ])
        self.out_channels = cout
        self.cond_predict_scale = cond_predict_scale
        cond_channels = 2 * cout if cond_predict_scale else cout
        # Index 1 is the Linear, as in the original (`cond_encoder.1.weight`).
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cond_channels, device=device))
        self.residual_conv = (nn.Conv1d(cin, cout, 1, device=device) if cin != cout else nn.Identity())

    def forward(self, x, cond):
        out = self.blocks[0](x)
        embed = self.cond_encoder(cond).unsqueeze(-1)  # (B, channels, 1)
        if self.cond_predict_scale:
            embed = embed.reshape(embed.shape[0], 2, self.out_channels, 1)
            out = embed[:, 0] * out + embed[:, 1]
        else:
            out = out + embed
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class Downsample1d(nn.Module):
    def __init__(self, dim, device=None):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, stride=2, padding=1, device=device)

    def forward(self, x):
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, dim, device=None):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, stride=2, padding=1, device=device)

    def forward(self, x):
        return self.conv(x)


class ConditionalUnet1D(nn.Module):
    """Input (B, T, input_dim), timestep (scalar or (B,)), global_cond (B, global_cond_dim)."""

    def __init__(self, input_dim=7, global_cond_dim=2055, diffusion_step_embed_dim=256,
                 down_dims=(256, 512, 1024), kernel_size=5, n_groups=8, cond_predict_scale=True,
                 device=None):
        super().__init__()
        dsed = diffusion_step_embed_dim
        all_dims = [input_dim] + list(down_dims)
        in_out = list(zip(all_dims[:-1], all_dims[1:]))
        cond_dim = dsed + global_cond_dim
        rb = lambda cin, cout: ConditionalResidualBlock1D(  # noqa: E731 (shared settings)
            cin, cout, cond_dim, kernel_size, n_groups, cond_predict_scale, device=device)

        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed),
            nn.Linear(dsed, dsed * 4, device=device),
            nn.Mish(),
            nn.Linear(dsed * 4, dsed, device=device),
        )
        self.down_modules = nn.ModuleList()
        for i, (cin, cout) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(nn.ModuleList([
                rb(cin, cout), rb(cout, cout),
                nn.Identity() if last else Downsample1d(cout, device=device)]))
        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([rb(mid, mid), rb(mid, mid)])
        # The original walks reversed(in_out[1:]) and never hits its `is_last` case, so every
        # up level upsamples; the skip h0 of the first level is never consumed.
        self.up_modules = nn.ModuleList()
        for cin, cout in reversed(in_out[1:]):
            self.up_modules.append(nn.ModuleList([
                rb(cout * 2, cin), rb(cin, cin), Upsample1d(cin, device=device)]))
        start = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start, start, kernel_size, n_groups, device=device),
            nn.Conv1d(start, input_dim, 1, device=device),
        )

    def forward(self, sample, timestep, global_cond):
        x = sample.transpose(1, 2)  # (B, C, T)
        t = torch.as_tensor(timestep, device=sample.device)
        if t.dim() == 0:
            t = t[None]
        t = t.expand(sample.shape[0])
        cond = torch.cat([self.diffusion_step_encoder(t), global_cond], dim=-1)
        skips = []
        for rb1, rb2, down in self.down_modules:
            x = rb2(rb1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, cond)
        for rb1, rb2, up in self.up_modules:
            x = torch.cat((x, skips.pop()), dim=1)
            x = up(rb2(rb1(x, cond), cond))
        return self.final_conv(x).transpose(1, 2)


class DiffusionAgentDecoder(nn.Module):
    """What DiffClone's Agent.pth calls `decoder`: the normalizer stats plus `model` (the U-Net)."""

    def __init__(self, unet, inp_mean, inp_std, out_mean, out_std):
        super().__init__()
        self.register_buffer("inp_mean", inp_mean.clone().float())
        self.register_buffer("inp_std", inp_std.clone().float())
        self.register_buffer("out_mean", out_mean.clone().float())
        self.register_buffer("out_std", out_std.clone().float())
        self.model = unet
