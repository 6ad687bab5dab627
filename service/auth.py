"""Optional API-key authentication, the same for REST and gRPC.

Keys come from ``CDDM_API_KEYS`` (comma-separated) and/or ``CDDM_API_KEYS_FILE`` (one
per line, ``#`` comments); with none configured nothing is checked. A client presents
its key as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>`` (HTTP header or
gRPC metadata). Every configured key is compared in constant time, so neither a
match's position nor a prefix leaks through timing.
"""

from __future__ import annotations

import hmac
from collections.abc import Iterable
from pathlib import Path

from service.settings import Settings

MIN_KEY_CHARS = 16


class ApiKeys:
    def __init__(self, keys: Iterable[str]) -> None:
        self._keys = [k.encode() for k in keys]
        if not self._keys:
            raise ValueError("no API keys given")
        short = [k for k in self._keys if len(k) < MIN_KEY_CHARS]
        if short:
            raise ValueError(f"API keys must have at least {MIN_KEY_CHARS} characters")

    @classmethod
    def from_settings(cls, settings: Settings) -> ApiKeys | None:
        """The configured keys, or None when authentication is off; ValueError for a
        keys file that cannot be read or holds no key (a typo must not open the service)."""
        keys = [k.strip() for k in settings.api_keys.split(",") if k.strip()]
        if settings.api_keys_file:
            path = Path(settings.api_keys_file)
            try:
                lines = path.read_text().splitlines()
            except OSError as exc:
                raise ValueError(f"CDDM_API_KEYS_FILE {path}: {exc.strerror}") from None
            found = [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
            if not found:
                raise ValueError(f"CDDM_API_KEYS_FILE {path} holds no key")
            keys += found
        return cls(keys) if keys else None

    def accepts(self, presented: str | bytes | None) -> bool:
        if presented is None:
            return False
        given = presented.encode() if isinstance(presented, str) else presented
        ok = False
        for key in self._keys:  # all of them, whatever matched
            ok |= hmac.compare_digest(key, given)
        return ok


def presented_key(pairs: Iterable[tuple[str | bytes, str | bytes]]) -> bytes | None:
    """The key in ``Authorization: Bearer <key>`` or ``X-API-Key``, from header or metadata
    pairs (names in lower case, as ASGI and gRPC give them)."""
    for name, value in pairs:
        n = name.encode() if isinstance(name, str) else name
        v = value.encode() if isinstance(value, str) else value
        if n == b"x-api-key":
            return v.strip()
        if n == b"authorization":
            scheme, _, token = v.strip().partition(b" ")
            if scheme.lower() == b"bearer" and token.strip():
                return token.strip()
    return None
