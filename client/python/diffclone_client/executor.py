"""ChunkExecutor: action chunks in, one joint target per control tick out, never blocking the loop.

The Python twin of client/chunk_executor.h (docs/api.md "Executing chunks"), with the same
semantics, plus what a Python loop needs: the call runs in the background (a worker thread for
Act, or one Control stream), so tick() only looks at whether the answer is there.

- A chunk answers an observation taken at tick t0: its row r is the target for tick t0 + r.
- It runs execute_steps rows of each chunk, then switches to the next, entering it at the row
  for the current tick (rows for ticks gone by are skipped).
- It asks ask_ahead_steps ticks before the planned rows run out; -1 adapts to the measured
  latency: ceil(slowest of the last 8 calls / tick_period) + 1.
- A late chunk: with a wait tick() blocks (lockstep simulation); without, it follows the current
  chunk past execute_steps (source "overrun") and then has no target (target None: the caller
  holds). A chunk whose whole horizon is in the past is dropped.
- continuation: "none" (a new chunk takes over at once), "blend" (linearly over blend_steps
  ticks), "inpaint" (the request carries the current chunk's rows that run during the call,
  prefix_for(); the server continues them), or "auto": inpaint where the model supports it
  (ModelInfo.supports_prefix_actions, asked once in the background), else none.

One control loop drives it (not thread-safe itself).
"""
from __future__ import annotations

import collections
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_futures
from dataclasses import dataclass
from typing import Any, Deque, Optional, Sequence

import grpc
import numpy as np

from .errors import PolicyError, invalid_argument
from .observation import Image, make_request
from .results import ActResult

LATENCY_WINDOW = 8      # Calls the adaptive ask-ahead looks back over.
INITIAL_ASK_AHEAD = 2   # Before any latency is known.
CONTINUATIONS = ("none", "blend", "inpaint")

# Where a tick's target came from (C++ TargetSourceName).
CHUNK, BLEND, OVERRUN, HOLD = "chunk", "blend", "overrun", "hold"


@dataclass
class TickTarget:
    """One tick's target: `target` (action_dim,) float64, or None to hold; `source` is chunk,
    blend, overrun or hold; `chunk` and `row` say which (-1 when holding). A call that finished
    in this tick sets call_latency_ms, and call_error when it failed (the executor drops it and
    asks again when next it wants a chunk)."""
    target: Optional[np.ndarray] = None
    source: str = HOLD
    chunk: int = -1
    row: int = -1
    call_error: Optional[PolicyError] = None
    call_latency_ms: Optional[float] = None


@dataclass
class Prefix:
    """What an observation carries for the server to continue: `actions` (rows, action_dim),
    row 0 for the observation's tick; the last soft_rows of them only guide."""
    actions: np.ndarray
    rows: int = 0
    soft_rows: int = 0


@dataclass
class _Chunk:
    id: int
    tick0: int          # The tick of its observation: row r is for tick0 + r.
    actions: np.ndarray  # (horizon, action_dim) float32
    execute: int        # Rows it runs for (the option, or its own execute_steps).
    execute_end: int = 0  # Rows below this are its planned ones: entry + execute, capped.

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    def has_row(self, tick: int) -> bool:
        return self.tick0 <= tick < self.tick0 + self.horizon

    def row(self, tick: int) -> np.ndarray:
        r = min(max(tick - self.tick0, 0), self.horizon - 1)
        return self.actions[r].astype(np.float64)


def resolve_continuation(name: str, model_supports_prefix: bool) -> str:
    """"auto" is inpaint where the model supports it, else none; inpaint on a model that does
    not is INVALID_ARGUMENT (ResolveContinuation in C++)."""
    if name == "auto":
        return "inpaint" if model_supports_prefix else "none"
    if name not in CONTINUATIONS:
        raise invalid_argument(f"continuation: '{name}' is not auto, none, blend or inpaint")
    if name == "inpaint" and not model_supports_prefix:
        raise invalid_argument("continuation: inpaint, but the model cannot continue a prefix "
                               "(its ModelInfo has no supports_prefix_actions); use blend or none")
    return name


class ChunkExecutor:
    """See the module's docstring.

    policy: a PolicyClient (or anything with act_request(ActRequest) -> ActResult; with
    transport="control", control() too). tick_period: the control period in seconds.
    seed: call i uses seed + i (reproducible runs). act_options: PolicyClient.act's sampling
    arguments for every call (model, scheduler, steps, eta, num_samples is 1).
    """

    def __init__(self, policy: Any = None, *, tick_period: float = 0.01, execute_steps: int = 0,
                 ask_ahead_steps: int = -1, continuation: str = "auto", blend_steps: int = 4,
                 soft_overlap_steps: int = -1, seed: Optional[int] = None,
                 transport: str = "act", **act_options: Any) -> None:
        if execute_steps < 0:
            raise invalid_argument(f"execute_steps: {execute_steps} is negative")
        if ask_ahead_steps < -1:
            raise invalid_argument(f"ask_ahead_steps: {ask_ahead_steps} is neither -1 "
                                   "(adaptive) nor >= 0")
        if ask_ahead_steps == -1 and not tick_period > 0:
            raise invalid_argument("tick_period: the adaptive ask-ahead (ask_ahead_steps -1) "
                                   "needs the control period")
        if continuation not in CONTINUATIONS + ("auto",):
            raise invalid_argument(f"continuation: '{continuation}' is not auto, none, blend "
                                   "or inpaint")
        if continuation == "blend" and blend_steps < 1:
            raise invalid_argument(f"blend_steps: {blend_steps} must be at least 1 to blend "
                                   "(continuation blend)")
        if soft_overlap_steps < -1:
            raise invalid_argument(f"soft_overlap_steps: {soft_overlap_steps} is neither -1 "
                                   "(all rows) nor >= 0")
        if transport not in ("act", "control"):
            raise invalid_argument(f"transport: '{transport}' is not act or control")
        self.policy = policy
        self.tick_period = float(tick_period)
        self.execute_steps = execute_steps
        self.ask_ahead_option = ask_ahead_steps
        self.continuation = continuation  # "auto" until the first call has resolved it.
        self.blend_steps = blend_steps
        self.soft_overlap_steps = soft_overlap_steps
        self.seed = seed
        self.transport = transport
        self.act_options = act_options
        self._worker: Optional[ThreadPoolExecutor] = None
        self._stream = None
        self._calls = 0
        self._resolving = False
        self._clear()

    def _clear(self) -> None:
        self._current: Optional[_Chunk] = None
        self._next: Optional[_Chunk] = None
        self._previous: Optional[_Chunk] = None  # Blending away from it.
        self._blend_start = 0
        self._pending: Optional[Future] = None
        self._pending_tick = 0
        self._pending_since = 0.0
        self._pending_done = 0.0
        self._next_chunk_id = 0
        self._latencies_ms: Deque[float] = collections.deque(maxlen=LATENCY_WINDOW)

    # -- state ----------------------------------------------------------------------------------
    @property
    def call_in_flight(self) -> bool:
        return self._pending is not None

    @property
    def chunks_received(self) -> int:
        return self._next_chunk_id

    @property
    def latencies_ms(self) -> list:
        """The last calls' round trips (submit to answer), for the adaptive ask-ahead."""
        return list(self._latencies_ms)

    @property
    def ask_ahead_steps(self) -> int:
        """The ask-ahead in use now."""
        ahead = self.ask_ahead_option
        if ahead == -1:
            ahead = INITIAL_ASK_AHEAD
            if self._latencies_ms:
                # The slowest recent call, plus the tick in which the answer is picked up.
                ahead = math.ceil(max(self._latencies_ms) / (self.tick_period * 1e3)) + 1
        c = self._current
        if c is not None:
            # The next chunk enters at about row `ahead` and needs its execute_steps after it,
            # and asking before the current chunk has started is pointless.
            ahead = min(ahead, c.horizon - c.execute, c.execute - 1)
        return max(ahead, 0)

    def _planned_rows_left(self, tick: int) -> bool:
        return self._current is not None and tick - self._current.tick0 < self._current.execute_end

    def wants_observation(self, tick: int) -> bool:
        """Whether to send an observation taken at this tick: no call in flight and the current
        chunk has no more than ask-ahead rows of its execute_steps left (or there is none)."""
        if self._pending is not None or self._next is not None:
            return False
        if self._current is None:
            return True
        return self._current.execute_end - (tick - self._current.tick0) <= self.ask_ahead_steps

    def prefix_for(self, tick: int) -> Prefix:
        """inpaint: the current chunk's rows from `tick` on, those still planned (the robot runs
        them before the new chunk can take over) then soft_overlap_steps more. Empty without
        inpaint or a current chunk (the first call, after a hold)."""
        c = self._current
        if self.continuation != "inpaint" or c is None or not c.has_row(tick):
            return Prefix(np.zeros((0, 0), np.float32))
        start = tick - c.tick0
        planned = max(c.execute_end - start, 0)
        left = c.horizon - start
        soft = left - planned if self.soft_overlap_steps == -1 else \
            min(self.soft_overlap_steps, left - planned)
        rows = planned + soft
        return Prefix(c.actions[start:start + rows].copy(), rows=rows, soft_rows=soft)

    # -- calls ----------------------------------------------------------------------------------
    def submit(self, tick: int, image: Image, joints: Sequence[float], **act_options: Any) -> None:
        """Sends the observation taken at `tick` in the background (the prefix added under
        inpaint, the seed under `seed`); returns at once. The observation is copied first."""
        if self._pending is not None:
            raise PolicyError(grpc.StatusCode.FAILED_PRECONDITION,
                              "ChunkExecutor.submit: a call is in flight (ask when "
                              "wants_observation says so)")
        options = {**self.act_options, **act_options}
        if self.seed is not None and "seed" not in act_options:
            options["seed"] = self.seed + self._calls
        prefix = self.prefix_for(tick)
        if prefix.rows:
            options.update(prefix_actions=prefix.actions, soft_overlap_steps=prefix.soft_rows)
        request = make_request(image, joints, **options)
        self._calls += 1
        if self.continuation == "auto":
            self._resolve_auto_in_background(request.model or None)
        if self.transport == "control":
            if self._stream is None:
                self._stream = self.policy.control()
            future = self._stream.send_request(request)
        else:
            if self._worker is None:
                self._worker = ThreadPoolExecutor(1, thread_name_prefix="diffclone-executor")
            future = self._worker.submit(self._call, request)
        self.submit_future(tick, future)

    def _call(self, request) -> ActResult:
        """The worker's call."""
        return self.policy.act_request(request)

    def _resolve_auto_in_background(self, model: Optional[str]) -> None:
        """continuation "auto": asks the model's ModelInfo once, on a thread of its own, so the
        loop does not wait (the first call carries no prefix anyway); a failure leaves "auto"
        and the next submit asks again."""
        if self._resolving or not hasattr(self.policy, "info"):
            if not hasattr(self.policy, "info"):
                self.continuation = "none"
            return
        self._resolving = True

        def resolve() -> None:
            try:
                supports = bool(self.policy.info(model).supports_prefix_actions)
                self.continuation = resolve_continuation("auto", supports)
            except Exception:  # The call's own failure will say why; ask again next time.
                pass
            finally:
                self._resolving = False
        threading.Thread(target=resolve, name="diffclone-model-info", daemon=True).start()

    def submit_future(self, tick: int, future: "Future[ActResult]",
                      started: Optional[float] = None) -> None:
        """The call for the observation taken at `tick`, as a Future (C++ Submit): for callers
        that make the call themselves (and for tests, which resolve it by hand). Its latency is
        measured from `started` (time.perf_counter(); default now) to its completion."""
        self._pending = future
        self._pending_tick = tick
        self._pending_since = time.perf_counter() if started is None else started
        self._pending_done = 0.0

        def done(_: Future, owner: Future = future) -> None:
            if self._pending is owner:
                self._pending_done = time.perf_counter()
        future.add_done_callback(done)

    def _receive(self, out: TickTarget) -> None:
        """Takes the finished call's chunk as the next one (or its error into `out`)."""
        future, self._pending = self._pending, None
        finished = self._pending_done or time.perf_counter()
        latency_ms = (finished - self._pending_since) * 1e3
        out.call_latency_ms = latency_ms
        try:
            result: ActResult = future.result()
        except PolicyError as e:
            out.call_error = e
            return
        except Exception as e:  # A custom policy's own exception: still one type out.
            out.call_error = PolicyError(grpc.StatusCode.UNKNOWN, f"{type(e).__name__}: {e}")
            return
        self._latencies_ms.append(latency_ms)
        execute = self.execute_steps if self.execute_steps > 0 else result.execute_steps
        self._next = _Chunk(id=self._next_chunk_id, tick0=self._pending_tick,
                            actions=np.asarray(result.actions, np.float32), execute=execute)
        self._next_chunk_id += 1

    def _collect(self, out: TickTarget, wait: float) -> None:
        if self._pending is None:
            return
        if not self._pending.done():
            if wait <= 0:
                return
            wait_futures([self._pending], timeout=None if math.isinf(wait) else wait)
            if not self._pending.done():
                return
        self._receive(out)

    def _switch_to_next(self, tick: int) -> None:
        chunk, self._next = self._next, None
        if not chunk.has_row(tick):
            return  # So late that its whole horizon is in the past.
        entry = tick - chunk.tick0
        chunk.execute_end = min(chunk.horizon, entry + chunk.execute)
        if self.continuation == "blend" and self._current is not None:
            self._previous = self._current
            self._blend_start = tick
        self._current = chunk

    def tick(self, tick: int, wait: float = 0.0) -> TickTarget:
        """The target for `tick` (ticks increase; they may skip). `wait` (seconds, math.inf for
        ever) bounds how long to block for the call in flight when a chunk is due and none has
        arrived; with a wait, a failed call raises its PolicyError (nothing left to wait for).
        Without one (a robot at 100 Hz) this never blocks."""
        out = TickTarget()
        self._collect(out, 0.0)
        if not self._planned_rows_left(tick):
            if self._next is None and wait > 0:
                self._collect(out, wait)
                if out.call_error is not None:
                    raise out.call_error
            if self._next is not None:
                self._switch_to_next(tick)
        c = self._current
        if c is None or not c.has_row(tick):
            return out  # Hold.
        out.chunk, out.row = c.id, tick - c.tick0
        out.source = CHUNK if out.row < c.execute_end else OVERRUN
        q = c.row(tick)
        if self._previous is not None:
            into = tick - self._blend_start
            if 0 <= into < self.blend_steps:
                old = self._previous.row(tick)  # Its last row if its horizon has run out.
                w = (into + 1) / (self.blend_steps + 1)
                n = min(len(q), len(old))
                q[:n] = (1 - w) * old[:n] + w * q[:n]
                out.source = BLEND
            else:
                self._previous = None
        out.target = q
        return out

    def reset(self) -> None:
        """Forgets chunks and calls (a new episode); a call in flight is waited for and dropped."""
        if self._pending is not None:
            wait_futures([self._pending])
        self._clear()

    def close(self) -> None:
        """Ends the worker thread or Control stream."""
        if self._pending is not None:
            wait_futures([self._pending], timeout=self.tick_period * 1000)
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def __enter__(self) -> "ChunkExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
