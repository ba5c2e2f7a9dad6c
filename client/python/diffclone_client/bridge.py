"""RobotBridge: the robot side of a control loop (proto/diffclone/v1/robot_bridge.proto).

The same service diffclone_robot drives (docs/hardware.md); `diffclone_sim bridge` serves the
simulated Panda through it. GetRobotInfo gives the joints and limits, GetState the joint state
(and a camera frame when asked), StreamTargets one session of joint targets:

    bridge = RobotBridge("localhost:50061")
    with bridge.session() as session:
        for tick, state in session.ticks(100):   # 100 Hz, until the bridge ends the session
            session.send(target, tick)           # False once the bridge has ended it
"""
from __future__ import annotations

import queue
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Optional, Sequence, Tuple, Union

import grpc
import numpy as np

from . import channel as ch
from ._stubs import robot_bridge_pb2, robot_bridge_pb2_grpc
from .errors import PolicyError
from .loop import RateLoop

_END = object()


@dataclass
class RobotState:
    """One reading: `joints` (float64 radians), `image` (HxWx3 uint8 for raw frames, JPEG/PNG
    bytes as the bridge sent them, or None), the bridge's `step` and `timestamp_ns`."""
    joints: np.ndarray
    image: Union[np.ndarray, bytes, None]
    step: int
    timestamp_ns: int
    session_active: bool


class TargetSession:
    """One StreamTargets session: targets in order; send() is False once the bridge ended it.
    `summary` (StreamTargetsSummary: targets_received, watchdog_holds, reason) after close()."""

    def __init__(self, bridge: "RobotBridge", stub: robot_bridge_pb2_grpc.RobotBridgeStub,
                 hold_after_ms: int) -> None:
        self._bridge = bridge
        self._queue: "queue.Queue[Any]" = queue.Queue()
        self._hold_after_ms = hold_after_ms
        self._first = True
        self._future = stub.StreamTargets.future(iter(self._queue.get, _END))
        self.summary: Optional[robot_bridge_pb2.StreamTargetsSummary] = None
        self.error: Optional[PolicyError] = None
        self.loop: Optional[RateLoop] = None
        self.state_failures = 0

    @property
    def ended(self) -> bool:
        """Whether the bridge has ended the session (an e-stop, an episode that is over)."""
        return self._future.done()

    def ticks(self, rate_hz: float = 100.0, *,
              with_image: Optional[Callable[[int], bool]] = None,
              max_ticks: Optional[int] = None,
              bridge_timeout: float = 1.0) -> Iterator[Tuple[int, RobotState]]:
        """The session's control loop: yields (tick, state) at `rate_hz` (a RateLoop, kept in
        .loop for its timing report) until the bridge ends the session or max_ticks. The state
        has a camera frame when with_image(tick) says so (e.g. ChunkExecutor.wants_observation).
        A tick whose GetState fails is skipped (the bridge's watchdog holds the arm); no state
        for bridge_timeout s is a PolicyError UNAVAILABLE."""
        self.loop = RateLoop(rate_hz, max_ticks)
        last_state = time.monotonic()
        for tick in self.loop:
            if self.ended:
                return
            try:
                state = self._bridge.state(with_image=bool(with_image and with_image(tick)))
            except PolicyError as e:
                # An episode that is over ends the session, and the bridge may stop serving at
                # once: wait a moment for the session's end before calling it a failure.
                if self._wait_ended(0.2):
                    return
                self.state_failures += 1
                if time.monotonic() - last_state > bridge_timeout:
                    raise PolicyError(grpc.StatusCode.UNAVAILABLE,
                                      f"the bridge gave no state for {bridge_timeout:g} s: "
                                      f"{e.message}", method="GetState",
                                      target=self._bridge.target) from None
                continue
            last_state = time.monotonic()
            yield tick, state

    def _wait_ended(self, timeout: float) -> bool:
        try:
            self._future.exception(timeout=timeout)
        except grpc.FutureTimeoutError:
            return False
        except grpc.FutureCancelledError:
            pass
        return True

    def send(self, positions: Sequence[float], tick: int, holding: bool = False) -> bool:
        """Queues one target (radians, one per joint) for the bridge; never blocks."""
        if self._future.done():
            return False
        message = robot_bridge_pb2.JointTargets(
            positions=np.asarray(positions, np.float64).tolist(), sequence=tick,
            timestamp_ns=time.monotonic_ns(), holding=holding)
        if self._first:
            message.hold_after_ms = self._hold_after_ms
            self._first = False
        self._queue.put(message)
        return True

    def close(self, timeout: float = 5.0) -> Optional[robot_bridge_pb2.StreamTargetsSummary]:
        """Half-closes the stream and returns the bridge's summary (None if it failed: .error)."""
        self._queue.put(_END)
        try:
            self.summary = self._future.result(timeout=timeout)
        except grpc.RpcError as e:
            self.error = PolicyError.from_rpc(e, method="StreamTargets")
        except grpc.FutureTimeoutError:
            self._future.cancel()
            self.error = PolicyError(grpc.StatusCode.DEADLINE_EXCEEDED,
                                     f"no StreamTargets summary within {timeout:g} s",
                                     method="StreamTargets")
        return self.summary

    def __enter__(self) -> "TargetSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class RobotBridge:
    """A client of a RobotBridge service (plaintext by default, as it runs beside the robot)."""

    def __init__(self, target: str, *, tls: ch.TlsArg = None, timeout: float = 1.0) -> None:
        self.target = target
        self.timeout = timeout
        self._channel = ch.make_channel(target, tls)
        self._stub = robot_bridge_pb2_grpc.RobotBridgeStub(self._channel)
        self._info: Optional[robot_bridge_pb2.RobotInfo] = None

    def _fail(self, e: grpc.RpcError, method: str) -> PolicyError:
        return PolicyError.from_rpc(e, method=method, target=self.target)

    def info(self, wait: float = 0.0) -> robot_bridge_pb2.RobotInfo:
        """RobotInfo: joint names and limits, camera, lockstep (cached); `wait` s for the bridge
        to come up."""
        if self._info is None:
            try:
                self._info = self._stub.GetRobotInfo(
                    robot_bridge_pb2.GetRobotInfoRequest(), timeout=max(wait, self.timeout),
                    wait_for_ready=wait > 0)
            except grpc.RpcError as e:
                raise self._fail(e, "GetRobotInfo") from None
        return self._info

    def state(self, with_image: bool = False) -> RobotState:
        """The joint state now, with a camera frame taken with it when asked."""
        try:
            s = self._stub.GetState(robot_bridge_pb2.GetStateRequest(with_image=with_image),
                                    timeout=self.timeout)
        except grpc.RpcError as e:
            raise self._fail(e, "GetState") from None
        image: Union[np.ndarray, bytes, None] = None
        if s.image:
            if s.image_width and s.image_height:
                image = np.frombuffer(s.image, np.uint8).reshape(s.image_height, s.image_width, 3)
            else:
                image = s.image
        return RobotState(np.asarray(s.joint_positions, np.float64), image, s.step,
                          s.timestamp_ns, s.session_active)

    def session(self, hold_after_ms: int = 0) -> TargetSession:
        """Opens a StreamTargets session (hold_after_ms: the bridge's watchdog; 0: its default)."""
        return TargetSession(self, self._stub, hold_after_ms)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "RobotBridge":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
