"""Errors of the core, each carrying its HTTP status and gRPC code."""

from __future__ import annotations

from dataclasses import dataclass

import grpc

_HTTP = {
    "invalid_argument": 422,
    "bad_request": 400,
    "unauthenticated": 401,
    "permission_denied": 403,
    "not_found": 404,
    "request_timeout": 408,
    "payload_too_large": 413,
    "unsupported_media_type": 415,
    "resource_exhausted": 429,
    "unavailable": 503,
    "deadline_exceeded": 504,
    "cancelled": 499,  # the client went away (nginx's "client closed request")
    "internal": 500,
}
_GRPC = {
    "invalid_argument": grpc.StatusCode.INVALID_ARGUMENT,
    "bad_request": grpc.StatusCode.INVALID_ARGUMENT,
    "unauthenticated": grpc.StatusCode.UNAUTHENTICATED,
    "permission_denied": grpc.StatusCode.PERMISSION_DENIED,
    "not_found": grpc.StatusCode.NOT_FOUND,
    "request_timeout": grpc.StatusCode.DEADLINE_EXCEEDED,
    "payload_too_large": grpc.StatusCode.RESOURCE_EXHAUSTED,
    "unsupported_media_type": grpc.StatusCode.INVALID_ARGUMENT,
    "resource_exhausted": grpc.StatusCode.RESOURCE_EXHAUSTED,
    "unavailable": grpc.StatusCode.UNAVAILABLE,
    "deadline_exceeded": grpc.StatusCode.DEADLINE_EXCEEDED,
    "cancelled": grpc.StatusCode.CANCELLED,
    "internal": grpc.StatusCode.INTERNAL,
}


@dataclass
class ServiceError(Exception):
    """A failure the client should see: ``code`` picks the HTTP status and gRPC code."""

    code: str
    message: str
    field: str | None = None
    retry_after_s: float | None = None

    def __post_init__(self) -> None:
        if self.code not in _HTTP:
            raise ValueError(f"unknown error code {self.code!r}")
        super().__init__(self.message)

    @property
    def http_status(self) -> int:
        return _HTTP[self.code]

    @property
    def grpc_code(self) -> grpc.StatusCode:
        return _GRPC[self.code]

    def body(self) -> dict[str, dict[str, str | None]]:
        return {"error": {"code": self.code, "message": self.message, "field": self.field}}


SHOWN_CHARS = 100


def shown(value: object) -> str:
    """``value`` as an error message quotes it: its repr (which escapes lone surrogates
    and control characters), cut to about 100 characters, so a message never echoes
    an unbounded input back (a 1 MB model name gave a 1 MB 404)."""
    text = repr(value)
    return text if len(text) <= SHOWN_CHARS else f"{text[: SHOWN_CHARS - 3]}..."


def invalid(field: str, message: str) -> ServiceError:
    return ServiceError("invalid_argument", message, field)
