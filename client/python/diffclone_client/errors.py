"""PolicyError: the one exception every call of this package raises.

A robot's code catches one type and reads the gRPC status code from it: the server's refusals
(INVALID_ARGUMENT naming the field, NOT_FOUND, UNAUTHENTICATED, ...), the transport's
(UNAVAILABLE, DEADLINE_EXCEEDED), arguments refused locally before anything is sent
(INVALID_ARGUMENT) and malformed responses (INTERNAL) all arrive as a PolicyError.
"""
from __future__ import annotations

from typing import Optional

import grpc


class PolicyError(Exception):
    """A failed call: `code` (grpc.StatusCode), `message` (the server's status message, or the
    client's own for local errors), `method` and `target` (where it happened, when known).

    str(error) is "CODE: METHOD on TARGET: MESSAGE", like the C++ client's absl::Status.
    """

    def __init__(self, code: grpc.StatusCode, message: str, *, method: str = "",
                 target: str = "") -> None:
        self.code = code
        self.message = message
        self.method = method
        self.target = target
        where = f"{method} on {target}: " if method and target else (f"{method}: " if method else "")
        super().__init__(f"{code.name}: {where}{message}")

    @classmethod
    def from_rpc(cls, error: grpc.RpcError, *, method: str = "", target: str = "") -> "PolicyError":
        """Wraps a grpc.RpcError (a failed call) with its code and the server's message."""
        code: Optional[grpc.StatusCode] = error.code() if hasattr(error, "code") else None
        details = error.details() if hasattr(error, "details") else None
        return cls(code or grpc.StatusCode.UNKNOWN, details or str(error), method=method,
                   target=target)


def invalid_argument(message: str, method: str = "") -> PolicyError:
    """A local refusal of the caller's arguments, before anything is sent."""
    return PolicyError(grpc.StatusCode.INVALID_ARGUMENT, message, method=method)
