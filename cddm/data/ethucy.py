"""Reader for the raw ETH-UCY pedestrian files (Social-GAN leave-one-out splits).

Layout on disk: ``{root}/{scene}/{train,val,test}/*.txt``. Every file is
whitespace-separated (tabs in the published files), has no header and holds four
float columns ``frame_id ped_id x y`` with ``x, y`` in world metres. Annotated
frame ids step by :data:`FRAME_STEP`; one annotation step lasts :data:`DT`
seconds.

The data itself is never part of the repository; point the code at it with
``--data-root`` or the ``CDDM_DATA_ROOT`` environment variable (see
:func:`resolve_data_root`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

SCENES: Final = ("eth", "hotel", "univ", "zara1", "zara2")
"""The five leave-one-out scenes; each one names the held-out test scene."""

SPLITS: Final = ("train", "val", "test")

# Pseudo-scene: the union of all five scenes' train (or val) recordings, for the serving model.
ALL_SCENES: Final = "all"
"""Split directories inside each scene directory."""

DT: Final = 0.4
"""Seconds per annotation step (2.5 Hz), as in Social GAN / Trajectron++ / MID."""

FRAME_STEP: Final = 10
"""Raw frame ids advance by 10 between annotations; step index = frame_id // 10."""

DATA_ROOT_ENV: Final = "CDDM_DATA_ROOT"
"""Environment variable consulted when no ``--data-root`` is given."""

DEFAULT_DATA_ROOT: Final = Path("data") / "eth_ucy"
"""Fallback root, relative to the working directory (never an absolute path)."""

_N_COLUMNS: Final = 4  # frame_id, ped_id, x, y


class DataError(ValueError):
    """Malformed or missing ETH-UCY data; the message names the file (and line)."""


def resolve_data_root(cli_value: str | None) -> Path:
    """Return the data root: ``cli_value``, else ``$CDDM_DATA_ROOT``, else ``./data/eth_ucy``.

    Empty strings count as unset. The path is not checked for existence here.
    """
    if cli_value:
        return Path(cli_value)
    env = os.environ.get(DATA_ROOT_ENV)
    if env:
        return Path(env)
    return DEFAULT_DATA_ROOT


@dataclass(frozen=True, eq=False)
class Recording:
    """One raw annotation file.

    Attributes:
        name: file stem, e.g. ``"biwi_eth"``.
        frames: int64 ``[R]`` step index (``frame_id // FRAME_STEP``; one step = DT s).
        ped_ids: int64 ``[R]`` pedestrian id, unique per file.
        xy: float64 ``[R, 2]`` world position in metres.

    Rows are sorted by ``(frame, ped)`` and no ``(frame, ped)`` pair repeats.
    Positions are NOT mean-subtracted (unlike Trajectron++/MID preprocessing):
    every window is later expressed relative to its ego agent's current
    position, so a per-file offset would have no effect.
    """

    name: str
    frames: np.ndarray
    ped_ids: np.ndarray
    xy: np.ndarray
    egos: np.ndarray | None = None
    """bool ``[R]``: the rows whose agent may be a window's ego at that step (every
    agent still counts as a neighbour); None: all of them. nuScenes sets it to the
    official prediction samples."""

    def __post_init__(self) -> None:
        n = self.frames.shape[0]
        if self.frames.shape != (n,) or self.ped_ids.shape != (n,) or self.xy.shape != (n, 2):
            raise ValueError(
                f"Recording {self.name!r}: inconsistent shapes frames={self.frames.shape} "
                f"ped_ids={self.ped_ids.shape} xy={self.xy.shape}"
            )
        if self.egos is not None and self.egos.shape != (n,):
            raise ValueError(f"Recording {self.name!r}: egos {self.egos.shape}, rows {n}")

    def __len__(self) -> int:
        return int(self.frames.shape[0])


def _parse_line(path: Path, lineno: int, line: str) -> tuple[int, int, float, float]:
    """Parse one non-empty data line into ``(step, ped_id, x, y)`` or raise DataError."""
    where = f"{path}:{lineno}"
    parts = line.split()
    if len(parts) != _N_COLUMNS:
        raise DataError(f"{where}: expected {_N_COLUMNS} numeric columns, got {len(parts)}")
    try:
        frame, ped, x, y = (float(p) for p in parts)
    except ValueError:
        raise DataError(
            f"{where}: expected {_N_COLUMNS} numeric columns, got non-numeric value in {parts!r}"
        ) from None
    if not all(math.isfinite(v) for v in (frame, ped, x, y)):
        raise DataError(f"{where}: non-finite value in {parts!r}")
    if not frame.is_integer() or int(frame) % FRAME_STEP != 0:
        raise DataError(f"{where}: frame id {parts[0]} is not a multiple of {FRAME_STEP}")
    if not ped.is_integer():
        raise DataError(f"{where}: pedestrian id {parts[1]} is not an integer")
    return int(frame) // FRAME_STEP, int(ped), x, y


def read_recording(path: Path) -> Recording:
    """Read one raw file into a :class:`Recording` (rows sorted by frame, then ped).

    Blank lines are ignored; any other malformed line raises :class:`DataError`
    with ``path:line`` in the message, as do duplicate ``(frame, ped)`` rows.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(f"{path}: cannot read file ({exc})") from exc
    steps: list[int] = []
    peds: list[int] = []
    xs: list[float] = []
    ys: list[float] = []
    linenos: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        step, ped, x, y = _parse_line(path, lineno, line)
        steps.append(step)
        peds.append(ped)
        xs.append(x)
        ys.append(y)
        linenos.append(lineno)
    frames = np.asarray(steps, dtype=np.int64)
    ped_ids = np.asarray(peds, dtype=np.int64)
    xy = np.stack([np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)], axis=-1)
    xy = xy.reshape(-1, 2)
    order = np.lexsort((ped_ids, frames))
    frames, ped_ids, xy = frames[order], ped_ids[order], xy[order]
    dup = np.flatnonzero((np.diff(frames) == 0) & (np.diff(ped_ids) == 0))
    if dup.size:
        first, second = sorted((linenos[order[dup[0]]], linenos[order[dup[0] + 1]]))
        raise DataError(
            f"{path}:{second}: duplicate row for frame {frames[dup[0]] * FRAME_STEP} "
            f"ped {ped_ids[dup[0]]} (first seen on line {first})"
        )
    return Recording(name=path.stem, frames=frames, ped_ids=ped_ids, xy=xy)


def _list_dirs(path: Path) -> list[str]:
    """Sorted names of the sub-directories of ``path`` (empty if it does not exist)."""
    if not path.is_dir():
        return []
    return sorted(p.name for p in path.iterdir() if p.is_dir())


def split_dir(root: Path, scene: str, split: str) -> Path:
    """Return ``root/scene/split`` after validating names and existence (DataError otherwise)."""
    if scene not in SCENES:
        raise DataError(f"unknown scene {scene!r}; valid scenes are {', '.join(SCENES)}")
    if split not in SPLITS:
        raise DataError(f"unknown split {split!r}; valid splits are {', '.join(SPLITS)}")
    root = Path(root)
    directory = root / scene / split
    if not directory.is_dir():
        if not root.is_dir():
            found = f"data root {root} does not exist"
        else:
            scene_dir = root / scene
            parent = scene_dir if scene_dir.is_dir() else root
            found = f"{parent} contains: {_list_dirs(parent) or 'no directories'}"
        raise DataError(
            f"{directory}: missing scene/split directory ({found}); set the data root with "
            f"--data-root or the {DATA_ROOT_ENV} environment variable "
            f"(expected layout {{root}}/{{scene}}/{{train,val,test}}/*.txt)"
        )
    return directory


def load_split(root: Path, scene: str, split: str) -> list[Recording]:
    """Read every ``*.txt`` of ``root/scene/split``, sorted by file name.

    ``scene="all"`` (train and val only) is the union of the five scenes'
    splits with each recording file taken once (the leave-one-out splits share
    files by name and content): every recording's train (or val) portion. It
    is for the serving model, which therefore never enters the benchmark.

    Raises :class:`DataError` for an unknown scene/split, a missing directory or
    a directory with no ``.txt`` files.
    """
    if scene == ALL_SCENES:
        if split == "test":
            raise DataError(
                "scene 'all' has no test split: every scene's test recording is in the "
                "other scenes' train splits"
            )
        by_name: dict[str, Path] = {}
        for sc in SCENES:
            for p in sorted(split_dir(root, sc, split).glob("*.txt")):
                by_name.setdefault(p.name, p)
        return [read_recording(by_name[n]) for n in sorted(by_name)]
    directory = split_dir(root, scene, split)
    files = sorted(p for p in directory.iterdir() if p.suffix == ".txt" and p.is_file())
    if not files:
        raise DataError(f"{directory}: no .txt files in split directory")
    return [read_recording(p) for p in files]
