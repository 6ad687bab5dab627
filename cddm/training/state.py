"""Crash-safe training state on disk: ``state/state.safetensors`` + ``state/state.json``.

A save writes ``state.tmp/`` completely, then swaps it in with two renames;
at every instant either ``state/`` or ``state.old/`` is complete, and
:func:`latest_state` picks the one to resume from.

:func:`exclusive` keeps a second process from training into the same directory
(both would save state over each other's).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from torch import Tensor

from cddm.store import checkpoint

STATE_DIR = "state"
_TENSORS = "state.safetensors"
_META = "state.json"
_LOCK = ".lock"


@contextlib.contextmanager
def exclusive(out: Path) -> Iterator[None]:
    """Hold ``out``'s lock while a run trains into it; a second holder is refused with
    the pid of the first (the lock goes with the process, so a killed run leaves none)."""
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / _LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise RuntimeError(
                f"{out} is in use by another run (pid {holder}); wait for it or stop it"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def save_state(out: Path, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
    """Write the state of a run in ``out`` atomically (see the module docstring)."""
    tmp = out / (STATE_DIR + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)  # a save interrupted earlier
    tmp.mkdir(parents=True)
    checkpoint.save_tensors(tmp / _TENSORS, tensors)
    (tmp / _META).write_text(json.dumps(meta, indent=2) + "\n")
    final, old = out / STATE_DIR, out / (STATE_DIR + ".old")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def latest_state(out: Path) -> Path | None:
    """The complete state directory to resume from, if any."""
    for name in (STATE_DIR, STATE_DIR + ".old"):
        if (out / name / _META).is_file() and (out / name / _TENSORS).is_file():
            return out / name
    return None


def load_state(where: Path) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Tensors and metadata of a state directory from :func:`latest_state`."""
    meta: dict[str, Any] = json.loads((where / _META).read_text())
    return checkpoint.load_tensors(where / _TENSORS), meta
