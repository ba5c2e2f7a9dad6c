"""ControlStream: a robot's closed-loop session on one Control call (docs/api.md "Control
streams"), as the C++ client's OpenControl gives it.

send() returns at once with a Future of the ActResult; the server answers a stream's requests
one at a time, in order, so results never overtake each other. A request not answered within the
timeout cancels the stream: it and everything behind it fail with DEADLINE_EXCEEDED. When the
stream ends or breaks (the server restarting, draining, or refusing a request, which ends a
Control stream), what was in flight fails with the server's status as a PolicyError, and the
next send() opens a new stream, so a robot rides out a restart by carrying on.
"""
from __future__ import annotations

import collections
import queue
import threading
import time
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any, Deque, List, Optional, Sequence

import grpc

from ._stubs import policy_pb2
from .errors import PolicyError
from .observation import Image, make_request
from .results import ActResult, Chunk, chunk_from_response, result_from_chunks

if TYPE_CHECKING:
    from .client import PolicyClient

_END = object()  # Closes the request iterator: the client half-closes the stream.


class _Pending:
    """One request waiting for its answer."""

    def __init__(self, index: int, num_samples: int, timeout: float, expire) -> None:
        self.index = index
        self.num_samples = num_samples
        self.future: "Future[ActResult]" = Future()
        self.chunks: List[Chunk] = []
        self.start = time.perf_counter()
        self.timer = threading.Timer(timeout, expire, args=(self,))
        self.timer.daemon = True

    def fail(self, error: PolicyError) -> None:
        self.timer.cancel()
        if not self.future.done():
            self.future.set_exception(error)


class _Stream:
    """One Control call: its request queue, the answers awaited (in order) and the reader."""

    def __init__(self, client: "PolicyClient", timeout: float) -> None:
        self.client = client
        self.timeout = timeout
        self.requests: "queue.Queue[Any]" = queue.Queue()
        self.pending: Deque[_Pending] = collections.deque()
        self.lock = threading.Lock()
        self.next_index = 0
        self.broken = False
        self.call = client.stub.Control(iter(self.requests.get, _END), metadata=client.metadata)
        self.reader = threading.Thread(target=self._read, name="diffclone-control", daemon=True)
        self.reader.start()

    def _error(self, code: grpc.StatusCode, message: str) -> PolicyError:
        return PolicyError(code, message, method="Control", target=self.client.target)

    def send(self, request, wants_answer: bool) -> Optional["Future[ActResult]"]:
        with self.lock:
            index = self.next_index
            self.next_index += 1
            p = None
            if wants_answer:
                p = _Pending(index, max(request.num_samples, 1), self.timeout, self._expire)
                self.pending.append(p)
                p.timer.start()
            self.requests.put(request)
        return p.future if p else None

    def _expire(self, p: _Pending) -> None:
        """A request's timeout passed unanswered: cancel the stream, fail it and those after."""
        with self.lock:
            if p.future.done():
                return
            self.broken = True
            error = self._error(grpc.StatusCode.DEADLINE_EXCEEDED,
                                f"request {p.index}: no answer within {self.timeout:g} s; the "
                                "stream was cancelled")
            while self.pending:
                self.pending.popleft().fail(error)
        self.call.cancel()

    def _read(self) -> None:
        error: Optional[PolicyError] = None
        try:
            for response in self.call:
                chunk = chunk_from_response(response, "Control", self.client.target)
                with self.lock:
                    if not self.pending or self.pending[0].index != chunk.request_index:
                        expected = self.pending[0].index if self.pending else "none"
                        raise self._error(grpc.StatusCode.INTERNAL,
                                          f"malformed response: request_index "
                                          f"{chunk.request_index}, expected {expected}")
                    p = self.pending[0]
                    p.chunks.append(chunk)
                    if len(p.chunks) < p.num_samples:
                        continue
                    self.pending.popleft()
                p.timer.cancel()
                latency_ms = (time.perf_counter() - p.start) * 1e3
                try:
                    p.future.set_result(result_from_chunks(p.chunks, p.num_samples, latency_ms,
                                                           "Control", self.client.target))
                except PolicyError as e:
                    p.future.set_exception(e)
            error = self._error(grpc.StatusCode.UNAVAILABLE, "the stream ended")
        except grpc.RpcError as e:
            error = PolicyError.from_rpc(e, method="Control", target=self.client.target)
        except PolicyError as e:
            error = e
            self.call.cancel()
        with self.lock:
            self.broken = True
            while self.pending:
                self.pending.popleft().fail(error)

    def close(self, wait: float) -> None:
        self.requests.put(_END)
        self.reader.join(wait)
        if self.reader.is_alive():
            self.call.cancel()
            self.reader.join(1.0)


class ControlStream:
    """A context manager over Control; see the module's docstring. Thread-safe."""

    def __init__(self, client: "PolicyClient", *, timeout: float) -> None:
        self._client = client
        self._timeout = timeout
        self._lock = threading.Lock()
        self._stream: Optional[_Stream] = None
        self._closed = False

    def _current(self) -> _Stream:
        if self._closed:
            raise PolicyError(grpc.StatusCode.FAILED_PRECONDITION, "the ControlStream is closed",
                              method="Control", target=self._client.target)
        if self._stream is None or self._stream.broken:
            if self._stream is not None:
                self._stream.close(wait=0.1)
            self._stream = _Stream(self._client, self._timeout)
        return self._stream

    def send(self, image: Image, joints: Sequence[float], **act_options: Any) -> "Future[ActResult]":
        """Sends one observation (PolicyClient.act's arguments); the Future resolves to its
        ActResult, or raises PolicyError."""
        request = make_request(image, joints, **act_options)
        with self._lock:
            return self._current().send(request, wants_answer=True)

    def send_request(self, request: "policy_pb2.ActRequest") -> "Future[ActResult]":
        """send() with a ready-made ActRequest (ChunkExecutor's transport="control")."""
        with self._lock:
            return self._current().send(request, wants_answer=True)

    def observe(self, image: Image, joints: Sequence[float], **act_options: Any) -> None:
        """An observe_only request: it counts in the stream's order and gets no answer."""
        request = make_request(image, joints, observe_only=True, **act_options)
        with self._lock:
            self._current().send(request, wants_answer=False)

    def ask(self, image: Image, joints: Sequence[float], **act_options: Any) -> ActResult:
        """send() and wait for the answer."""
        return self.send(image, joints, **act_options).result()

    def close(self, wait: float = 5.0) -> None:
        """Half-closes the stream and waits up to `wait` s for the answers in flight."""
        with self._lock:
            self._closed = True
            if self._stream is not None:
                self._stream.close(wait)

    def __enter__(self) -> "ControlStream":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
