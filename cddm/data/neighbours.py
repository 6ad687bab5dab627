"""Who is whose neighbour, and how a short history is padded: the one rule
shared by training windows (:mod:`cddm.data.windows`) and the prediction
service (``service.validation``), so that both build the same encoder inputs.

The neighbour rule: at the current step, the neighbours of an ego agent are
the *other* agents present at that step whose distance to the ego is at most
``radius`` metres (inclusive), nearest first, ties broken by agent order (the
order in which the agents of the step are listed). Distances are taken in the
precision of the positions given (float64 for recordings and requests).

The padding rule: a history covers ``T`` steps ending now, of which only the
last ``n_obs`` are observed (the contiguous run of presence ending now); the
masked prefix repeats the earliest observed position, so finite differences
across the padding boundary are zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np

NEIGHBOUR_RADIUS: Final = 3.0
"""Metres; neighbours are agents present at t0 within this distance of the ego at t0
(the MID / Trajectron++ pedestrian attention radius)."""


def csr_gather(offsets: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of the CSR segments ``idx`` and the new offsets ``[len(idx)+1]``."""
    starts = offsets[idx]
    counts = offsets[idx + 1] - starts
    new_offsets = np.zeros(idx.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=new_offsets[1:])
    within = np.arange(new_offsets[-1], dtype=np.int64) - np.repeat(new_offsets[:-1], counts)
    return np.repeat(starts, counts) + within, new_offsets


def _nearest_within(
    xy: np.ndarray, ego: np.ndarray, cand: np.ndarray, ego_row: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """The rule itself, on candidate pairs: ego ``ego[i]`` (index into ``ego_row``,
    non-decreasing) may have row ``cand[i]`` of ``xy`` as a neighbour; the pairs of
    one ego are in agent order. Returns CSR ``(offsets [A+1], rows [E])``."""
    d = xy[cand] - xy[ego_row[ego]]
    dist = np.sqrt(np.add.reduce(d * d, axis=-1))  # what np.linalg.norm(d, axis=-1) computes
    keep = (cand != ego_row[ego]) & (dist <= radius)
    ego, cand, dist = ego[keep], cand[keep], dist[keep]
    order = np.lexsort((dist, ego))  # by ego, nearest first; stable, so ties keep agent order
    offsets = np.zeros(ego_row.shape[0] + 1, dtype=np.int64)
    np.cumsum(np.bincount(ego, minlength=ego_row.shape[0]), out=offsets[1:])
    return offsets, cand[order].astype(np.int64, copy=False)


def select_neighbours(
    xy: np.ndarray,
    step_offsets: np.ndarray,
    ego_step: np.ndarray,
    ego_row: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The neighbours of each ego at its current step (see the module docstring).

    Args:
        xy: float ``[K, 2]`` position of every agent present at a step, grouped
            by step and in agent order within a step.
        step_offsets: int ``[S+1]`` CSR offsets: step ``s`` lists the agents
            present at it as rows ``step_offsets[s]:step_offsets[s+1]`` of ``xy``.
        ego_step: int ``[A]`` the current step of each ego (index into steps).
        ego_row: int ``[A]`` the ego's own row of ``xy`` (within its step's rows).
        radius: metres, inclusive.

    Returns:
        ``(offsets, rows)``: int64 ``[A+1]`` CSR offsets and int64 ``[E]`` rows
        of ``xy``; ego ``a`` owns ``rows[offsets[a]:offsets[a+1]]``, nearest
        first, ties in agent order.
    """
    ego_step = np.asarray(ego_step, dtype=np.int64).reshape(-1)
    ego_row = np.asarray(ego_row, dtype=np.int64).reshape(-1)
    cand, cand_offsets = csr_gather(np.asarray(step_offsets, dtype=np.int64), ego_step)
    ego = np.repeat(np.arange(ego_step.shape[0]), np.diff(cand_offsets))
    return _nearest_within(xy, ego, cand, ego_row, radius)


def scene_neighbours(
    xy: np.ndarray, egos: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """The rule for one step at which every agent is present (the service's request),
    dense: ``xy`` float ``[N, 2]`` in agent order, ``egos`` int ``[A]`` rows of ``xy``.

    Returns ``(rows, valid)``: int64 ``[A, m]`` rows of ``xy`` of each ego's
    neighbours, nearest first and ties in agent order, and bool ``[A, m]`` (False
    past an ego's count); ``m`` is the largest count (0 when nobody has one). The
    same neighbours, in the same order, as :func:`select_neighbours` (tested): the
    distances are the same expression, and a stable sort along agent order by
    distance is what its lexsort does within one ego.
    """
    egos = np.asarray(egos, dtype=np.int64).reshape(-1)
    a = egos.shape[0]
    d = xy[None, :, :] - xy[egos][:, None, :]
    dist = np.sqrt(np.add.reduce(d * d, axis=-1))  # [A, N]
    keep = dist <= radius
    keep[np.arange(a), egos] = False
    counts = keep.sum(axis=1)
    m = int(counts.max(initial=0))
    order = np.argsort(np.where(keep, dist, np.inf), axis=1, kind="stable")[:, :m]
    return order.astype(np.int64, copy=False), np.arange(m) < counts[:, None]


def left_pad(window: np.ndarray, n_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left-pad histories whose last ``n_obs`` steps are observed.

    Args:
        window: float ``[N, T, 2]`` positions over the ``T`` steps ending now
            (oldest first); entries before the observed suffix may hold anything
            (NaN included).
        n_obs: int ``[N]`` observed steps of each row, in ``1..T``.

    Returns:
        float32 ``[N, T, 2]`` positions with the unobserved prefix replaced by
        the earliest observed position, and bool ``[N, T]`` mask (True where
        observed, a suffix of each row).
    """
    n, t = window.shape[0], window.shape[1]
    n_obs = np.asarray(n_obs, dtype=np.int64).reshape(-1)
    if n_obs.shape[0] != n:
        raise ValueError(f"n_obs has {n_obs.shape[0]} rows, window {n}")
    if n and (int(n_obs.min()) < 1 or int(n_obs.max()) > t):
        raise ValueError(f"n_obs must be in 1..{t}")
    first = t - n_obs
    mask = np.arange(t)[None, :] >= first[:, None]
    earliest = window[np.arange(n), first]
    padded = np.where(mask[:, :, None], window, earliest[:, None, :])
    return padded.astype(np.float32), mask


def pad_histories(histories: Sequence[np.ndarray], length: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`left_pad` of variable-length histories (each ``[n_i, 2]``, ``1 <= n_i <= length``,
    oldest first, the last point now) into float32 ``[N, length, 2]`` and a bool mask."""
    n_obs = np.array([h.shape[0] for h in histories], np.int64)
    if n_obs.size and (int(n_obs.min()) < 1 or int(n_obs.max()) > length):
        i = int(np.flatnonzero((n_obs < 1) | (n_obs > length))[0])
        raise ValueError(f"history {i} has {n_obs[i]} points, expected 1..{length}")
    if n_obs.size and int(n_obs.min()) == length:  # all full: nothing to pad
        return np.stack(histories).astype(np.float32), np.ones((n_obs.size, length), bool)
    window = np.zeros((len(histories), length, 2), np.float64)
    for i, h in enumerate(histories):
        window[i, length - h.shape[0] :] = h
    return left_pad(window, n_obs)
