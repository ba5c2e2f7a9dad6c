"""Helpers of a fixed-rate control loop: the ticks, their timing, and a joint limiter.

RateLoop yields tick numbers at a fixed rate on the monotonic clock, as diffclone_robot's loop
runs: tick k is due k periods after the start, and a tick that starts a period or more late
skips to the current tick (so chunk rows stay matched to wall-clock time; `late_ticks` counts
the skipped ones). It records each tick's work time (from its start to the next call into the
iterator), whose percentiles are the figure that says whether Python keeps the rate.
"""
from __future__ import annotations

import time
from typing import Iterator, List, Optional

import numpy as np


class RateLoop:
    """`for tick in RateLoop(100): ...`; `stop()` ends it, `max_ticks` bounds it."""

    def __init__(self, rate_hz: float = 100.0, max_ticks: Optional[int] = None) -> None:
        if not 0 < rate_hz <= 2000:
            raise ValueError(f"rate_hz: {rate_hz} is not in (0, 2000]")
        self.period = 1.0 / rate_hz
        self.max_ticks = max_ticks
        self.late_ticks = 0
        self.work_ms: List[float] = []      # Per tick: its work, start to the next iteration.
        self.interval_ms: List[float] = []  # Between consecutive tick starts.
        self._stopped = False

    def stop(self) -> None:
        self._stopped = True

    def __iter__(self) -> Iterator[int]:
        start = time.perf_counter()
        tick, ticks, last_start = 0, 0, None
        while not self._stopped and (self.max_ticks is None or ticks < self.max_ticks):
            due = start + tick * self.period
            now = time.perf_counter()
            if now < due:
                time.sleep(due - now)
            elif now - due >= self.period:
                now_tick = int((now - start) / self.period)
                self.late_ticks += now_tick - tick
                tick = now_tick
            tick_start = time.perf_counter()
            if last_start is not None:
                self.interval_ms.append((tick_start - last_start) * 1e3)
            last_start = tick_start
            yield tick
            self.work_ms.append((time.perf_counter() - tick_start) * 1e3)
            tick += 1
            ticks += 1

    def report(self) -> dict:
        """Ticks, late ticks, and work and interval p50/p99/max in ms."""
        def pct(values: List[float]) -> dict:
            if not values:
                return {}
            a = np.asarray(values)
            return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                    "max": float(a.max())}
        return {"ticks": len(self.work_ms), "late_ticks": self.late_ticks,
                "period_ms": self.period * 1e3, "work_ms": pct(self.work_ms),
                "interval_ms": pct(self.interval_ms)}


class JointLimiter:
    """Clamps targets to the bridge's joint limits (less a margin) and their step per tick to a
    speed limit: the minimum of diffclone_robot's velocity safety filter. hold() keeps the last
    target, where a chunk is late."""

    def __init__(self, lower, upper, rate_hz: float, max_speed: float = 2.0,
                 margin: float = 0.01, max_velocity=None) -> None:
        self.lower = np.asarray(lower, np.float64) + margin
        self.upper = np.asarray(upper, np.float64) - margin
        speed = np.full(self.lower.shape, max_speed, np.float64)
        if max_velocity is not None and len(max_velocity) == len(speed):
            speed = np.minimum(speed, np.asarray(max_velocity, np.float64))
        self.max_step = speed / rate_hz
        self.last: Optional[np.ndarray] = None

    @classmethod
    def for_robot(cls, info, rate_hz: float, **kwargs) -> "JointLimiter":
        """From a RobotInfo (RobotBridge.info())."""
        return cls(info.joint_lower, info.joint_upper, rate_hz,
                   max_velocity=list(info.max_joint_velocity) or None, **kwargs)

    def start(self, measured) -> np.ndarray:
        self.last = np.clip(np.asarray(measured, np.float64), self.lower, self.upper)
        return self.last

    def apply(self, target) -> np.ndarray:
        """The target inside the limits, moved at most max_step from the last one. Non-finite
        or wrongly sized targets are refused: the last target is held."""
        q = np.asarray(target, np.float64)
        if self.last is None:
            raise ValueError("JointLimiter: start() it with the measured joints first")
        if q.shape != self.last.shape or not np.all(np.isfinite(q)):
            return self.last
        q = np.clip(q, self.lower, self.upper)
        self.last = self.last + np.clip(q - self.last, -self.max_step, self.max_step)
        return self.last

    def hold(self) -> np.ndarray:
        return self.last
