"""Reading DiffClone's checkpoint files (spec "DiffClone checkpoint files") into plain dicts.

Each loader goes through safe_load, so nothing in a file is executed; failures raise
CheckpointError with the path and what was expected.
"""
import torch

from . import safe_load

NORMALIZER_KEYS = ("inp_mean", "inp_std", "out_mean", "out_std")
MOCO_PREFIX = "module.encoder_q."


class CheckpointError(Exception):
    pass


def _load(path):
    try:
        return safe_load.load_torch_file(path)
    except Exception as e:  # noqa: BLE001 (unreadable, or refused by the weights-only loader)
        raise CheckpointError(f"{path}: cannot read as a weights-only torch file: {e}") from None


def load_decoder(path):
    """Agent.pth -> its `decoder` state dict (normalizer stats + model.<U-Net keys>)."""
    agent = _load(path)
    if not isinstance(agent, dict) or not isinstance(agent.get("decoder"), dict):
        got = sorted(map(str, agent))[:10] if isinstance(agent, dict) else type(agent).__name__
        raise CheckpointError(f"{path}: expected DiffClone's {{'decoder': state_dict, ...}}, got {got}")
    return agent["decoder"]


def load_ema(path):
    """Agent.pth -> its `ema` dict (model.<U-Net keys>: the averaged weights that
    train_diffclone.py --ema-power writes) and its update count, or (None, 0) when it has none
    (the original's checkpoints)."""
    agent = _load(path)
    ema = agent.get("ema") if isinstance(agent, dict) else None
    if ema is None:
        return None, 0
    if not isinstance(ema, dict) or not all(isinstance(v, torch.Tensor) for v in ema.values()):
        raise CheckpointError(f"{path}: 'ema' is not a state dict of tensors")
    return ema, int(agent.get("ema_updates", 0))


def load_stats(path):
    """policy_stats.pkl -> {inp_mean, inp_std, out_mean, out_std} as flat float32 tensors."""
    try:
        stats = safe_load.load_tensor_pickle(path)
    except safe_load.UnsafePickleError as e:
        raise CheckpointError(f"{path}: {e}") from None
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: cannot unpickle: {e}") from None
    if not isinstance(stats, dict):
        raise CheckpointError(f"{path}: expected a dict of tensors, got {type(stats).__name__}")
    missing = [k for k in NORMALIZER_KEYS if k not in stats]
    if missing:
        raise CheckpointError(f"{path}: missing stats {missing}")
    return {k: torch.as_tensor(stats[k]).float().flatten() for k in NORMALIZER_KEYS}


def load_encoder_state(path):
    """Any supported encoder file -> (torchvision-named state dict, notes on what was dropped).

    MoCo: {'state_dict': {'module.encoder_q.*', 'module.encoder_k.*', 'module.queue', ...}};
    keep encoder_q without its fc (the MoCo projection head). A plain torchvision state dict may
    carry the 1000-way classifier fc, which DiffClone replaces by Identity. Deltas_Forced_MOCO has
    fc.0.* / fc.2.* (its MLP head), which stay.
    """
    obj = _load(path)
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a state dict, got {type(obj).__name__}")
    notes = []
    if any(k.startswith(MOCO_PREFIX) for k in obj):
        obj = {k[len(MOCO_PREFIX):]: v for k, v in obj.items()
               if k.startswith(MOCO_PREFIX) and not k.startswith(MOCO_PREFIX + "fc")}
        notes.append("MoCo checkpoint: using module.encoder_q.* without its fc head")
    elif obj and all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
        notes.append("stripped the DataParallel prefix module.")
    if ("fc.weight" in obj or "fc.bias" in obj) and "fc.0.weight" not in obj:
        obj = {k: v for k, v in obj.items() if k not in ("fc.weight", "fc.bias")}
        notes.append("dropped the classification fc (DiffClone uses fc = Identity)")
    return obj, notes


def load_baseline(path, kind):
    """bc.pth / vinn.pth (diffclone_ref.baselines) -> its dict, whose "kind" must be `kind`."""
    obj = _load(path)
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a dict with 'kind': '{kind}', got "
                              f"{type(obj).__name__}")
    got = obj.get("kind")
    if got != kind:
        what = "an Agent.pth (use --agent)" if "decoder" in obj else f"kind {got!r}"
        raise CheckpointError(f"{path}: expected a checkpoint of kind '{kind}', this is {what}")
    return obj
