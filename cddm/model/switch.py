"""Which implementation a native-or-torch piece of the model runs: the native one where
it was built, unless the environment (for a whole process) or a :meth:`Switch.use`
block asks for torch's. Used by :mod:`cddm.model.dropout` and :mod:`cddm.model.trunk`."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Final, Literal

Impl = Literal["native", "torch"]
IMPLS: Final = ("native", "torch")


class Switch:
    """``env``: the environment variable that sets the process's default ("native" when
    unset); ``built``: whether the native module imported; ``what``: the piece, in words."""

    def __init__(self, env: str, built: bool, what: str) -> None:
        value = os.environ.get(env, "native")
        if value not in IMPLS:
            raise ValueError(f"{env} must be one of {IMPLS}, got {value!r}")
        self.built, self.what = built, what
        self._impl: Impl = value  # type: ignore[assignment]

    def current(self) -> Impl:
        """What runs now: native only where it is asked for and built."""
        return "native" if self._impl == "native" and self.built else "torch"

    @contextlib.contextmanager
    def use(self, impl: Impl) -> Iterator[None]:
        """Within the block, ``impl`` (where it can)."""
        if impl not in IMPLS:
            raise ValueError(f"{self.what} implementation must be one of {IMPLS}, got {impl!r}")
        before, self._impl = self._impl, impl
        try:
            yield
        finally:
            self._impl = before
