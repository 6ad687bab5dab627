"""Typed errors of :mod:`cddm.client`, the same for REST and gRPC.

Every failure is a :class:`CddmError` carrying the service's error ``code`` (the
``code`` of the REST envelope ``{"error": {"code", "message", "field"}}``, or the
gRPC status in lower case), its ``message`` and ``field`` (REST: the envelope's;
gRPC: the trailing metadata ``field``), the HTTP status or gRPC status name, and
``retry_after`` where the server sent one. One subclass per family, so a planner
catches what it can act on::

    try:
        futures = client.predict(histories, timeout=0.05)
    except DeadlineExceeded:
        ...  # fall back to constant velocity
    except ResourceExhausted as exc:
        ...  # shed: exc.retry_after seconds
"""

from __future__ import annotations

import email.utils
import re
import time
from typing import Any

__all__ = [
    "Cancelled",
    "CddmError",
    "ConnectionFailed",
    "DeadlineExceeded",
    "InternalError",
    "InvalidArgument",
    "NotFound",
    "Overloaded",
    "PayloadTooLarge",
    "PermissionDenied",
    "ResourceExhausted",
    "Unauthenticated",
    "Unavailable",
]


class CddmError(Exception):
    """A failed call. ``code``: the service's error code (``"invalid_argument"``,
    ``"not_found"``, ...); ``field``: the request field it names, if any;
    ``http_status`` / ``grpc_status`` (e.g. ``"INVALID_ARGUMENT"``): what the server
    answered (both None for errors raised here before or without an answer);
    ``retry_after``: seconds the server asked to wait; ``agent_id``: the agent a field
    ``agents[i]...`` points at; ``attempts``: calls made, retries included."""

    default_code = "unknown"

    def __init__(
        self,
        message: str,
        *,
        code: str | None = None,
        field: str | None = None,
        http_status: int | None = None,
        grpc_status: str | None = None,
        retry_after: float | None = None,
        protocol: str | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.code = code or self.default_code
        self.field = field
        self.http_status = http_status
        self.grpc_status = grpc_status
        self.retry_after = retry_after
        self.protocol = protocol
        self.agent_id: Any = None
        self.attempts = 1

    @property
    def from_server(self) -> bool:
        """Whether the server answered with this error (not a local check or a transport
        failure)."""
        return self.http_status is not None or (
            self.grpc_status is not None and not isinstance(self, ConnectionFailed)
        )

    def __str__(self) -> str:
        where = f" (field {self.field})" if self.field else ""
        return f"{self.code}: {self.message}{where}"

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(code={self.code!r}, message={self.message!r}, "
            f"field={self.field!r}, http_status={self.http_status!r}, "
            f"grpc_status={self.grpc_status!r}, retry_after={self.retry_after!r})"
        )


class InvalidArgument(CddmError):
    """The request is malformed (422 / 400 / 415, INVALID_ARGUMENT); never retried.
    Also raised locally, before sending, for histories of the wrong shape."""

    default_code = "invalid_argument"


class PayloadTooLarge(InvalidArgument):
    """The request is over the server's size limit (413, RESOURCE_EXHAUSTED for a
    message over the gRPC limit): send fewer agents or samples; never retried."""

    default_code = "payload_too_large"


class Unauthenticated(CddmError):
    """No valid API key (401, UNAUTHENTICATED)."""

    default_code = "unauthenticated"


class PermissionDenied(CddmError):
    default_code = "permission_denied"


class NotFound(CddmError):
    """Unknown model (404, NOT_FOUND)."""

    default_code = "not_found"


class ResourceExhausted(CddmError):
    """The server shed the request (429 + Retry-After, RESOURCE_EXHAUSTED): retried
    with backoff, honouring ``retry_after``."""

    default_code = "resource_exhausted"


Overloaded = ResourceExhausted


class Unavailable(CddmError):
    """Not ready, draining or a model that failed to load (503, UNAVAILABLE): retried."""

    default_code = "unavailable"


class ConnectionFailed(Unavailable):
    """No connection to the server (refused, reset, unreachable): no answer came back.
    Retried only where the :class:`~cddm.client.RetryPolicy` says so."""


class DeadlineExceeded(CddmError):
    """The call's timeout passed: on the client (no answer in time) or on the server
    (504 / DEADLINE_EXCEEDED: the deadline passed before compute); never retried."""

    default_code = "deadline_exceeded"


class Cancelled(CddmError):
    default_code = "cancelled"


class InternalError(CddmError):
    """A server bug (500, INTERNAL, UNKNOWN)."""

    default_code = "internal"


_BY_CODE: dict[str, type[CddmError]] = {
    "invalid_argument": InvalidArgument,
    "bad_request": InvalidArgument,
    "unsupported_media_type": InvalidArgument,
    "payload_too_large": PayloadTooLarge,
    "unauthenticated": Unauthenticated,
    "permission_denied": PermissionDenied,
    "not_found": NotFound,
    "resource_exhausted": ResourceExhausted,
    "unavailable": Unavailable,
    "deadline_exceeded": DeadlineExceeded,
    "request_timeout": DeadlineExceeded,
    "cancelled": Cancelled,
    "internal": InternalError,
    "unknown": InternalError,
}
_BY_HTTP = {
    400: "bad_request",
    401: "unauthenticated",
    403: "permission_denied",
    404: "not_found",
    408: "request_timeout",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "invalid_argument",
    429: "resource_exhausted",
    499: "cancelled",
    502: "unavailable",
    503: "unavailable",
    504: "deadline_exceeded",
}
_AGENT_FIELD = re.compile(r"^agents\[(\d+)\]")


def error_class(code: str) -> type[CddmError]:
    return _BY_CODE.get(code, CddmError)


def retry_after_seconds(value: str | None, now: float | None = None) -> float | None:
    """A Retry-After header's wait in seconds: delta-seconds or an HTTP date."""
    if value is None or not value.strip():
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


def from_http(status: int, body: Any, headers: Any) -> CddmError:
    """The error of a non-2xx REST answer: the envelope's code, message and field where
    the body is the service's envelope, else the status's family."""
    envelope = body.get("error") if isinstance(body, dict) else None
    if isinstance(envelope, dict) and isinstance(envelope.get("code"), str):
        code = envelope["code"]
        message = str(envelope.get("message") or "")
        field = envelope.get("field")
    else:
        code = _BY_HTTP.get(status, "internal" if status >= 500 else "bad_request")
        message = f"HTTP {status}" + (f": {str(body)[:200]}" if body else "")
        field = None
    return error_class(code)(
        message,
        code=code,
        field=field if isinstance(field, str) else None,
        http_status=status,
        retry_after=retry_after_seconds(headers.get("retry-after")),
        protocol="rest",
    )


def from_grpc(status: Any, details: str | None, trailing: Any) -> CddmError:
    """The error of a failed gRPC call: ``status`` a ``grpc.StatusCode``, the field from
    the trailing metadata ``field`` (and a ``retry-after`` there, if any)."""
    name = str(getattr(status, "name", status))
    meta = {str(k).lower(): v for k, v in (trailing or ())}
    field = meta.get("field")
    if isinstance(field, bytes):
        field = field.decode("utf-8", "replace")
    message = details or name
    code = name.lower()
    if name == "RESOURCE_EXHAUSTED" and "larger than max" in message.lower():
        code = "payload_too_large"  # grpc's message size limit: retrying cannot help
    cls = error_class(code)
    if name == "UNAVAILABLE" and _is_connect_failure(message):
        cls = ConnectionFailed
    ra = meta.get("retry-after")
    return cls(
        message,
        code=code,
        field=field if isinstance(field, str) else None,
        grpc_status=name,
        retry_after=retry_after_seconds(ra.decode() if isinstance(ra, bytes) else ra),
        protocol="grpc",
    )


def _is_connect_failure(details: str) -> bool:
    low = details.lower()
    return any(
        s in low
        for s in ("failed to connect", "connection refused", "dns resolution failed", "connect:")
    )


def with_agent(exc: CddmError, ids: list[Any]) -> CddmError:
    """Point ``exc.agent_id`` at the agent its field ``agents[i]...`` names."""
    m = _AGENT_FIELD.match(exc.field or "")
    if m and int(m.group(1)) < len(ids):
        exc.agent_id = ids[int(m.group(1))]
    return exc
