"""Reader for the nuScenes prediction split in AgentFormer's label format (vehicles).

Layout on disk: ``{root}/{train,val,test}/scene-XXXX.txt``, one file per scene,
space separated, 18 columns, one row per (frame, vehicle), no header:

====  ==========================================================
col   meaning
====  ==========================================================
0     frame index (2 Hz: one step is :data:`DT` = 0.5 s)
1     track id (unique within the scene)
2     type: Car, Truck, Bus, Construction, Emergency
3-9   unused (-1)
10-12 box width, height, length (m)
13    x (m, global)
14    z (m)
15    y (m, global)
16    yaw (rad)
17    1.0 if the row is an official prediction sample of that vehicle, else 0.0
====  ==========================================================

The splits are the prediction challenge's: ``train`` (train), ``val`` (its
train_val, for selection) and ``test`` (the official val split, the benchmark).
Only prediction-target vehicles appear (no pedestrians, no ego vehicle).

The benchmark (the paper's setting, :data:`OBS_LEN` = 8 observed steps including
the current one, :data:`PRED_LEN` = 6 future steps) evaluates exactly the flagged
samples whose track has those 14 consecutive frames: :func:`load_windows` with
``samples_only=True``. Windows, features and the neighbour rule are the shared
code of :mod:`cddm.data.windows` and :mod:`cddm.data.neighbours`; only the reading
is here.

The data (CC BY-NC-SA 4.0, derived from nuScenes by Motional) is never part of
the repository: point the code at it with ``--data-root`` or
``CDDM_NUSCENES_ROOT`` (:func:`resolve_data_root`; there is no default).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from cddm.data.ethucy import DataError, Recording
from cddm.data.features import HEADING_EPS, Standardisation, last_step
from cddm.data.windows import WindowSet, build_windows

SPLITS: Final = ("train", "val", "test")

DT: Final = 0.5
"""Seconds per step (the labels' 2 Hz keyframes)."""

OBS_LEN: Final = 8
"""Observed steps including the current one: 4 s of history (the paper's setting)."""

PRED_LEN: Final = 6
"""Predicted steps: 3 s (the paper's setting)."""

TYPES: Final = ("Car", "Truck", "Bus", "Construction", "Emergency")
"""Vehicle types in the labels; :attr:`SceneLog.kind` indexes this tuple."""

NEIGHBOUR_RADIUS: Final = 40.0
"""Metres: the other vehicles present at the current step within this distance are an
ego's neighbours. Chosen on val by ``scripts/nuscenes_radius.py`` (docs/results.md): the
smallest candidate that holds 95% of the vehicles present at t0 that come within 10 m
of the ego in its 3 s future (96%; 30 m, Trajectron++'s vehicle radius, holds 91%:
oncoming traffic closes 40+ m in 3 s), at 2.3 neighbours per sample on average."""

FRAME: Final = "heading"
"""Vehicles are seen in their own heading frame (:data:`cddm.data.features.FRAMES`): a
short teacher run scored lower val errors than in the randomly rotated world frame
(``scripts/frame_ab.py``, docs/results.md)."""

CV_RESIDUAL: Final = True
"""Vehicle models predict the future's deviation from constant velocity (the last
observed step held): in the heading frame this scored lower val errors than the
future velocities themselves (``scripts/frame_ab.py``, docs/results.md)."""

DATA_ROOT_ENV: Final = "CDDM_NUSCENES_ROOT"
"""Environment variable consulted when no ``--data-root`` is given."""

_N_COLUMNS: Final = 18
_X, _Y, _YAW, _FLAG = 13, 15, 16, 17


def resolve_data_root(cli_value: str | None) -> Path:
    """``cli_value``, else ``$CDDM_NUSCENES_ROOT``; DataError when neither is set."""
    value = cli_value or os.environ.get(DATA_ROOT_ENV)
    if not value:
        raise DataError(
            f"no nuScenes data root: pass --data-root or set {DATA_ROOT_ENV} "
            "(the folder holding train/, val/ and test/ of the prediction split)"
        )
    return Path(value)


@dataclass(frozen=True, eq=False)
class SceneLog:
    """One scene file, rows sorted by ``(frame, track)``.

    Attributes:
        name: file stem, e.g. ``"scene-0103"``.
        frames: int64 ``[R]`` step index (one step = :data:`DT` s).
        track_ids: int64 ``[R]`` vehicle track id, unique within the scene.
        xy: float64 ``[R, 2]`` global position (m): columns 13 (x) and 15 (y).
        yaw: float64 ``[R]`` heading (rad).
        kind: int64 ``[R]`` index into :data:`TYPES`.
        sample: bool ``[R]`` True where the row is an official prediction sample.
    """

    name: str
    frames: np.ndarray
    track_ids: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    kind: np.ndarray
    sample: np.ndarray

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def recording(self, *, samples_only: bool) -> Recording:
        """The scene for the shared window code: every vehicle is a neighbour candidate;
        with ``samples_only`` only the flagged rows may be egos."""
        return Recording(
            name=self.name,
            frames=self.frames,
            ped_ids=self.track_ids,
            xy=self.xy,
            egos=self.sample if samples_only else None,
        )


def _parse_line(
    path: Path, lineno: int, line: str
) -> tuple[int, int, int, float, float, float, bool]:
    """One data line as ``(frame, track, kind, x, y, yaw, sample)`` or DataError."""
    where = f"{path}:{lineno}"
    parts = line.split()
    if len(parts) != _N_COLUMNS:
        raise DataError(f"{where}: expected {_N_COLUMNS} columns, got {len(parts)}")
    kind_name = parts[2]
    if kind_name not in TYPES:
        raise DataError(
            f"{where}: column 2 (type, numbered from 0) is {kind_name!r}, expected one of {TYPES}"
        )
    try:
        values = [float(p) for i, p in enumerate(parts) if i != 2]
    except ValueError:
        raise DataError(f"{where}: a numeric column is not a number in {parts!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise DataError(f"{where}: non-finite value in {parts!r}")
    frame, track = values[0], values[1]
    x, y, yaw, flag = (float(parts[i]) for i in (_X, _Y, _YAW, _FLAG))
    if not frame.is_integer() or frame < 0:
        raise DataError(f"{where}: frame index {parts[0]} is not a non-negative integer")
    if not track.is_integer():
        raise DataError(f"{where}: track id {parts[1]} is not an integer")
    if flag not in (0.0, 1.0):
        raise DataError(
            f"{where}: column 17 (prediction-sample flag, numbered from 0) is {parts[17]}, "
            "not 0 or 1"
        )
    return int(frame), int(track), TYPES.index(kind_name), x, y, yaw, flag == 1.0


def read_scene(path: Path) -> SceneLog:
    """Read one scene file (blank lines ignored). Malformed lines and duplicate
    ``(frame, track)`` rows raise :class:`DataError` naming ``path:line``."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(f"{path}: cannot read file ({exc})") from exc
    rows = []
    linenos = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            rows.append(_parse_line(path, lineno, line))
            linenos.append(lineno)
    frames = np.array([r[0] for r in rows], dtype=np.int64)
    tracks = np.array([r[1] for r in rows], dtype=np.int64)
    order = np.lexsort((tracks, frames))
    frames, tracks = frames[order], tracks[order]
    dup = np.flatnonzero((np.diff(frames) == 0) & (np.diff(tracks) == 0))
    if dup.size:
        first, second = sorted((linenos[order[dup[0]]], linenos[order[dup[0] + 1]]))
        raise DataError(
            f"{path}:{second}: duplicate row for frame {frames[dup[0]]} track "
            f"{tracks[dup[0]]} (first seen on line {first})"
        )

    def column(i: int, dtype: type) -> np.ndarray:
        return np.array([r[i] for r in rows], dtype=dtype)[order]

    return SceneLog(
        name=path.stem,
        frames=frames,
        track_ids=tracks,
        xy=np.stack([column(3, np.float64), column(4, np.float64)], axis=-1).reshape(-1, 2),
        yaw=column(5, np.float64),
        kind=column(2, np.int64),
        sample=column(6, bool),
    )


def split_dir(root: Path, split: str) -> Path:
    """``root/split`` after checking the split name and that it exists (DataError)."""
    if split not in SPLITS:
        raise DataError(f"unknown split {split!r}; valid splits are {', '.join(SPLITS)}")
    directory = Path(root) / split
    if not directory.is_dir():
        found = (
            f"{root} contains: {sorted(p.name for p in Path(root).iterdir() if p.is_dir())}"
            if Path(root).is_dir()
            else f"data root {root} does not exist"
        )
        raise DataError(
            f"{directory}: missing split directory ({found}); set the data root with "
            f"--data-root or {DATA_ROOT_ENV} (expected layout {{root}}/{{train,val,test}}/*.txt)"
        )
    return directory


def load_split(root: Path, split: str) -> list[SceneLog]:
    """Every scene file of ``root/split``, sorted by name (DataError if there is none)."""
    directory = split_dir(root, split)
    files = sorted(p for p in directory.iterdir() if p.suffix == ".txt" and p.is_file())
    if not files:
        raise DataError(f"{directory}: no .txt scene files")
    return [read_scene(p) for p in files]


def build_scene_windows(
    scenes: list[SceneLog],
    *,
    samples_only: bool,
    full_only: bool = True,
    min_obs: int = 2,
    radius: float = NEIGHBOUR_RADIUS,
) -> WindowSet:
    """Windows of the paper's setting (:data:`OBS_LEN` + :data:`PRED_LEN`) over ``scenes``.

    ``samples_only``: only the official prediction samples are egos (the benchmark, and
    selection on val); otherwise every vehicle at every step with a complete future and
    at least ``min_obs`` observed steps (``full_only``: all 8), which gives training
    more windows of the same distribution. Every vehicle present counts as a neighbour.
    """
    return build_windows(
        [s.recording(samples_only=samples_only) for s in scenes if len(s)],
        full_only=full_only,
        min_obs=min_obs,
        radius=radius,
        obs_len=OBS_LEN,
        pred_len=PRED_LEN,
    )


def load_windows(
    root: Path,
    split: str,
    *,
    samples_only: bool,
    full_only: bool = True,
    min_obs: int = 2,
    radius: float = NEIGHBOUR_RADIUS,
) -> WindowSet:
    """:func:`load_split` followed by :func:`build_scene_windows`."""
    return build_scene_windows(
        load_split(root, split),
        samples_only=samples_only,
        full_only=full_only,
        min_obs=min_obs,
        radius=radius,
    )


def _two_digits(x: float) -> float:
    """``x`` to two significant digits (constants that read as constants in a card)."""
    return float(f"{x:.2g}")


def standardisation_from(
    train: WindowSet, dt: float = DT, cv_residual: bool = CV_RESIDUAL
) -> Standardisation:
    """Vehicle scales measured on the training windows (train; train + val for the served
    ``trainval`` model; never test).

    Each scale is the per-component RMS over observed values (the std of one
    component after a random rotation; one scale for both components in the heading
    frame too): relative
    positions of the ego's and the neighbours' observed points to the ego's current
    position, velocities and accelerations as backward differences of observed
    consecutive points, and the future velocities the diffusion models (from the
    current position on; with ``cv_residual`` their deviation from the last observed
    step's velocity), so that the target is O(1). The heading's epsilon stays
    the pedestrians' 0.1 m/s: below it a vehicle is standing and its heading is noise.
    """

    def rms(v: np.ndarray) -> float:
        return float(np.sqrt(np.mean(v.astype(np.float64) ** 2) if v.size else 1.0))

    origin = train.hist[:, -1:, :]
    rel = [train.hist[train.hist_mask] - np.broadcast_to(origin, train.hist.shape)[train.hist_mask]]
    if train.nbr_hist.shape[0]:
        owner = np.repeat(np.arange(len(train)), train.nbr_counts)
        nbr_rel = train.nbr_hist - origin[owner]
        rel.append(nbr_rel[train.nbr_mask])
    both = train.hist_mask[:, 1:] & train.hist_mask[:, :-1]
    vel = np.diff(train.hist, axis=1) / dt  # [W, T-1, 2]
    acc_ok = both[:, 1:] & both[:, :-1]
    acc = np.diff(vel, axis=1) / dt
    fut = np.concatenate([origin, train.fut], axis=1)
    fut_vel = np.diff(fut, axis=1) / dt
    if cv_residual:
        fut_vel = fut_vel - last_step(train.hist, train.hist_mask).numpy()[:, None, :] / dt
    return Standardisation(
        pos_scale_m=_two_digits(rms(np.concatenate(rel))),
        vel_scale_m_s=_two_digits(rms(vel[both])),
        acc_scale_m_s2=_two_digits(rms(acc[acc_ok])),
        heading_eps_m_s=HEADING_EPS,
        future_vel_scale_m_s=_two_digits(rms(fut_vel)),
    )
