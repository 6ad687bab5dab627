"""Prediction windows (ego history, ego future, neighbour histories) over a split.

A window is one ego agent at one current step ``t0``: observed steps
``t0-obs_len+1 .. t0`` and future steps ``t0+1 .. t0+pred_len`` (ETH-UCY's
:data:`OBS_LEN` and :data:`PRED_LEN` by default; a dataset with another setting,
such as nuScenes' 8 + 6, passes its own). Everything for
a whole split is stored as flat numpy arrays (neighbours in CSR form) so that a
training epoch only indexes arrays.

Histories use only the contiguous run of presence that ends at ``t0``; steps
before a gap are masked out even if annotated. This is applied identically to
ego and neighbours, so every history is "left-padded" (masked prefix, observed
suffix), which is also the form the serving path produces. Padding and the
neighbour rule are :mod:`cddm.data.neighbours`, shared with the service.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from cddm.data.ethucy import Recording, load_split
from cddm.data.neighbours import NEIGHBOUR_RADIUS, csr_gather, left_pad, select_neighbours

OBS_LEN: Final = 8
"""Observed steps including the current one (3.2 s at DT = 0.4 s), standard ETH-UCY protocol."""

PRED_LEN: Final = 12
"""Predicted future steps (4.8 s at DT = 0.4 s), standard ETH-UCY protocol."""

MIN_OBS: Final = 2
"""Minimum observed steps for a training window: two points are needed for a velocity."""

__all__ = [
    "MIN_OBS",
    "NEIGHBOUR_RADIUS",
    "OBS_LEN",
    "PRED_LEN",
    "WindowSet",
    "build_windows",
    "load_windows",
]


@dataclass(frozen=True, eq=False)
class WindowSet:
    """All windows of a split as flat arrays.

    Shapes: ``W`` windows, ``E`` neighbour histories in total; ``T`` observed and
    ``P`` future steps (:attr:`obs_len`, :attr:`pred_len`: ETH-UCY's ``OBS_LEN`` and
    ``PRED_LEN`` unless the set was built with others).

    Attributes:
        hist: float32 ``[W, T, 2]`` ego world positions (m), oldest first;
            index ``T-1`` is the current step t0. Padded entries repeat the
            earliest observed position.
        hist_mask: bool ``[W, T]`` True where observed (a suffix of each row).
        fut: float32 ``[W, P, 2]`` ego world positions (m) at t0+1..t0+P.
        nbr_offsets: int64 ``[W+1]`` CSR offsets: window ``w`` owns neighbour rows
            ``nbr_offsets[w]:nbr_offsets[w+1]``, sorted by distance to the ego at t0
            (nearest first).
        nbr_hist: float32 ``[E, T, 2]`` neighbour world positions (m) over
            the ego's observed steps, padded like ``hist``.
        nbr_mask: bool ``[E, T]``; the last column is always True.
        recording_names: names of the source recordings (file stems).
        recording: int64 ``[W]`` index into ``recording_names``.
        ped_id: int64 ``[W]`` ego agent (pedestrian or track) id.
        t0: int64 ``[W]`` current step index (ETH-UCY: raw frame id = t0 * FRAME_STEP).
    """

    hist: np.ndarray
    hist_mask: np.ndarray
    fut: np.ndarray
    nbr_offsets: np.ndarray
    nbr_hist: np.ndarray
    nbr_mask: np.ndarray
    recording_names: tuple[str, ...]
    recording: np.ndarray
    ped_id: np.ndarray
    t0: np.ndarray

    def __post_init__(self) -> None:
        if self.hist.ndim != 3 or self.fut.ndim != 3:
            raise ValueError(f"WindowSet: hist {self.hist.shape} and fut {self.fut.shape}")
        w, t = self.hist.shape[:2]
        e = self.nbr_hist.shape[0]
        checks = {
            "hist": (self.hist.shape, (w, t, 2)),
            "hist_mask": (self.hist_mask.shape, (w, t)),
            "fut": (self.fut.shape, (w, self.fut.shape[1], 2)),
            "nbr_offsets": (self.nbr_offsets.shape, (w + 1,)),
            "nbr_mask": (self.nbr_mask.shape, (e, t)),
            "recording": (self.recording.shape, (w,)),
            "ped_id": (self.ped_id.shape, (w,)),
            "t0": (self.t0.shape, (w,)),
        }
        for name, (got, want) in checks.items():
            if got != want:
                raise ValueError(f"WindowSet.{name}: shape {got}, expected {want}")
        if self.nbr_hist.shape != (e, t, 2):
            raise ValueError(f"WindowSet.nbr_hist: shape {self.nbr_hist.shape}")
        if int(self.nbr_offsets[0]) != 0 or int(self.nbr_offsets[-1]) != e:
            raise ValueError("WindowSet.nbr_offsets must start at 0 and end at E")

    def __len__(self) -> int:
        return int(self.hist.shape[0])

    @property
    def obs_len(self) -> int:
        """Observed steps per window, the current one included."""
        return int(self.hist.shape[1])

    @property
    def pred_len(self) -> int:
        """Future steps per window."""
        return int(self.fut.shape[1])

    @property
    def nbr_counts(self) -> np.ndarray:
        """int64 ``[W]`` number of neighbours of each window."""
        return np.diff(self.nbr_offsets)

    def subset(self, idx: np.ndarray) -> WindowSet:
        """Windows ``idx`` (int array ``[K]``, any order, repeats allowed) as a new set."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        edges, offsets = csr_gather(self.nbr_offsets, idx)
        return WindowSet(
            hist=self.hist[idx],
            hist_mask=self.hist_mask[idx],
            fut=self.fut[idx],
            nbr_offsets=offsets,
            nbr_hist=self.nbr_hist[edges],
            nbr_mask=self.nbr_mask[edges],
            recording_names=self.recording_names,
            recording=self.recording[idx],
            ped_id=self.ped_id[idx],
            t0=self.t0[idx],
        )

    def summary(self) -> dict[str, float | int]:
        """Counts: windows, recordings, neighbours total / mean / max per window, mean obs steps."""
        counts = self.nbr_counts
        n = len(self)
        return {
            "windows": n,
            "recordings": len(self.recording_names),
            "neighbours_total": int(self.nbr_hist.shape[0]),
            "neighbours_mean": float(counts.mean()) if n else 0.0,
            "neighbours_max": int(counts.max()) if n else 0,
            "obs_steps_mean": float(self.hist_mask.sum(axis=1).mean()) if n else 0.0,
        }


def _run_lengths(present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive-presence run lengths for ``present`` bool ``[S, P]``.

    Returns ``(bwd, fwd)`` int64 ``[S, P]``: ``bwd[t, p]`` = number of consecutive
    present steps ending at t (0 if absent), ``fwd[t, p]`` = number starting at t.
    """
    steps = present.shape[0]
    bwd = np.zeros(present.shape, dtype=np.int64)
    fwd = np.zeros(present.shape, dtype=np.int64)
    run = np.zeros(present.shape[1], dtype=np.int64)
    for t in range(steps):
        run = np.where(present[t], run + 1, 0)
        bwd[t] = run
    run = np.zeros(present.shape[1], dtype=np.int64)
    for t in range(steps - 1, -1, -1):
        run = np.where(present[t], run + 1, 0)
        fwd[t] = run
    return bwd, fwd


def _gather_hist(
    pos: np.ndarray, bwd: np.ndarray, t: np.ndarray, p: np.ndarray, obs_len: int
) -> tuple[np.ndarray, np.ndarray]:
    """Histories of agents ``p`` ending at steps ``t`` (both int ``[N]``).

    Args:
        pos: float64 ``[S, P, 2]`` dense positions (NaN where absent).
        bwd: int64 ``[S, P]`` backward run lengths from :func:`_run_lengths`.

    Returns:
        float32 ``[N, obs_len, 2]`` positions left-padded with the earliest
        observed one, and bool ``[N, obs_len]`` mask.
    """
    steps = t[:, None] + np.arange(-obs_len + 1, 1)
    return left_pad(pos[np.maximum(steps, 0), p[:, None]], np.minimum(bwd[t, p], obs_len))


@dataclass(frozen=True, eq=False)
class _Part:
    """Windows of one recording before concatenation."""

    hist: np.ndarray
    hist_mask: np.ndarray
    fut: np.ndarray
    nbr_counts: np.ndarray
    nbr_hist: np.ndarray
    nbr_mask: np.ndarray
    ped_id: np.ndarray
    t0: np.ndarray


def _recording_windows(
    rec: Recording, need_obs: int, radius: float, obs_len: int, pred_len: int
) -> _Part:
    """All windows of one recording with at least ``need_obs`` observed steps, for the
    egos the recording allows (:attr:`Recording.egos`)."""
    step0 = int(rec.frames.min())
    n_steps = int(rec.frames.max()) - step0 + 1
    peds, col = np.unique(rec.ped_ids, return_inverse=True)
    pos = np.full((n_steps, peds.shape[0], 2), np.nan)
    pos[rec.frames - step0, col] = rec.xy
    present = np.zeros((n_steps, peds.shape[0]), dtype=bool)
    present[rec.frames - step0, col] = True
    bwd, fwd = _run_lengths(present)

    # fwd >= pred_len + 1: present at t0 and at all pred_len following steps.
    valid = (fwd >= pred_len + 1) & (bwd >= need_obs)
    if rec.egos is not None:  # e.g. nuScenes' official prediction samples only
        may = np.zeros(present.shape, dtype=bool)
        may[rec.frames - step0, col] = rec.egos
        valid &= may
    t, p = np.nonzero(valid)  # sorted by (t0, ped id)
    hist, hist_mask = _gather_hist(pos, bwd, t, p, obs_len)
    fut = pos[t[:, None] + np.arange(1, pred_len + 1), p[:, None]].astype(np.float32)

    # Every agent present at a step, in agent order (CSR over steps): the candidates.
    pt, pp = np.nonzero(present)
    row = np.full(present.shape, -1, dtype=np.int64)
    row[pt, pp] = np.arange(pt.shape[0])
    nbr_offsets, nbr_rows = select_neighbours(
        pos[pt, pp], np.searchsorted(pt, np.arange(n_steps + 1)), t, row[t, p], radius
    )
    nbr_hist, nbr_mask = _gather_hist(pos, bwd, pt[nbr_rows], pp[nbr_rows], obs_len)
    return _Part(
        hist=hist,
        hist_mask=hist_mask,
        fut=fut,
        nbr_counts=np.diff(nbr_offsets),
        nbr_hist=nbr_hist,
        nbr_mask=nbr_mask,
        ped_id=peds[p].astype(np.int64),
        t0=(t + step0).astype(np.int64),
    )


def build_windows(
    recordings: list[Recording],
    *,
    full_only: bool,
    min_obs: int = MIN_OBS,
    radius: float = NEIGHBOUR_RADIUS,
    obs_len: int = OBS_LEN,
    pred_len: int = PRED_LEN,
) -> WindowSet:
    """Build every window of ``recordings``.

    Args:
        recordings: output of :func:`cddm.data.ethucy.load_split` (or
            :func:`cddm.data.nuscenes.load_split`'s recordings).
        full_only: require all ``obs_len`` observed steps (evaluation protocol);
            otherwise at least ``min_obs`` (training).
        min_obs: minimum contiguous observed steps ending at t0 (1..obs_len),
            used only when ``full_only`` is False.
        radius: neighbour radius in metres (inclusive).
        obs_len: observed steps per window, the current one included.
        pred_len: future steps per window (the ego is present at all of them).
    """
    if obs_len < 1 or pred_len < 1:
        raise ValueError(f"obs_len and pred_len must be >= 1, got {obs_len}, {pred_len}")
    if not 1 <= min_obs <= obs_len:
        raise ValueError(f"min_obs must be in 1..{obs_len}, got {min_obs}")
    need_obs = obs_len if full_only else min_obs
    parts = [
        _recording_windows(r, need_obs, radius, obs_len, pred_len) for r in recordings if len(r)
    ]
    names = tuple(r.name for r in recordings if len(r))

    def cat(arrays: list[np.ndarray], empty: np.ndarray) -> np.ndarray:
        return np.concatenate(arrays) if arrays else empty

    counts = cat([q.nbr_counts for q in parts], np.zeros(0, dtype=np.int64))
    offsets = np.zeros(counts.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return WindowSet(
        hist=cat([q.hist for q in parts], np.zeros((0, obs_len, 2), np.float32)),
        hist_mask=cat([q.hist_mask for q in parts], np.zeros((0, obs_len), bool)),
        fut=cat([q.fut for q in parts], np.zeros((0, pred_len, 2), np.float32)),
        nbr_offsets=offsets,
        nbr_hist=cat([q.nbr_hist for q in parts], np.zeros((0, obs_len, 2), np.float32)),
        nbr_mask=cat([q.nbr_mask for q in parts], np.zeros((0, obs_len), bool)),
        recording_names=names,
        recording=cat(
            [np.full(q.t0.shape[0], i, dtype=np.int64) for i, q in enumerate(parts)],
            np.zeros(0, dtype=np.int64),
        ),
        ped_id=cat([q.ped_id for q in parts], np.zeros(0, dtype=np.int64)),
        t0=cat([q.t0 for q in parts], np.zeros(0, dtype=np.int64)),
    )


def load_windows(
    root: Path, scene: str, split: str, *, full_only: bool, min_obs: int = MIN_OBS
) -> WindowSet:
    """Convenience: :func:`load_split` followed by :func:`build_windows`."""
    return build_windows(load_split(root, scene, split), full_only=full_only, min_obs=min_obs)
