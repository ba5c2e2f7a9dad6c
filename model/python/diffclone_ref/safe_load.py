"""Loading user files without ever running code from them.

- torch zip checkpoints (Agent.pth, encoder .pth/.pth.tar): `torch.load(weights_only=True)`.
  PyTorch 1.13's weights-only unpickler rejects some plain opcodes (BINFLOAT among them), so
  a checkpoint whose optimizer state holds floats (every real training run: lr, betas, eps)
  fails there. Such files are read again by torch.load with a restricted unpickler that allows
  every plain value but only the globals below; storages are resolved by torch itself.
- `policy_stats.pkl` is a *plain* pickle of torch tensors (`pickle.dump`), which torch's loader
  does not accept. A tensor pickles through `Tensor.__reduce_ex__` as
      torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, OrderedDict())
  where `storage` is itself pickled as `torch.storage._load_from_bytes(<bytes>)`, the bytes being
  a legacy `torch.save` of the storage. So exactly these globals are allowed:
      torch._utils._rebuild_tensor_v2, torch._utils._rebuild_parameter (nn.Parameter values),
      collections.OrderedDict (the backward-hooks argument, or an OrderedDict of stats),
      torch.storage._load_from_bytes -- replaced by a loader that reads those bytes with
      `torch.load(weights_only=True)`, because the real one calls an unrestricted torch.load.
  The legacy bytes name storage classes such as torch.FloatStorage; torch's weights-only
  unpickler allows those and nothing executable. Any other global raises UnsafePickleError
  naming it, before anything is called.
"""
import collections
import io
import pickle

import torch


class UnsafePickleError(pickle.UnpicklingError):
    pass


def _storage_from_bytes(data):
    if not isinstance(data, (bytes, bytearray)):
        raise UnsafePickleError("torch.storage._load_from_bytes expects bytes")
    return torch.load(io.BytesIO(bytes(data)), map_location="cpu", weights_only=True)


_ALLOWED = {
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch.storage", "_load_from_bytes"): _storage_from_bytes,
}


def _allowed_global(module, name):
    try:
        return _ALLOWED[(module, name)]
    except KeyError:
        raise UnsafePickleError(
            f"refusing to load global {module}.{name}: only torch tensors, "
            f"OrderedDict and plain Python values are allowed") from None


class TensorOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        return _allowed_global(module, name)

    def persistent_load(self, pid):
        raise UnsafePickleError(f"refusing persistent id {pid!r} (not a plain pickle)")


def load_tensor_pickle(path):
    """Unpickles `path` allowing only tensors and plain containers/values."""
    with open(path, "rb") as f:
        return TensorOnlyUnpickler(f).load()


class _TorchZipUnpickler(pickle.Unpickler):
    """For torch's zip format: torch resolves storages (persistent ids, storage types) in the
    wrapper it derives from this class; every other global must be in _ALLOWED."""

    def find_class(self, module, name):
        return _allowed_global(module, name)


class _RestrictedPickleModule:
    Unpickler = _TorchZipUnpickler
    UnpicklingError = pickle.UnpicklingError


def _load_zip_restricted(path):
    # torch.load itself cannot be given the unpickler: Debian's 1.13 replaces any
    # pickle_module with the standard pickle when weights_only is off. Its zip loader can.
    with open(path, "rb") as f:
        with torch.serialization._open_zipfile_reader(f) as zf:
            return torch.serialization._load(zf, "cpu", _RestrictedPickleModule, encoding="utf-8")


def load_torch_file(path):
    """torch.load without code execution (weights only, or restricted globals), on the CPU."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "Unsupported operand" not in str(e):
            raise
    return _load_zip_restricted(path)
