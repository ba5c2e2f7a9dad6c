"""The run config (`hydra.yaml`) that export.py reads: format, parsing and validation.

Read with yaml.safe_load (no tags, no code). A key may sit at the top level or under `agent:`
or `data:` (where a Hydra run of DiffClone/TOTO tends to put it); the first one found wins.

    agent:
      type: diffusion          # must name the diffusion (U-Net) agent
      in_dim: 2055             # observation size per step: joint_dim + embedding_dim
      out_dim: 112             # action_dim (7) or horizon * action_dim (112)
      H: 16                    # prediction horizon
      n_obs_steps: 1           # optional, default 1
      execute_steps: 8         # optional, default 8
      unet:                    # optional; each value is checked against the checkpoint
        down_dims: [256, 512, 1024]
        diffusion_step_embed_dim: 256
        kernel_size: 5
        n_groups: 8            # the one value a checkpoint's shapes cannot tell; default 8
        cond_predict_scale: true
    scheduler:                 # optional; diffusers 0.21.4 fields of the training schedule,
      num_train_timesteps: 100 #   plus the defaults for requests: default (ddpm|ddim),
      beta_schedule: squaredcos_cap_v2   # num_inference_steps, eta
      num_inference_steps: 50
"""
import yaml

from .schedulers import DIFFCLONE_SCHEDULER

UNET_KEYS = {"input_dim", "global_cond_dim", "down_dims", "diffusion_step_embed_dim",
             "kernel_size", "n_groups", "cond_predict_scale"}


class RunConfigError(ValueError):
    pass


def load(path):
    with open(path, "r", encoding="utf-8") as f:
        cfg = yaml.safe_load(f)
    if cfg is None:
        cfg = {}
    if not isinstance(cfg, dict):
        raise RunConfigError(f"{path}: expected a mapping at the top level")
    return cfg


def lookup(cfg, key, default=None):
    for section in (cfg, cfg.get("agent"), cfg.get("data")):
        if isinstance(section, dict) and key in section:
            return section[key]
    return default


def check_agent_type(cfg):
    t = lookup(cfg, "type")
    if t is None:
        t = lookup(cfg, "_target_")  # a Hydra instantiation target, e.g. agents.DiffusionAgent
    if t is not None and "diffusion" not in str(t).lower():
        raise RunConfigError(f"agent type {t!r} is not the diffusion (U-Net) agent")


def unet_settings(cfg):
    u = lookup(cfg, "unet", {}) or {}
    if not isinstance(u, dict):
        raise RunConfigError("unet: expected a mapping")
    bad = sorted(set(u) - UNET_KEYS)
    if bad:
        raise RunConfigError(f"unet: unknown keys {bad} (known: {sorted(UNET_KEYS)})")
    return dict(u)


def scheduler_settings(cfg):
    """DiffClone's scheduler with the config's overrides; unknown keys are an error."""
    s = lookup(cfg, "scheduler", {}) or {}
    if not isinstance(s, dict):
        raise RunConfigError("scheduler: expected a mapping")
    bad = sorted(set(s) - set(DIFFCLONE_SCHEDULER))
    if bad:
        raise RunConfigError(f"scheduler: unknown keys {bad} (known: {sorted(DIFFCLONE_SCHEDULER)})")
    out = dict(DIFFCLONE_SCHEDULER)
    out.update(s)
    return coerce_scheduler(out)


def coerce_scheduler(s):
    """Types as the .bin metadata has them (ints, floats, bools, strings); errors name the key."""
    kinds = {"num_train_timesteps": int, "steps_offset": int, "num_inference_steps": int,
             "beta_start": float, "beta_end": float, "clip_sample_range": float, "eta": float,
             "clip_sample": bool, "set_alpha_to_one": bool}
    out = {}
    for key, value in s.items():
        kind = kinds.get(key, str)
        accepted = {bool: (bool,), int: (int,), float: (int, float), str: (str,)}[kind]
        if not isinstance(value, accepted) or (kind is not bool and isinstance(value, bool)):
            raise RunConfigError(f"scheduler.{key}: expected {kind.__name__}, got {value!r}")
        out[key] = kind(value)
    if out["default"] not in ("ddpm", "ddim"):
        raise RunConfigError(f"scheduler.default: expected ddpm or ddim, got {out['default']!r}")
    return out
