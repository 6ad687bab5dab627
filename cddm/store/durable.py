"""Writes that survive a kill or a power cut: whole or not at all, and on disk.

A file that a later step takes as done (an evaluation's result, a progress file that
hours of sampling went into, a registry version) is written to a temporary name of its
own writer, flushed and fsynced, renamed over its target, and the directory is fsynced
so the rename itself is durable. At every instant the target is either the old file or
the whole new one.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path


def fsync_dir(path: Path) -> None:
    """Make the entries of directory ``path`` (a rename into it) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    """Make the contents of file ``path`` durable."""
    with path.open("rb+") as fh:
        os.fsync(fh.fileno())


def temporary_name(path: Path) -> Path:
    """A name beside ``path`` that no other writer uses (pid and a random part), ending
    in ``.tmp`` so that cleaners and parkers can pass it over."""
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


def replace_synced(write: Callable[[Path], object], path: Path) -> None:
    """``write(tmp)`` to a temporary name beside ``path``, then fsync it, rename it over
    ``path`` and fsync the directory; the temporary file is removed if anything fails."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        write(tmp)
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_text_atomic(path: Path, text: str) -> None:
    """``text`` into ``path``, whole or not at all (see :func:`replace_synced`)."""
    replace_synced(lambda tmp: tmp.write_text(text), path)
