"""Channels: plaintext or TLS, the bearer token, the retry policy, and the health check.

The same choices as the C++ client (client/connection.h, client/tls.h; docs/api.md "TLS" and
"Authentication"), so a Python robot connects to a server exactly as diffclone_robot does.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, Union

import grpc

from .errors import PolicyError, invalid_argument

# Every diffclone.v1.Policy call is safe to repeat: UNAVAILABLE before any answer is retried,
# at most 3 attempts about 10 and 20 ms apart (the C++ client's ApplyRetryPolicy).
_SERVICE_CONFIG = json.dumps({"methodConfig": [{
    "name": [{"service": "diffclone.v1.Policy"}],
    "retryPolicy": {"maxAttempts": 3, "initialBackoff": "0.01s", "maxBackoff": "0.1s",
                    "backoffMultiplier": 2, "retryableStatusCodes": ["UNAVAILABLE"]}}]})
_MAX_MESSAGE_BYTES = 16 << 20  # The server's default --max_message_bytes.


@dataclass(frozen=True)
class TlsOptions:
    """TLS for the channel (docs/api.md "TLS"); any field set, or `tls=True`, turns TLS on.

    ca_file: PEM CA certificate(s) that verify the server (None: gRPC's default roots).
    cert_file, key_file: mutual TLS, the client's chain and its unencrypted key (both or none).
    server_name: the name the server's certificate must hold when it differs from the target's
    host (dialling 10.0.0.7:50051 for a certificate of policy.internal).
    """
    ca_file: Optional[str] = None
    cert_file: Optional[str] = None
    key_file: Optional[str] = None
    server_name: Optional[str] = None


TlsArg = Union[None, bool, TlsOptions]


def _read(path: str, option: str) -> bytes:
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise invalid_argument(f"{option} '{path}': {e.strerror or e}") from None
    if not data.strip():
        raise invalid_argument(f"{option} '{path}': the file is empty")
    return data


def channel_credentials(tls: TlsOptions) -> grpc.ChannelCredentials:
    """grpc.ssl_channel_credentials from the files, each checked (INVALID_ARGUMENT naming it)."""
    if (tls.cert_file is None) != (tls.key_file is None):
        raise invalid_argument("tls: give cert_file and key_file together (mutual TLS) or neither")
    return grpc.ssl_channel_credentials(
        root_certificates=_read(tls.ca_file, "tls.ca_file") if tls.ca_file else None,
        private_key=_read(tls.key_file, "tls.key_file") if tls.key_file else None,
        certificate_chain=_read(tls.cert_file, "tls.cert_file") if tls.cert_file else None)


def make_channel(target: str, tls: TlsArg = None,
                 extra_options: Sequence[Tuple[str, object]] = ()) -> grpc.Channel:
    """A channel to `target`: plaintext when tls is None/False, else TLS (True: system roots)."""
    options = [("grpc.max_receive_message_length", _MAX_MESSAGE_BYTES),
               ("grpc.max_send_message_length", _MAX_MESSAGE_BYTES),
               ("grpc.service_config", _SERVICE_CONFIG),
               # A lost server is retried at least once a second, as the C++ client does.
               ("grpc.initial_reconnect_backoff_ms", 100),
               ("grpc.max_reconnect_backoff_ms", 1000),
               *extra_options]
    if tls is None or tls is False:
        return grpc.insecure_channel(target, options=options)
    opts = TlsOptions() if tls is True else tls
    if not isinstance(opts, TlsOptions):
        raise invalid_argument(f"tls: expected None, True or TlsOptions, got {type(tls).__name__}")
    if opts.server_name:
        options.append(("grpc.ssl_target_name_override", opts.server_name))
    return grpc.secure_channel(target, channel_credentials(opts), options=options)


def read_token_file(path: str) -> str:
    """The bearer token of a client's token file: the token alone, or its `NAME TOKEN` line from
    the server's --auth_tokens file; blank and `#` lines ignored; more than one token refused."""
    text = _read(path, "token_file").decode("utf-8", "replace")
    token, token_line = "", 0
    for number, line in enumerate(text.split("\n"), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if token_line:
            raise invalid_argument(f"token_file '{path}': holds more than one token (lines "
                                   f"{token_line} and {number}); a client sends one")
        fields = line.split()
        if len(fields) > 2:
            raise invalid_argument(f"token_file '{path}': line {number}: expected TOKEN or NAME "
                                   f"TOKEN, got {len(fields)} words")
        token, token_line = fields[-1], number
    if not token_line:
        raise invalid_argument(f"token_file '{path}': holds no token")
    return token


def auth_metadata(token: Optional[str]) -> Tuple[Tuple[str, str], ...]:
    """The call metadata that carries the bearer token (empty without one)."""
    if token is None or token == "":
        return ()
    if any(c.isspace() for c in token):
        raise invalid_argument("token: a bearer token holds no whitespace")
    return (("authorization", f"Bearer {token}"),)


# grpc.health.v1 by hand: HealthCheckRequest{string service = 1} and
# HealthCheckResponse{ServingStatus status = 1}. Two fields do not need generated code, and
# without it the client never clashes with grpcio-health-checking's copy of the same messages.
HEALTH_STATUS = {0: "UNKNOWN", 1: "SERVING", 2: "NOT_SERVING", 3: "SERVICE_UNKNOWN"}


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def encode_health_request(service: str) -> bytes:
    data = service.encode()
    return (b"\x0a" + _varint(len(data)) + data) if data else b""


def _read_varint(data: bytes, i: int) -> Tuple[int, int]:
    value, shift = 0, 0
    while True:
        if i >= len(data):
            raise PolicyError(grpc.StatusCode.INTERNAL, "health: a truncated HealthCheckResponse")
        b = data[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def decode_health_response(data: bytes) -> str:
    """The status name of a HealthCheckResponse (fields other than 1 are skipped)."""
    i, status = 0, 0
    while i < len(data):
        key, i = _read_varint(data, i)
        if key & 7 == 0:  # varint
            value, i = _read_varint(data, i)
            if key >> 3 == 1:
                status = value
        elif key & 7 == 2:  # length-delimited
            length, i = _read_varint(data, i)
            i += length
        else:
            raise PolicyError(grpc.StatusCode.INTERNAL, "health: a malformed HealthCheckResponse")
    return HEALTH_STATUS.get(status, str(status))
