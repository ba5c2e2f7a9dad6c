"""Builds ActRequests from NumPy observations, refusing what the server would refuse anyway
(locally, as PolicyError INVALID_ARGUMENT naming the argument, before anything is sent).

Images: a NumPy HxWx3 uint8 array (RGB, rows top to bottom) is sent raw, with image_width and
image_height set; bytes are JPEG or PNG, which the server decodes (a tenth of raw's size).
"""
from __future__ import annotations

from typing import Any, Optional, Sequence, Union

import numpy as np

from ._stubs import policy_pb2
from .errors import invalid_argument

Image = Union[np.ndarray, bytes, bytearray, memoryview, None]
SCHEDULERS = {None: policy_pb2.SCHEDULER_UNSPECIFIED, "ddpm": policy_pb2.SCHEDULER_DDPM,
              "ddim": policy_pb2.SCHEDULER_DDIM}


def set_image(observation: "policy_pb2.Observation", image: Image) -> None:
    """Puts `image` into the observation: raw RGB8 for arrays, as-is for encoded bytes."""
    if image is None:
        return
    if isinstance(image, (bytes, bytearray, memoryview)):
        if len(image) == 0:
            raise invalid_argument("image: empty bytes (give JPEG or PNG bytes, or an HxWx3 array)")
        observation.image = bytes(image)
        return
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
        raise invalid_argument(f"image: expected an HxWx3 uint8 RGB array, got shape "
                               f"{array.shape} {array.dtype} (or give JPEG/PNG bytes)")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise invalid_argument(f"image: {array.shape[1]} x {array.shape[0]} has no pixels")
    observation.image = np.ascontiguousarray(array).tobytes()
    observation.image_height, observation.image_width = int(array.shape[0]), int(array.shape[1])


def float_list(values: Any, name: str) -> list:
    """A flat list of floats from a 1-D array-like (INVALID_ARGUMENT naming `name` otherwise)."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise invalid_argument(f"{name}: expected a 1-D array, got shape {array.shape}")
    return array.tolist()


def make_request(image: Image, joints: Sequence[float], *, model: Optional[str] = None,
                 num_samples: int = 1, scheduler: Optional[str] = None,
                 steps: Optional[int] = None, eta: Optional[float] = None,
                 seed: Optional[int] = None, prefix_actions: Any = None,
                 soft_overlap_steps: int = 0, embedding: Any = None,
                 initial_noise: Any = None, timestamp_ns: int = 0,
                 observe_only: bool = False, priority: int = 0, min_steps: int = 0,
                 latency_budget_ms: int = 0,
                 queue_timeout_ms: int = 0) -> "policy_pb2.ActRequest":
    """The ActRequest for one observation (docs/api.md "The request"); see PolicyClient.act."""
    request = policy_pb2.ActRequest(model=model or "", num_samples=int(num_samples),
                                    observe_only=observe_only)
    obs = request.observation
    obs.joint_positions.extend(float_list(joints, "joints"))
    obs.timestamp_ns = int(timestamp_ns)
    if image is not None and embedding is not None:
        raise invalid_argument("image, embedding: send an image or an embedding, not both")
    set_image(obs, image)
    if embedding is not None:
        obs.embedding.extend(float_list(embedding, "embedding"))
    if scheduler is not None:
        key = scheduler.lower()
        if key not in SCHEDULERS:
            raise invalid_argument(f"scheduler: '{scheduler}' is not ddim or ddpm")
        request.scheduler = SCHEDULERS[key]
    if steps is not None:
        request.num_inference_steps = int(steps)
    if eta is not None:
        request.eta = float(eta)
    if seed is not None:
        if seed < 0 or seed >= 1 << 64:
            raise invalid_argument(f"seed: {seed} is not a uint64")
        request.seed = int(seed)
    if initial_noise is not None:
        request.initial_noise.extend(float_list(np.asarray(initial_noise).reshape(-1),
                                                "initial_noise"))
    if prefix_actions is not None and len(np.asarray(prefix_actions).reshape(-1)) > 0:
        prefix = np.asarray(prefix_actions, dtype=np.float64)
        if prefix.ndim != 2:
            raise invalid_argument(f"prefix_actions: expected (rows, action_dim), got shape "
                                   f"{prefix.shape}")
        request.prefix_actions.extend(prefix.reshape(-1).tolist())
    if soft_overlap_steps:
        request.soft_overlap_steps = int(soft_overlap_steps)
    # Deadlines and priorities (docs/api.md): the server range-checks them and names the field.
    for field, value in (("priority", priority), ("min_inference_steps", min_steps),
                         ("latency_budget_ms", latency_budget_ms),
                         ("queue_timeout_ms", queue_timeout_ms)):
        if value < 0 or value >= 1 << 32:
            raise invalid_argument(f"{field}: {value} is not a uint32")
        setattr(request, field, int(value))
    return request
