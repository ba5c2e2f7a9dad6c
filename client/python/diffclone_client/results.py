"""What calls return: action chunks as NumPy arrays with the response's metadata.

Each ActResponse becomes a Chunk after the same checks the C++ client makes before a robot acts
on it (sizes, execute_steps within the horizon, every target finite); a response that fails them
is a PolicyError INTERNAL naming the field.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import List, Optional

import grpc
import numpy as np

from ._stubs import policy_pb2
from .errors import PolicyError

_SCHEDULERS = {policy_pb2.SCHEDULER_UNSPECIFIED: None, policy_pb2.SCHEDULER_DDPM: "ddpm",
               policy_pb2.SCHEDULER_DDIM: "ddim"}


@dataclass(frozen=True)
class Timings:
    """The server's timings of one chunk, in milliseconds (docs/api.md "The response")."""
    queue_ms: float = 0.0
    decode_ms: float = 0.0
    encode_ms: float = 0.0
    denoise_ms: float = 0.0
    total_ms: float = 0.0


@dataclass(frozen=True)
class Chunk:
    """One action chunk: `actions` (horizon, action_dim) float32 absolute joint targets, row t for
    the observation's tick + t, and how the server computed it."""
    actions: np.ndarray
    execute_steps: int
    sample_index: int
    seed: int
    scheduler: Optional[str]  # "ddim", "ddpm", or None (a deterministic baseline)
    num_inference_steps: int
    model: str
    model_version: str
    batch_size: int
    timings: Timings
    observation_timestamp_ns: int
    request_index: int

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])


@dataclass(frozen=True)
class ActResult:
    """The answer to one observation: its `chunks` (num_samples of them, by sample_index) and the
    round trip the client measured (`latency_ms`). The properties read the first sample, which
    is the whole answer at num_samples 1."""
    chunks: List[Chunk]
    latency_ms: float
    request_index: int = 0

    @property
    def actions(self) -> np.ndarray:
        """(horizon, action_dim) float32: the first sample's targets."""
        return self.chunks[0].actions

    @property
    def samples(self) -> np.ndarray:
        """(num_samples, horizon, action_dim) float32: every sample's targets."""
        return np.stack([c.actions for c in self.chunks])

    @property
    def execute_steps(self) -> int:
        return self.chunks[0].execute_steps

    @property
    def seed(self) -> int:
        return self.chunks[0].seed

    @property
    def batch_size(self) -> int:
        return self.chunks[0].batch_size

    @property
    def model(self) -> str:
        return self.chunks[0].model

    @property
    def timings(self) -> Timings:
        return self.chunks[0].timings

    @property
    def meta(self) -> dict:
        """The first sample's metadata as a dict (for logs)."""
        c = self.chunks[0]
        return {"model": c.model, "model_version": c.model_version, "seed": c.seed,
                "scheduler": c.scheduler, "num_inference_steps": c.num_inference_steps,
                "batch_size": c.batch_size, "execute_steps": c.execute_steps,
                "timings_ms": dataclasses.asdict(c.timings),
                "latency_ms": self.latency_ms}


def chunk_from_response(r: "policy_pb2.ActResponse", method: str, target: str) -> Chunk:
    """Checks one ActResponse and converts it (PolicyError INTERNAL naming the field)."""
    def bad(message: str) -> PolicyError:
        return PolicyError(grpc.StatusCode.INTERNAL, f"malformed response: {message}",
                           method=method, target=target)

    h, a = r.horizon, r.action_dim
    if h == 0 or a == 0:
        raise bad(f"horizon {h} x action_dim {a}")
    if len(r.actions) != h * a:
        raise bad(f"actions: {len(r.actions)} values, horizon x action_dim is {h * a}")
    if not 1 <= r.execute_steps <= h:
        raise bad(f"execute_steps: {r.execute_steps} is outside [1, horizon {h}]")
    actions = np.asarray(r.actions, dtype=np.float32).reshape(h, a)
    if not np.all(np.isfinite(actions)):
        raise bad("actions: a target is not finite")
    t = r.timings
    return Chunk(actions=actions, execute_steps=r.execute_steps, sample_index=r.sample_index,
                 seed=r.seed, scheduler=_SCHEDULERS.get(r.scheduler, str(r.scheduler)),
                 num_inference_steps=r.num_inference_steps, model=r.model,
                 model_version=r.model_version, batch_size=r.batch_size,
                 timings=Timings(t.queue_ms, t.decode_ms, t.encode_ms, t.denoise_ms, t.total_ms),
                 observation_timestamp_ns=r.observation_timestamp_ns,
                 request_index=r.request_index)


def result_from_chunks(chunks: List[Chunk], num_samples: int, latency_ms: float, method: str,
                       target: str) -> ActResult:
    """Checks that an answer holds each of its samples once, and sorts them by sample_index."""
    got = sorted(c.sample_index for c in chunks)
    if got != list(range(num_samples)):
        raise PolicyError(grpc.StatusCode.INTERNAL,
                          f"malformed response: sample_index {got}, expected 0..{num_samples - 1}",
                          method=method, target=target)
    chunks = sorted(chunks, key=lambda c: c.sample_index)
    return ActResult(chunks=chunks, latency_ms=latency_ms, request_index=chunks[0].request_index)
