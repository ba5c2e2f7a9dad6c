"""DDPM and DDIM schedulers with the arithmetic of diffusers 0.21.4 (the version DiffClone pins).

diffusers is not a dependency: this is the project's own reimplementation of the maths in the
spec, in torch float32 so that every intermediate rounds as it does in diffusers (0-dim float32
tensors for alpha-bar, float32 linspace for the linear schedules). Random noise is always passed
in, never drawn, so that other stacks can be compared deterministically.
"""
import math

import numpy as np
import torch

# Scheduler fields as the .bin metadata carries them (docs/weights-format.md), DiffClone's values.
DIFFCLONE_SCHEDULER = {
    "num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
    "beta_start": 0.0001, "beta_end": 0.02,
    "clip_sample": True, "clip_sample_range": 1.0, "prediction_type": "epsilon",
    "variance_type": "fixed_small", "timestep_spacing": "leading", "steps_offset": 0,
    "set_alpha_to_one": True,
    "default": "ddpm", "num_inference_steps": 50, "eta": 0.0,
}

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
SPACINGS = ("leading", "trailing", "linspace")
PREDICTION_TYPES = ("epsilon", "sample")


def betas_for(config):
    """float32 betas for `config` (num_train_timesteps, beta_schedule, beta_start, beta_end)."""
    n = int(config["num_train_timesteps"])
    kind = config["beta_schedule"]
    start, end = float(config["beta_start"]), float(config["beta_end"])
    if kind == "linear":
        return torch.linspace(start, end, n, dtype=torch.float32)
    if kind == "scaled_linear":
        return torch.linspace(start ** 0.5, end ** 0.5, n, dtype=torch.float32) ** 2
    if kind == "squaredcos_cap_v2":
        # In Python floats (float64), stored as float32, exactly as diffusers' betas_for_alpha_bar.
        def abar(s):
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
        betas = [min(1 - abar((i + 1) / n) / abar(i / n), 0.999) for i in range(n)]
        return torch.tensor(betas, dtype=torch.float32)
    raise ValueError(f"unknown beta_schedule {kind!r} (expected one of {BETA_SCHEDULES})")


def alphas_cumprod_for(config):
    alphas = 1.0 - betas_for(config)
    return torch.cumprod(alphas, dim=0)


def timesteps_for(config, num_inference_steps):
    """The inference timesteps (int64, descending) for the configured spacing."""
    n_train = int(config["num_train_timesteps"])
    n = int(num_inference_steps)
    if not 1 <= n <= n_train:
        raise ValueError(f"num_inference_steps {n} must be in [1, {n_train}]")
    spacing = config["timestep_spacing"]
    if spacing == "linspace":
        ts = np.linspace(0, n_train - 1, n).round()[::-1].copy().astype(np.int64)
    elif spacing == "leading":
        ratio = n_train // n
        ts = (np.arange(0, n) * ratio).round()[::-1].copy().astype(np.int64)
        ts += int(config.get("steps_offset", 0))
    elif spacing == "trailing":
        ratio = n_train / n
        ts = np.round(np.arange(n_train, 0, -ratio)).astype(np.int64) - 1
    else:
        raise ValueError(f"unknown timestep_spacing {spacing!r} (expected one of {SPACINGS})")
    return torch.from_numpy(ts)


class _Base:
    def __init__(self, config):
        self.config = dict(config)
        if self.config.get("prediction_type", "epsilon") not in PREDICTION_TYPES:
            raise ValueError(f"unsupported prediction_type {self.config['prediction_type']!r}")
        if self.config.get("variance_type", "fixed_small") != "fixed_small":
            raise ValueError("only variance_type fixed_small is implemented (DiffClone's)")
        self.alphas_cumprod = alphas_cumprod_for(self.config)
        self.num_train_timesteps = int(self.config["num_train_timesteps"])
        self.timesteps = None
        self.num_inference_steps = None

    def set_timesteps(self, num_inference_steps):
        self.num_inference_steps = int(num_inference_steps)
        self.timesteps = timesteps_for(self.config, num_inference_steps)

    def prev_timestep(self, t):
        # diffusers uses the fixed stride N // n, whatever the spacing.
        return int(t) - self.num_train_timesteps // self.num_inference_steps

    def _pred_x0(self, model_output, t, sample):
        abar_t = self.alphas_cumprod[t]
        beta_t = 1 - abar_t
        if self.config["prediction_type"] == "epsilon":
            x0 = (sample - beta_t ** 0.5 * model_output) / abar_t ** 0.5
            eps = model_output
        else:  # "sample"
            x0 = model_output
            eps = (sample - abar_t ** 0.5 * x0) / beta_t ** 0.5
        return x0, eps

    def _clip(self, x0):
        if self.config["clip_sample"]:
            r = float(self.config["clip_sample_range"])
            x0 = x0.clamp(-r, r)
        return x0


class DDPMScheduler(_Base):
    def coefficients(self, t):
        """(c_x0, c_xt, sigma) of the step from t: prev = c_x0 x0 + c_xt x_t + sigma z."""
        t = int(t)
        prev = self.prev_timestep(t)
        abar_t = self.alphas_cumprod[t]
        abar_p = self.alphas_cumprod[prev] if prev >= 0 else torch.tensor(1.0)
        beta_t, beta_p = 1 - abar_t, 1 - abar_p
        cur_alpha = abar_t / abar_p
        cur_beta = 1 - cur_alpha
        c_x0 = (abar_p ** 0.5 * cur_beta) / beta_t
        c_xt = cur_alpha ** 0.5 * beta_p / beta_t
        var = torch.clamp(beta_p / beta_t * cur_beta, min=1e-20)
        sigma = var ** 0.5 if t > 0 else torch.tensor(0.0)
        return c_x0, c_xt, sigma

    def step(self, model_output, t, sample, noise=None):
        t = int(t)
        x0, _ = self._pred_x0(model_output, t, sample)
        x0 = self._clip(x0)
        c_x0, c_xt, sigma = self.coefficients(t)
        prev = c_x0 * x0 + c_xt * sample
        if t > 0:
            if noise is None:
                raise ValueError("DDPM step at t > 0 needs the noise tensor")
            prev = prev + sigma * noise
        return prev


class DDIMScheduler(_Base):
    def __init__(self, config):
        super().__init__(config)
        self.final_alpha_cumprod = (torch.tensor(1.0) if self.config.get("set_alpha_to_one", True)
                                    else self.alphas_cumprod[0])

    def step(self, model_output, t, sample, eta=0.0, noise=None):
        t = int(t)
        prev = self.prev_timestep(t)
        abar_t = self.alphas_cumprod[t]
        abar_p = self.alphas_cumprod[prev] if prev >= 0 else self.final_alpha_cumprod
        x0, eps = self._pred_x0(model_output, t, sample)  # eps from the unclipped x0
        x0 = self._clip(x0)
        variance = ((1 - abar_p) / (1 - abar_t)) * (1 - abar_t / abar_p)
        std = eta * variance ** 0.5
        out = abar_p ** 0.5 * x0 + (1 - abar_p - std ** 2) ** 0.5 * eps
        if eta > 0:
            if noise is None:
                raise ValueError("DDIM step with eta > 0 needs the noise tensor")
            out = out + std * noise
        return out


def make_scheduler(config, kind):
    if kind == "ddpm":
        return DDPMScheduler(config)
    if kind == "ddim":
        return DDIMScheduler(config)
    raise ValueError(f"unknown scheduler kind {kind!r} (ddpm or ddim)")
