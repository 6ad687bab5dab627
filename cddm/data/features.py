"""Model inputs and targets (torch), shared by training and the prediction service.

Training batches come from :func:`collate` (a :class:`~cddm.data.windows.WindowSet`);
serving batches from :func:`batch_from_positions`. Both go through
:func:`state_features` and :func:`future_velocity`, so features are computed
identically in both paths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, NamedTuple

import numpy as np
import torch
from torch import Tensor

from cddm.data.ethucy import DT
from cddm.data.windows import OBS_LEN, PRED_LEN, WindowSet

POS_SCALE: Final = 1.0
"""Metres; relative positions are already O(1-10) m (Trajectron++ pedestrian standardisation)."""

VEL_SCALE: Final = 2.0
"""m/s; Trajectron++ pedestrian velocity std, walking speed is ~1.3 m/s."""

ACC_SCALE: Final = 1.0
"""m/s^2; Trajectron++ pedestrian acceleration std."""

HEADING_EPS: Final = 0.1
"""m/s; speeds well below this give a heading vector shrinking to 0 instead of noise."""

FUT_VEL_SCALE: Final = 1.0
"""m/s; measured per-component future velocity std on the five train splits is
0.34-1.02 m/s before rotation (~0.6-0.8 after random rotation), so the
diffusion target is O(1) without rescaling."""

STATE_DIM: Final = 8
"""Per-step features: rel. position (2), velocity (2), acceleration (2), heading (2)."""

FRAMES: Final = ("world", "heading")
"""The frame a model sees each agent in. ``world``: the world's axes, every training
window rotated at random about the agent's current position (MID's pedestrians); the
model has to learn that the world's orientation carries no information. ``heading``:
rotated about the current position so that the agent's current heading is +x (the
agent-centric frame of vehicle forecasting); the model's answer is rotated back.
Vehicles use ``heading`` (``scripts/frame_ab.py`` compares the two on nuScenes val)."""

HEADING_MIN_SPEED: Final = 0.5
"""m/s; below it the last step's displacement is annotation noise rather than a heading,
and the heading frame falls back to the whole observed history's displacement."""

HEADING_MIN_TRAVEL: Final = 0.5
"""m; the whole history's displacement below which an agent has no heading to align
(the world's axes are kept)."""


@dataclass(frozen=True)
class Standardisation:
    """The scales that make a dataset's features and diffusion target O(1), part of a
    model's serving contract (its card): pedestrians use the constants above; a
    vehicle model's are computed on its train split (:func:`cddm.data.nuscenes.
    standardisation_from`)."""

    pos_scale_m: float = POS_SCALE
    vel_scale_m_s: float = VEL_SCALE
    acc_scale_m_s2: float = ACC_SCALE
    heading_eps_m_s: float = HEADING_EPS
    future_vel_scale_m_s: float = FUT_VEL_SCALE

    def __post_init__(self) -> None:
        for name, value in self.to_dict().items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"standardisation {name} must be a positive number, got {value}")

    def to_dict(self) -> dict[str, float]:
        return {
            "pos_scale_m": self.pos_scale_m,
            "vel_scale_m_s": self.vel_scale_m_s,
            "acc_scale_m_s2": self.acc_scale_m_s2,
            "heading_eps_m_s": self.heading_eps_m_s,
            "future_vel_scale_m_s": self.future_vel_scale_m_s,
        }

    @classmethod
    def from_dict(cls, d: dict[str, float]) -> Standardisation:
        return cls(**{k: float(d[k]) for k in cls().to_dict()})


PEDESTRIAN: Final = Standardisation()
"""ETH-UCY's (Trajectron++'s pedestrian standardisation)."""


def _backward_diff(x: Tensor, mask: Tensor, dt: float) -> Tensor:
    """Backward difference along dim -2 where both ends are observed, else 0.

    A step whose predecessor is unobserved (the first observed step of a run)
    takes the value of the next step when that one is defined, so a 2-point
    history gets a constant velocity.

    Args:
        x: ``[..., T, 2]``; mask: bool ``[..., T]``.

    Returns:
        ``[..., T, 2]`` (zero at masked steps).
    """
    diff = torch.zeros_like(x)
    both = torch.zeros_like(mask)
    diff[..., 1:, :] = (x[..., 1:, :] - x[..., :-1, :]) / dt
    both[..., 1:] = mask[..., 1:] & mask[..., :-1]
    out = torch.where(both[..., None], diff, torch.zeros_like(diff))
    if x.shape[-2] > 1:
        # First observed step of a run: borrow the (defined) value of the next step.
        start = mask.clone()
        start[..., 1:] = mask[..., 1:] & ~mask[..., :-1]
        borrow = torch.zeros_like(mask)
        borrow[..., :-1] = start[..., :-1] & both[..., 1:]
        shifted = torch.zeros_like(out)
        shifted[..., :-1, :] = out[..., 1:, :]
        out = torch.where(borrow[..., None], shifted, out)
    return out


def state_features(
    pos: Tensor, mask: Tensor, origin: Tensor, dt: float = DT, std: Standardisation = PEDESTRIAN
) -> Tensor:
    """Standardised per-step state ``[rel_pos, vel, acc, heading]``.

    Args:
        pos: ``[..., T, 2]`` world positions (m); values at masked steps are ignored
            (they may even be NaN).
        mask: bool ``[..., T]`` True where observed.
        origin: ``[..., 2]`` (broadcastable against ``pos[..., 0, :]``) position
            subtracted from ``pos``, e.g. ego ``[B, 2]`` for ego ``[B, T, 2]`` or
            ``[B, 1, 2]`` for neighbours ``[B, M, T, 2]``.
        dt: seconds per step.
        std: the scales (pedestrians' by default).

    Returns:
        ``[..., T, STATE_DIM]``: ``(pos-origin)/pos_scale`` (m), ``vel/vel_scale``
        (m/s), ``acc/acc_scale`` (m/s^2), and the heading
        ``vel / sqrt(|vel|^2 + heading_eps^2)``. The heading is a smooth unit
        vector for walking agents that fades to 0 for a standing one, where
        ``atan2`` of a near-zero velocity would be pure annotation noise.
        Velocity and acceleration are backward differences over observed pairs
        only (see :func:`_backward_diff`). All features are 0 at masked steps.
    """
    mask = mask.bool()
    safe = torch.where(mask[..., None], pos, torch.zeros_like(pos))
    vel = _backward_diff(safe, mask, dt)
    acc = _backward_diff(vel, mask, dt)
    heading = vel / torch.sqrt((vel * vel).sum(-1, keepdim=True) + std.heading_eps_m_s**2)
    rel = (safe - origin[..., None, :]) / std.pos_scale_m
    feats = torch.cat([rel, vel / std.vel_scale_m_s, acc / std.acc_scale_m_s2, heading], dim=-1)
    return torch.where(mask[..., None], feats, torch.zeros_like(feats))


def _backward_diff_np(x: np.ndarray, mask: np.ndarray, dt: float) -> np.ndarray:
    """:func:`_backward_diff` in NumPy, operation for operation (the same float32 results)."""
    diff = np.zeros_like(x)
    both = np.zeros_like(mask)
    diff[..., 1:, :] = (x[..., 1:, :] - x[..., :-1, :]) / np.float32(dt)
    both[..., 1:] = mask[..., 1:] & mask[..., :-1]
    out = np.where(both[..., None], diff, np.float32(0.0))
    if x.shape[-2] > 1:
        start = mask.copy()
        start[..., 1:] = mask[..., 1:] & ~mask[..., :-1]
        borrow = np.zeros_like(mask)
        borrow[..., :-1] = start[..., :-1] & both[..., 1:]
        shifted = np.zeros_like(out)
        shifted[..., :-1, :] = out[..., 1:, :]
        out = np.where(borrow[..., None], shifted, out)
    return out


def state_features_np(
    pos: np.ndarray,
    mask: np.ndarray,
    origin: np.ndarray,
    dt: float = DT,
    std: Standardisation = PEDESTRIAN,
) -> np.ndarray:
    """:func:`state_features` in NumPy for serving: bit for bit the same float32 values
    (tested), in ~20 array operations instead of ~60 tiny torch ops (~10x faster on
    one request's shapes)."""
    pos = np.asarray(pos, np.float32)
    mask = np.asarray(mask, bool)
    origin = np.asarray(origin, np.float32)
    safe = np.where(mask[..., None], pos, np.float32(0.0))
    vel = _backward_diff_np(safe, mask, dt)
    acc = _backward_diff_np(vel, mask, dt)
    norm = (vel * vel).sum(-1, keepdims=True) + np.float32(std.heading_eps_m_s**2)
    # torch's vectorised sqrt is within 1 ulp of IEEE's, not always equal: take torch's
    heading = vel / torch.from_numpy(norm).sqrt_().numpy()
    rel = (safe - origin[..., None, :]) / np.float32(std.pos_scale_m)
    feats = np.concatenate(
        [
            rel,
            vel / np.float32(std.vel_scale_m_s),
            acc / np.float32(std.acc_scale_m_s2),
            heading,
        ],
        axis=-1,
    )
    return np.where(mask[..., None], feats, np.float32(0.0)).astype(np.float32, copy=False)


def future_velocity(
    fut: Tensor, origin: Tensor, dt: float = DT, std: Standardisation = PEDESTRIAN
) -> Tensor:
    """Standardised future velocities ``[..., P, 2]`` from positions ``fut [..., P, 2]``.

    ``v_t = (p_t - p_{t-1}) / dt / future_vel_scale`` with ``p_0 = origin [..., 2]``
    (the current position). Inverse of :func:`integrate_velocity`.
    """
    prev = torch.cat([origin[..., None, :], fut[..., :-1, :]], dim=-2)
    return (fut - prev) / (dt * std.future_vel_scale_m_s)


def integrate_velocity(
    vel_std: Tensor, origin: Tensor, dt: float = DT, std: Standardisation = PEDESTRIAN
) -> Tensor:
    """Positions ``[..., P, 2]`` (m) from standardised velocities ``[..., P, 2]``.

    Single integrator: ``p_t = origin + dt * cumsum(v * future_vel_scale)``, the
    exact inverse of :func:`future_velocity`; ``origin`` is ``[..., 2]``.
    """
    return origin[..., None, :] + dt * torch.cumsum(vel_std * std.future_vel_scale_m_s, dim=-2)


@dataclass(frozen=True, eq=False)
class Batch:
    """One model batch; ``B`` windows, ``M >= 1`` neighbour slots, ``T`` observed and
    ``P`` future steps (ETH-UCY: ``OBS_LEN`` and ``PRED_LEN``; nuScenes: 8 and 6).

    Attributes:
        hist: float32 ``[B, T, STATE_DIM]`` ego features (origin = ego current position).
        hist_mask: bool ``[B, T]``.
        nbr: float32 ``[B, M, T, STATE_DIM]`` neighbour features relative to
            the ego's current position.
        nbr_mask: bool ``[B, M, T]``; an all-False row is an empty slot.
        fut_vel: float32 ``[B, P, 2]`` standardised target velocities
            (zeros at inference).
        fut_pos: float32 ``[B, P, 2]`` absolute future positions (m) in the
            (possibly rotated) world frame (zeros at inference).
        origin: float32 ``[B, 2]`` ego current position (world m); rotation is
            about this point, so it is unchanged by augmentation.
        rotation: float32 ``[B, 2, 2]``, the rotation (world offsets to the model's
            frame) that :func:`batch_from_positions` applied to a ``heading``-frame
            model's inputs, undone on its answers (:attr:`placement`); None when the
            inputs are in the caller's frame (every training batch: there the
            rotation is part of the window).
        drift: float32 ``[B, 2]``, for a model that predicts the deviation from
            constant velocity (``cv_residual``): the ego's last observed step (m per
            step, in the batch's frame; 0 without one), which ``fut_vel`` excludes and
            the model's positions get back (:attr:`placement`); else None.
    """

    hist: Tensor
    hist_mask: Tensor
    nbr: Tensor
    nbr_mask: Tensor
    fut_vel: Tensor
    fut_pos: Tensor
    origin: Tensor
    rotation: Tensor | None = None
    drift: Tensor | None = None

    def __post_init__(self) -> None:
        b = self.hist.shape[0]
        t = self.hist.shape[1] if self.hist.dim() == 3 else -1
        p = self.fut_pos.shape[1] if self.fut_pos.dim() == 3 else -1
        m = self.nbr.shape[1] if self.nbr.dim() == 4 else -1
        want = {
            "hist": (self.hist, (b, t, STATE_DIM), torch.float32),
            "hist_mask": (self.hist_mask, (b, t), torch.bool),
            "nbr": (self.nbr, (b, m, t, STATE_DIM), torch.float32),
            "nbr_mask": (self.nbr_mask, (b, m, t), torch.bool),
            "fut_vel": (self.fut_vel, (b, p, 2), torch.float32),
            "fut_pos": (self.fut_pos, (b, p, 2), torch.float32),
            "origin": (self.origin, (b, 2), torch.float32),
        }
        for name, (tensor, shape, dtype) in want.items():
            if tuple(tensor.shape) != shape or tensor.dtype != dtype:
                raise ValueError(
                    f"Batch.{name}: got {tuple(tensor.shape)} {tensor.dtype}, "
                    f"expected {shape} {dtype}"
                )
        if self.rotation is not None and (
            tuple(self.rotation.shape) != (b, 2, 2) or self.rotation.dtype != torch.float32
        ):
            raise ValueError(
                f"Batch.rotation: got {tuple(self.rotation.shape)} {self.rotation.dtype}, "
                f"expected {(b, 2, 2)} torch.float32"
            )
        if self.drift is not None and (
            tuple(self.drift.shape) != (b, 2) or self.drift.dtype != torch.float32
        ):
            raise ValueError(
                f"Batch.drift: got {tuple(self.drift.shape)} {self.drift.dtype}, "
                f"expected {(b, 2)} torch.float32"
            )
        if m < 1:
            raise ValueError("Batch.nbr needs at least one (possibly empty) neighbour slot")
        if t < 1 or p < 1:
            raise ValueError(f"Batch: {t} observed and {p} future steps")

    def __len__(self) -> int:
        return int(self.hist.shape[0])

    @property
    def placement(self) -> Placement:
        """How the model's positions for this batch map to the caller's world."""
        return Placement(self.origin, self.rotation, self.drift)

    def to(self, device: torch.device | str) -> Batch:
        """Copy of the batch with every tensor on ``device``."""
        return Batch(
            hist=self.hist.to(device),
            hist_mask=self.hist_mask.to(device),
            nbr=self.nbr.to(device),
            nbr_mask=self.nbr_mask.to(device),
            fut_vel=self.fut_vel.to(device),
            fut_pos=self.fut_pos.to(device),
            origin=self.origin.to(device),
            rotation=None if self.rotation is None else self.rotation.to(device),
            drift=None if self.drift is None else self.drift.to(device),
        )


def _make_batch(
    ego: Tensor,
    ego_mask: Tensor,
    nbr: Tensor,
    nbr_mask: Tensor,
    fut: Tensor,
    dt: float,
    std: Standardisation,
    cv_residual: bool = False,
) -> Batch:
    """Features from world positions: ego ``[B, T, 2]``, nbr ``[B, M, T, 2]``, fut ``[B, P, 2]``.

    The training batches' inputs (serving computes the same in NumPy,
    :func:`batch_from_positions`). ``cv_residual``: the target is the future's
    deviation from holding the last observed step (:func:`last_step`).
    """
    origin = ego[:, -1, :]
    drift = last_step(ego, ego_mask) if cv_residual else None
    ahead = 0 if drift is None else _ahead(fut.shape[-2]) * drift[:, None, :]
    fut_pos, fut_vel = fut, future_velocity(fut - ahead, origin, dt, std)
    return Batch(
        hist=state_features(ego, ego_mask, origin, dt, std),
        hist_mask=ego_mask,
        nbr=state_features(nbr, nbr_mask, origin[:, None, :], dt, std),
        nbr_mask=nbr_mask,
        fut_vel=fut_vel,
        fut_pos=fut_pos,
        origin=origin,
        drift=drift,
    )


def _ahead(steps: int, device: torch.device | str = "cpu") -> Tensor:
    """``[P, 1]`` float32 1..P: how many steps ahead each future step is."""
    return torch.arange(1, steps + 1, dtype=torch.float32, device=device)[:, None]


def last_step(ego: Tensor | np.ndarray, mask: Tensor | np.ndarray) -> Tensor:
    """float32 ``[B, 2]``: each ego's last observed step ``p_T - p_{T-1}`` (m) where both
    points are observed, else 0; the constant-velocity future that a ``cv_residual``
    model predicts the deviation from is ``p_T + k * last_step``. From ``ego`` [B, T, 2]
    and bool ``mask`` [B, T] (torch or NumPy: the same float32 values)."""
    ego_np = np.asarray(ego, np.float32)
    mask_np = np.asarray(mask, bool)
    b = ego_np.shape[0]
    if ego_np.shape[1] < 2:
        return torch.zeros(b, 2)
    both = mask_np[:, -1] & mask_np[:, -2]
    step = np.where(both[:, None], ego_np[:, -1] - ego_np[:, -2], np.float32(0.0))
    return torch.from_numpy(np.ascontiguousarray(step, np.float32))


def random_rotations(n: int, generator: torch.Generator | None) -> Tensor:
    """``[n, 2, 2]`` float32 rotation matrices with angles uniform in [0, 2*pi)."""
    theta = torch.rand(n, generator=generator, dtype=torch.float64) * (2.0 * math.pi)
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2).float()


def heading_rotations_np(pos: np.ndarray, mask: np.ndarray, dt: float) -> np.ndarray:
    """float32 ``[B, 2, 2]`` rotations ``R`` taking world offsets to each agent's heading
    frame (``R @ d`` for a column offset ``d``): the agent's heading becomes +x.

    Args:
        pos: ``[B, T, 2]`` world positions, the last step the current (observed) one;
            values at masked steps are ignored. mask: bool ``[B, T]``.

    The heading is the last step's displacement where both ends are observed and the
    speed is at least :data:`HEADING_MIN_SPEED`; else the displacement from the first
    observed point, if at least :data:`HEADING_MIN_TRAVEL`; else none (identity).
    Computed in float64 from positions only: a served request and a training window
    of the same positions get the same frame.
    """
    pos = np.asarray(pos, np.float64)
    mask = np.asarray(mask, bool)
    b, t = mask.shape
    cur = pos[:, -1]
    step = np.zeros_like(cur)
    step_ok = np.zeros(b, bool)
    if t > 1:
        step = cur - np.where(mask[:, -2:-1], pos[:, -2], cur)
        step_ok = mask[:, -2] & (np.hypot(step[:, 0], step[:, 1]) >= HEADING_MIN_SPEED * dt)
    first = pos[np.arange(b), np.argmax(mask, axis=1)]
    travel = cur - first
    travel_ok = np.hypot(travel[:, 0], travel[:, 1]) >= HEADING_MIN_TRAVEL
    d = np.where(step_ok[:, None], step, np.where(travel_ok[:, None], travel, [1.0, 0.0]))
    norm = np.hypot(d[:, 0], d[:, 1])
    c, s = d[:, 0] / norm, d[:, 1] / norm  # cos and sin of the heading: R is its inverse
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2).astype(np.float32)


def into_frame_np(
    ego: np.ndarray, nbr: np.ndarray, origin: np.ndarray, rotation: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``ego`` [B, T, 2] and ``nbr`` [B, M, T, 2] rotated by ``rotation`` [B, 2, 2] about
    ``origin`` [B, 2] (float32; NaN at masked steps stays NaN, and ignored)."""
    o = origin[:, None, :]
    ego_r = o + np.einsum("bij,btj->bti", rotation, ego - o)
    nbr_r = o[:, None] + np.einsum("bij,bmtj->bmti", rotation, nbr - o[:, None])
    return ego_r.astype(np.float32, copy=False), nbr_r.astype(np.float32, copy=False)


class Placement(NamedTuple):
    """Where a model's positions lie in the caller's world: the agents' current
    positions ``origin`` [B, 2]; the rotation ``rotation`` [B, 2, 2] (world offsets to
    the model's frame) that :func:`batch_from_positions` applied, or None; and the
    constant-velocity ``drift`` [B, 2] (m per step, model frame) that a ``cv_residual``
    model's positions exclude, or None."""

    origin: Tensor
    rotation: Tensor | None = None
    drift: Tensor | None = None

    def to_world(self, pos: Tensor) -> Tensor:
        """``pos`` [B, ..., P, 2], the model's positions (about ``origin``), in world metres."""
        if self.drift is not None:
            pos = pos + _ahead(pos.shape[-2], pos.device) * self.drift.reshape(
                pos.shape[0], *([1] * (pos.dim() - 2)), 2
            )
        if self.rotation is None:
            return pos
        b = pos.shape[0]
        o = self.origin.reshape(b, *([1] * (pos.dim() - 2)), 2)
        off = (pos - o).reshape(b, -1, 2)
        return o + torch.einsum("bji,bnj->bni", self.rotation, off).reshape(pos.shape)

    def rows(self, sl: slice) -> Placement:
        """The placement of rows ``sl``."""
        return Placement(
            self.origin[sl],
            None if self.rotation is None else self.rotation[sl],
            None if self.drift is None else self.drift[sl],
        )


def collate(
    ws: WindowSet,
    idx: np.ndarray,
    *,
    rotate: bool,
    generator: torch.Generator | None,
    dt: float = DT,
    max_neighbours: int | None = None,
    std: Standardisation = PEDESTRIAN,
    frame: str = "world",
    cv_residual: bool = False,
    mirror: torch.Generator | None = None,
) -> Batch:
    """Gather windows ``idx`` (int ``[B]``) of ``ws`` into a :class:`Batch`.

    Neighbours are padded to the batch maximum ``M`` (at least 1); with
    ``max_neighbours`` only the nearest ones at t0 are kept (the WindowSet
    stores them nearest first). ``frame`` (:data:`FRAMES`) ``world``: with
    ``rotate``, each window is rotated by an angle drawn uniformly in [0, 2*pi)
    from ``generator`` about the ego's current position (ego history, neighbour
    histories and future together); ``heading``: each window is rotated into its
    ego's heading frame (:func:`heading_rotations_np`), with or without ``rotate``.
    ``cv_residual``: ``fut_vel`` is the deviation from constant velocity
    (:attr:`Batch.drift`). ``mirror``: a generator (kept apart from ``generator``, so
    the other draws are the same with and without it) choosing, with probability 1/2
    per window, to reflect the window across its frame's x axis through the ego's
    current position, after the rotation (in the heading frame: left and right of the
    ego's heading swapped); None: no reflection.
    """
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    b = idx.shape[0]
    starts = ws.nbr_offsets[idx]
    counts = ws.nbr_offsets[idx + 1] - starts
    if max_neighbours is not None:
        counts = np.minimum(counts, max_neighbours)
    m = max(int(counts.max()) if b else 0, 1)
    slot = np.arange(m)[None, :]
    filled = slot < counts[:, None]
    rows = np.where(filled, starts[:, None] + slot, 0)
    if ws.nbr_hist.shape[0]:
        nbr_np = np.where(filled[:, :, None, None], ws.nbr_hist[rows], np.float32(0.0))
        nbr_mask_np = ws.nbr_mask[rows] & filled[:, :, None]
    else:
        nbr_np = np.zeros((b, m, ws.obs_len, 2), np.float32)
        nbr_mask_np = np.zeros((b, m, ws.obs_len), bool)

    ego = torch.from_numpy(ws.hist[idx])
    ego_mask = torch.from_numpy(ws.hist_mask[idx])
    fut = torch.from_numpy(ws.fut[idx])
    nbr = torch.from_numpy(nbr_np)
    nbr_mask = torch.from_numpy(nbr_mask_np)
    rot = None
    if frame == "heading":
        rot = torch.from_numpy(heading_rotations_np(ws.hist[idx], ws.hist_mask[idx], dt))
    elif rotate:
        rot = random_rotations(b, generator)  # [B, 2, 2]
    if mirror is not None:
        flip = torch.rand(b, generator=mirror) < 0.5
        reflect = torch.ones(b, 2, 1)
        reflect[flip, 1] = -1.0  # row y of the map negated: y -> -y after the rotation
        rot = reflect * (torch.eye(2).expand(b, 2, 2) if rot is None else rot)
    if rot is not None:
        origin = ego[:, -1, :]
        ego = origin[:, None] + torch.einsum("bij,btj->bti", rot, ego - origin[:, None])
        fut = origin[:, None] + torch.einsum("bij,btj->bti", rot, fut - origin[:, None])
        nbr = origin[:, None, None] + torch.einsum(
            "bij,bmtj->bmti", rot, nbr - origin[:, None, None]
        )
    return _make_batch(ego, ego_mask, nbr, nbr_mask, fut, dt, std, cv_residual)


def batch_from_positions(
    ego_hist: Tensor | np.ndarray,
    ego_mask: Tensor | np.ndarray,
    nbr_hist: Tensor | np.ndarray,
    nbr_mask: Tensor | np.ndarray,
    dt: float = DT,
    *,
    history: int = OBS_LEN,
    horizon: int = PRED_LEN,
    std: Standardisation = PEDESTRIAN,
    frame: str = "world",
    cv_residual: bool = False,
) -> Batch:
    """Inference batch from raw world positions (m); ``fut_vel``/``fut_pos`` are zeros.

    Args:
        ego_hist: ``[B, T, 2]``, last step = current; ``ego_mask[:, -1]`` must be True.
        ego_mask: bool ``[B, T]``.
        nbr_hist: ``[B, M, T, 2]`` (``M`` may be 0); masked values may be NaN.
        nbr_mask: bool ``[B, M, T]``.
        dt: seconds per step.
        history, horizon, std, frame: the model's (its card's) steps, scales and
            frame; in the ``heading`` frame the positions are rotated into each ego's
            frame and the batch keeps the rotation (:attr:`Batch.placement`).
        cv_residual: the model predicts the deviation from constant velocity (the
            batch keeps the drift its positions get back).

    ``T < history`` is left-padded with masked steps; ``T > history`` keeps the
    last ``history`` steps. ``M = 0`` becomes one empty slot. Computed in NumPy
    (:func:`state_features_np`, the same float32 values as the torch features that
    training batches get), since a serving request is a few tiny arrays.
    """
    ego = np.asarray(ego_hist, dtype=np.float32)
    ego_m = np.asarray(ego_mask, dtype=bool)
    nbr = np.asarray(nbr_hist, dtype=np.float32)
    nbr_m = np.asarray(nbr_mask, dtype=bool)
    b, t = ego.shape[0], ego.shape[1]
    if ego_m.shape != (b, t) or nbr.shape[0] != b or nbr.shape[2:] != (t, 2):
        raise ValueError(
            f"inconsistent shapes ego_hist={tuple(ego.shape)} ego_mask="
            f"{tuple(ego_m.shape)} nbr_hist={tuple(nbr.shape)}"
        )
    if nbr_m.shape != nbr.shape[:3]:
        raise ValueError(f"nbr_mask {tuple(nbr_m.shape)} vs nbr_hist {tuple(nbr.shape)}")
    if t == 0 or not bool(ego_m[:, -1].all()):
        raise ValueError("the ego's current (last) step must be observed")
    if t > history:
        ego, ego_m = ego[:, -history:], ego_m[:, -history:]
        nbr, nbr_m = nbr[:, :, -history:], nbr_m[:, :, -history:]
    pad = history - ego.shape[1]
    if pad > 0:
        # Pad positions with the earliest given one (ignored anyway: masked).
        ego = np.concatenate([np.repeat(ego[:, :1], pad, axis=1), ego], axis=1)
        ego_m = np.concatenate([np.zeros((b, pad), bool), ego_m], axis=1)
        nbr = np.concatenate([np.repeat(nbr[:, :, :1], pad, axis=2), nbr], axis=2)
        nbr_m = np.concatenate([np.zeros((b, nbr.shape[1], pad), bool), nbr_m], axis=2)
    if nbr.shape[1] == 0:
        nbr = np.zeros((b, 1, history, 2), np.float32)
        nbr_m = np.zeros((b, 1, history), bool)
    origin = np.ascontiguousarray(ego[:, -1, :])
    rotation = None
    if frame == "heading":
        rotation = heading_rotations_np(ego, ego_m, dt)
        ego, nbr = into_frame_np(ego, nbr, origin, rotation)
    elif frame != "world":
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    fut_pos = torch.zeros(b, horizon, 2)
    # ego and neighbours in one pass: the ego as slot 0 (features are per slot)
    feats = state_features_np(
        np.concatenate([ego[:, None], nbr], axis=1),
        np.concatenate([ego_m[:, None], nbr_m], axis=1),
        origin[:, None, :],
        dt,
        std,
    )
    return Batch(
        hist=torch.from_numpy(np.ascontiguousarray(feats[:, 0])),
        hist_mask=torch.from_numpy(np.ascontiguousarray(ego_m)),
        nbr=torch.from_numpy(np.ascontiguousarray(feats[:, 1:])),
        nbr_mask=torch.from_numpy(np.ascontiguousarray(nbr_m)),
        fut_vel=torch.zeros_like(fut_pos),
        fut_pos=fut_pos,
        origin=torch.from_numpy(origin),
        rotation=None if rotation is None else torch.from_numpy(rotation),
        drift=last_step(ego, ego_m) if cv_residual else None,
    )
