"""Crash-safe training state on disk: ``state/state.safetensors`` + ``state/state.json``.

A save writes ``state.tmp/`` completely, then swaps it in with two renames;
at every instant either ``state/`` or ``state.old/`` is complete, and
:func:`latest_state` picks the one to resume from.

:func:`exclusive` keeps a second process from training into the same directory
(both would save state over each other's).

A run's best checkpoint (``best/``) is kept in step with its state: a new best
is written to ``best.staged/`` while the epoch is scored, swapped in only after
the state that names it is saved (:func:`promote_best`), and a resumed run
settles what a kill left (:func:`settle_best`). A kill at any instant leaves a
``best/`` that is whole and is the best epoch of the state the run resumes from.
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
BEST_DIR = "best"
_STAGED = ".staged"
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
    swap_in(tmp, out / STATE_DIR)


def swap_in(tmp: Path, final: Path) -> None:
    """Replace the directory ``final`` by the complete directory ``tmp`` with two renames:
    at every instant ``final`` or ``final.old`` is whole."""
    old = final.with_name(final.name + ".old")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def stage_best(out: Path) -> Path:
    """The empty directory a new best checkpoint is written to before the state naming it
    is saved (then :func:`promote_best`)."""
    staged = out / (BEST_DIR + _STAGED)
    shutil.rmtree(staged, ignore_errors=True)
    return staged


def _whole(directory: Path) -> bool:
    # a checkpoint's manifest is written last (cddm.store.checkpoint.save_checkpoint)
    return (directory / checkpoint.MANIFEST).is_file()


def promote_best(out: Path) -> None:
    """Swap a staged best checkpoint in as ``best/``, once the state that names it is saved."""
    staged = out / (BEST_DIR + _STAGED)
    if _whole(staged):
        swap_in(staged, out / BEST_DIR)


def best_for(out: Path, best_epoch: int) -> Path | None:
    """The whole best checkpoint that goes with a state whose best epoch is ``best_epoch``
    (0-based, as the state counts; a card counts from 1): of ``best.staged/`` (the state
    was saved after it, the swap had not happened), ``best/`` and ``best.old/`` (mid-swap),
    the first whose card names that epoch; where none does (a run from before the
    staging, killed with its best/ ahead of its state), ``best/``, else ``best.old/``,
    else the staged one: never none where one is whole."""
    staged, final, old = (out / (BEST_DIR + x) for x in (_STAGED, "", ".old"))
    whole = [d for d in (staged, final, old) if _whole(d)]
    for d in whole:
        if checkpoint.read_card(d).epoch == best_epoch + 1:
            return d
    return ([d for d in whole if d != staged] + whole + [None])[0]


def settle_best(out: Path, best_epoch: int) -> None:
    """Before a run resumes: make ``best/`` the checkpoint of its state's best epoch
    (:func:`best_for`) and drop what a kill left beside it (a staged best that the
    state never named: its epoch is trained again)."""
    keep = best_for(out, best_epoch)
    final, old = out / BEST_DIR, out / (BEST_DIR + ".old")
    if keep == old:  # (swap_in would clear best.old/ to move best/ aside)
        shutil.rmtree(final, ignore_errors=True)  # killed here: best.old/ is still taken
        old.rename(final)
    elif keep is not None and keep != final:
        swap_in(keep, final)
    shutil.rmtree(out / (BEST_DIR + _STAGED), ignore_errors=True)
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
