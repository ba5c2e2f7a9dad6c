"""LeRobotPolicy: the server in place of a local policy in a LeRobot-style control loop.

LeRobot's robot loop calls `policy.reset()` at an episode's start and `policy.select_action(
observation)` once per control tick, expecting one action back each time; its policies keep a
queue of actions from their last chunk. This adapter does the same with chunks from the server,
through a ChunkExecutor: it asks ahead of time (the adaptive ask-ahead), in the background, so
select_action returns at once except on the episode's first call, which waits for the first chunk.

Observation keys read (LeRobot's names):
- "observation.state": the joint positions, shape (joint_dim,) or (1, joint_dim).
- "observation.image": the camera image; when absent, the first (sorted) key starting with
  "observation.images." (LeRobot's per-camera keys, e.g. "observation.images.top"). Accepted as
  HxWx3 uint8 RGB, as LeRobot's CxHxW float in [0, 1] (a batch dim of 1 allowed; NumPy arrays or
  CPU torch tensors), or JPEG/PNG bytes.
The returned action is a float32 NumPy array (action_dim,), or (1, action_dim) when the state
came with a batch dim, as LeRobot policies return (batch, action_dim). When a chunk is late past
its horizon, the last action is returned again (a hold), counted in `holds`.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Tuple, Union

import numpy as np

from .errors import invalid_argument
from .executor import ChunkExecutor

IMAGE_KEY = "observation.image"
IMAGES_PREFIX = "observation.images."
STATE_KEY = "observation.state"


def to_numpy(value: Any) -> np.ndarray:
    """NumPy from a NumPy array, a list or a (CPU) torch tensor, without importing torch."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def to_rgb8(image: Any) -> Union[np.ndarray, bytes]:
    """HxWx3 uint8 from HxWx3 uint8 or (1x)3xHxW float in [0, 1]; bytes pass through."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        return bytes(image)
    a = to_numpy(image)
    if a.ndim == 4 and a.shape[0] == 1:
        a = a[0]
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = np.transpose(a, (1, 2, 0))
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.floating):
            raise invalid_argument(f"{IMAGE_KEY}: an image of dtype {a.dtype}; give uint8 or "
                                   "float in [0, 1]")
        a = np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


class LeRobotPolicy:
    """reset() / select_action(observation) over a PolicyClient; see the module's docstring.

    client: a PolicyClient. fps: the loop's rate (the executor's tick period is 1 / fps).
    lockstep: wait for every chunk when it is due (a simulation whose time stands still during
    calls), instead of running on and holding. first_chunk_timeout: how long the first call of
    an episode waits (seconds). executor_options: ChunkExecutor's (continuation, execute_steps,
    ask_ahead_steps, seed, scheduler, steps, model, transport, ...).
    """

    def __init__(self, client: Any, *, fps: float = 100.0, image_key: Optional[str] = None,
                 state_key: str = STATE_KEY, lockstep: bool = False,
                 first_chunk_timeout: float = 30.0, **executor_options: Any) -> None:
        self.executor = ChunkExecutor(client, tick_period=1.0 / fps, **executor_options)
        self.image_key = image_key
        self.state_key = state_key
        self.lockstep = lockstep
        self.first_chunk_timeout = first_chunk_timeout
        self.reset()

    def reset(self) -> None:
        """A new episode: forgets the chunks and the ticks."""
        self.executor.reset()
        self.tick = 0
        self.holds = 0
        self._last: Optional[np.ndarray] = None

    def _read(self, observation: Mapping[str, Any]) -> Tuple[Any, np.ndarray]:
        key = self.image_key or (IMAGE_KEY if IMAGE_KEY in observation else next(
            (k for k in sorted(observation) if k.startswith(IMAGES_PREFIX)), IMAGE_KEY))
        if key not in observation:
            raise invalid_argument(f"observation: no '{key}' (nor '{IMAGES_PREFIX}*') key")
        if self.state_key not in observation:
            raise invalid_argument(f"observation: no '{self.state_key}' key")
        return to_rgb8(observation[key]), to_numpy(observation[self.state_key])

    def select_action(self, observation: Mapping[str, Any]) -> np.ndarray:
        """This tick's action; asks the server for the next chunk when it is due."""
        tick = self.tick
        self.tick += 1
        state = to_numpy(observation[self.state_key]) if self.state_key in observation else None
        if self.executor.wants_observation(tick):
            image, state = self._read(observation)
            self.executor.submit(tick, image, state.reshape(-1))
        wait = math.inf if self.lockstep else 0.0
        if self._last is None:
            wait = self.first_chunk_timeout
        target = self.executor.tick(tick, wait=wait).target
        if target is None:
            if self._last is None:
                raise invalid_argument("select_action: no chunk within first_chunk_timeout")
            self.holds += 1
            action = self._last
        else:
            action = target.astype(np.float32)
            self._last = action
        batched = state is not None and state.ndim == 2
        return action[None, :] if batched else action

    def close(self) -> None:
        self.executor.close()
