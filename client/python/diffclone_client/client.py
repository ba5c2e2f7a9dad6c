"""PolicyClient: the diffclone.v1.Policy service in a few NumPy-friendly calls.

    client = PolicyClient("localhost:50051")
    result = client.act(image, joints, seed=7)     # image: HxWx3 uint8 array, or JPEG/PNG bytes
    result.actions                                  # (horizon, action_dim) float32

Every call has the client's `timeout` as its deadline and carries the bearer token when one is
set; every failure is a PolicyError with the gRPC status code and the server's message.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, List, Optional, Sequence

import grpc

from . import channel as ch
from ._stubs import policy_pb2, policy_pb2_grpc
from .errors import PolicyError, invalid_argument
from .observation import Image, make_request
from .results import ActResult, chunk_from_response, result_from_chunks

if TYPE_CHECKING:
    from .control import ControlStream

POLICY_SERVICE = "diffclone.v1.Policy"


class PolicyClient:
    """A connection to a diffclone_server (docs/api.md).

    target: "host:port" or any gRPC target ("dns:///policy-headless:50051").
    tls: None (plaintext), True (TLS, system roots) or a TlsOptions (CA, mutual TLS, name).
    token / token_file: the bearer token for a server with --auth_tokens.
    timeout: each call's deadline in seconds (a Control stream's per request).
    Thread-safe: calls may come from several threads (gRPC channels are).
    """

    def __init__(self, target: str, *, tls: ch.TlsArg = None, token: Optional[str] = None,
                 token_file: Optional[str] = None, timeout: float = 10.0) -> None:
        if token is not None and token_file is not None:
            raise invalid_argument("token, token_file: give one of them")
        if not timeout > 0:
            raise invalid_argument(f"timeout: {timeout} is not positive")
        self.target = target
        self.timeout = float(timeout)
        self._metadata = ch.auth_metadata(ch.read_token_file(token_file) if token_file else token)
        self._channel = ch.make_channel(target, tls)
        self._stub = policy_pb2_grpc.PolicyStub(self._channel)
        self._health = self._channel.unary_unary(
            "/grpc.health.v1.Health/Check", request_serializer=ch.encode_health_request,
            response_deserializer=ch.decode_health_response)

    # -- plumbing -------------------------------------------------------------------------------
    @property
    def metadata(self) -> tuple:
        """The call metadata every call carries (the authorization header, if any)."""
        return self._metadata

    @property
    def stub(self) -> policy_pb2_grpc.PolicyStub:
        """The generated stub, for what this class does not wrap."""
        return self._stub

    def error(self, e: grpc.RpcError, method: str) -> PolicyError:
        return PolicyError.from_rpc(e, method=method, target=self.target)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- calls ----------------------------------------------------------------------------------
    def health(self, service: str = POLICY_SERVICE) -> str:
        """The health service's status of `service`: "SERVING", "NOT_SERVING", ..."""
        try:
            return self._health(service, timeout=self.timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise self.error(e, "Health.Check") from None

    def wait_for_serving(self, timeout: float = 60.0) -> None:
        """Polls health until the server serves (it reports NOT_SERVING while warming up)."""
        deadline = time.monotonic() + timeout
        last: Optional[Exception] = None
        while time.monotonic() < deadline:
            try:
                if self.health() == "SERVING":
                    return
            except PolicyError as e:
                last = e
            time.sleep(0.05)
        raise PolicyError(grpc.StatusCode.DEADLINE_EXCEEDED,
                          f"not SERVING after {timeout:g} s" + (f" (last: {last})" if last else ""),
                          method="Health.Check", target=self.target)

    def info(self, model: Optional[str] = None) -> "policy_pb2.ModelInfo":
        """ModelInfo of `model` (None: the default model): dimensions, horizon, execute_steps,
        scheduler defaults, policy_kind, supports_prefix_actions (policy.proto)."""
        try:
            return self._stub.GetModelInfo(policy_pb2.GetModelInfoRequest(model=model or ""),
                                           timeout=self.timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise self.error(e, "GetModelInfo") from None

    def models(self) -> List["policy_pb2.ModelInfo"]:
        """Every loaded model's ModelInfo, the default one flagged is_default."""
        try:
            return list(self._stub.ListModels(policy_pb2.ListModelsRequest(),
                                              timeout=self.timeout,
                                              metadata=self._metadata).models)
        except grpc.RpcError as e:
            raise self.error(e, "ListModels") from None

    def act(self, image: Image, joints: Sequence[float], *, model: Optional[str] = None,
            num_samples: int = 1, scheduler: Optional[str] = None, steps: Optional[int] = None,
            eta: Optional[float] = None, seed: Optional[int] = None, prefix_actions: Any = None,
            soft_overlap_steps: int = 0, embedding: Any = None, initial_noise: Any = None,
            timestamp_ns: int = 0, priority: int = 0, min_steps: int = 0,
            latency_budget_ms: int = 0, queue_timeout_ms: int = 0,
            timeout: Optional[float] = None) -> ActResult:
        """One observation in, `num_samples` chunks out (docs/api.md "The request").

        image: HxWx3 uint8 RGB (sent raw) or JPEG/PNG bytes; or None with `embedding`.
        joints: the joint positions (radians), joint_dim of them.
        scheduler "ddim"/"ddpm", steps, eta: None takes the model's defaults.
        seed: sample i uses seed + i (None: the server draws one and reports it).
        prefix_actions: (rows, action_dim) targets the robot executes from this observation's
        tick on; the chunk then begins with them and continues from them. soft_overlap_steps:
        its last rows only guide (docs/api.md "Continuing the motion").
        priority (0-9, higher first), min_steps, latency_budget_ms, queue_timeout_ms: docs/api.md
        "Deadlines and priorities"; the result's .num_inference_steps is what the server used.
        Returns an ActResult: .actions (horizon, action_dim) float32, .seed, .batch_size,
        .timings, .model, .latency_ms, and .chunks / .samples for every sample.
        """
        request = make_request(image, joints, model=model, num_samples=num_samples,
                               scheduler=scheduler, steps=steps, eta=eta, seed=seed,
                               prefix_actions=prefix_actions,
                               soft_overlap_steps=soft_overlap_steps, embedding=embedding,
                               initial_noise=initial_noise, timestamp_ns=timestamp_ns,
                               priority=priority, min_steps=min_steps,
                               latency_budget_ms=latency_budget_ms,
                               queue_timeout_ms=queue_timeout_ms)
        return self.act_request(request, timeout=timeout)

    def act_request(self, request: "policy_pb2.ActRequest",
                    timeout: Optional[float] = None) -> ActResult:
        """Act with a ready-made ActRequest (the generated message)."""
        start = time.perf_counter()
        try:
            responses = list(self._stub.Act(request, timeout=timeout or self.timeout,
                                            metadata=self._metadata))
        except grpc.RpcError as e:
            raise self.error(e, "Act") from None
        latency_ms = (time.perf_counter() - start) * 1e3
        chunks = [chunk_from_response(r, "Act", self.target) for r in responses]
        return result_from_chunks(chunks, max(request.num_samples, 1), latency_ms, "Act",
                                  self.target)

    def control(self, *, timeout: Optional[float] = None) -> "ControlStream":
        """A Control stream (a robot's closed-loop session) as a context manager:

            with client.control() as stream:
                result = stream.ask(image, joints)            # send and wait, in order
                future = stream.send(image, joints)           # or send now, wait later
        """
        from .control import ControlStream
        return ControlStream(self, timeout=timeout or self.timeout)
