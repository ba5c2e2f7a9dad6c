"""DiffClone's inference loop (spec "Pipeline at inference"), with injected noise.

float32 throughout, as PyTorch runs it; call under torch.no_grad() with the U-Net in eval mode.
"""
import numpy as np
import torch

from .schedulers import make_scheduler

# layout.actions: what the U-Net's rows are (to_targets turns them into joint targets).
ACTION_LAYOUTS = ("absolute", "relative", "increments", "dct", "dct_relative")
# Those relative to the observed joints (added back), and those whose rows are DCT-II
# coefficients (transformed back): the server's LayoutConfig::RelativeToJoints and ::Dct.
RELATIVE_LAYOUTS = ("relative", "dct_relative")
DCT_LAYOUTS = ("dct", "dct_relative")


def dct_matrix(horizon):
    """The orthonormal DCT-II along a chunk's rows, [horizon, horizon] float64: coefficients =
    D @ rows, rows = D.T @ coefficients (layout.actions 'dct'; the C++ Normalizer's)."""
    r = np.arange(horizon)
    d = np.cos(np.pi * r[:, None] * (2 * r[None, :] + 1) / (2 * horizon)) * np.sqrt(2 / horizon)
    d[0] /= np.sqrt(2)
    return d


def sample_actions(unet, scheduler_config, kind, num_steps, obs, stats, x_t, step_noise=None,
                   eta=0.0, horizon=16, action_dim=7, actions="absolute"):
    """obs (B, obs_dim) raw -> actions (B, horizon, action_dim).

    x_t: initial noise (B, horizon, action_dim). step_noise: (num_steps, B, horizon, action_dim),
    the z of the i-th step (DDPM, or DDIM with eta > 0); unused at t = 0. actions (layout.actions):
    absolute; relative to the observed joints (obs[:, :action_dim]); increments (row 0 the
    target, later rows steps from the row before); dct (row k the rows' k-th DCT-II
    coefficient, normalized on its own); or dct_relative (the same of the rows relative to the
    observed joints).
    """
    sched = make_scheduler(scheduler_config, kind)
    sched.set_timesteps(num_steps)
    obs_n = (obs - stats["inp_mean"]) / stats["inp_std"]
    x = x_t.clone()
    for i, t in enumerate(sched.timesteps):
        eps = unet(x, t, obs_n)
        z = None if step_noise is None else step_noise[i]
        if kind == "ddpm":
            x = sched.step(eps, t, x, noise=z)
        else:
            x = sched.step(eps, t, x, eta=eta, noise=z)
    b = x.shape[0]
    a = stats["out_mean"] + stats["out_std"] * x.reshape(b, horizon * action_dim)
    return to_targets(a.reshape(b, horizon, action_dim), obs, actions)


def to_targets(a, obs, actions):
    """Unnormalized actions (B, horizon, action_dim) -> joint targets, for layout.actions
    absolute, relative (plus the observed joints obs[:, :action_dim]), increments (summed
    over the rows), dct (the inverse DCT of the coefficients) or dct_relative (the inverse DCT,
    plus the observed joints)."""
    if actions in DCT_LAYOUTS:
        d = torch.from_numpy(dct_matrix(a.shape[1])).to(a.dtype)
        rows = torch.einsum("kr,bka->bra", d, a)
    else:
        rows = torch.cumsum(a, dim=1) if actions == "increments" else a
    return rows + obs[:, None, :a.shape[2]] if actions in RELATIVE_LAYOUTS else rows


def unet_outputs(unet, x, cond, timesteps):
    """(K, B, T, C): the U-Net on x for each timestep (the same t for the whole batch)."""
    return torch.stack([unet(x, torch.tensor(int(t)), cond) for t in timesteps])
