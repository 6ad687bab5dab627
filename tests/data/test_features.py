"""Tests for feature computation, collation and the serving batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cddm.data.ethucy import DT, Recording
from cddm.data.features import (
    HEADING_EPS,
    STATE_DIM,
    VEL_SCALE,
    Batch,
    batch_from_positions,
    collate,
    future_velocity,
    integrate_velocity,
    state_features,
)
from cddm.data.windows import OBS_LEN, PRED_LEN, WindowSet, build_windows

V = torch.tensor([1.0, -0.75])  # m/s


def _walker(t: int = OBS_LEN) -> torch.Tensor:
    """Constant-velocity positions [t, 2] ending at (3, 4)."""
    steps = torch.arange(t, dtype=torch.float32) - (t - 1)
    return torch.tensor([3.0, 4.0]) + steps[:, None] * V * DT


@pytest.fixture(scope="module")
def windows() -> WindowSet:
    """A random crowd of 15 agents over 60 steps with a few gaps."""
    rng = np.random.default_rng(0)
    frames, peds, xy = [], [], []
    for ped in range(15):
        start, length = int(rng.integers(0, 20)), int(rng.integers(15, 40))
        steps = np.array([t for t in range(start, start + length) if rng.random() > 0.03])
        path = rng.uniform(-1.5, 1.5, 2) + np.cumsum(rng.normal(0, 0.3, (len(steps), 2)), 0)
        frames.append(steps)
        peds.append(np.full(len(steps), ped))
        xy.append(path)
    f, p, x = np.concatenate(frames), np.concatenate(peds), np.concatenate(xy)
    order = np.lexsort((p, f))
    rec = Recording("crowd", f[order].astype(np.int64), p[order].astype(np.int64), x[order])
    ws = build_windows([rec], full_only=False)
    assert len(ws) > 50 and ws.nbr_counts.max() >= 3
    return ws


def test_constant_velocity_walker() -> None:
    pos = _walker()
    mask = torch.ones(OBS_LEN, dtype=torch.bool)
    f = state_features(pos, mask, pos[-1], DT)
    assert f.shape == (OBS_LEN, STATE_DIM)
    torch.testing.assert_close(f[:, 0:2], pos - pos[-1])
    torch.testing.assert_close(f[:, 2:4], (V / VEL_SCALE).expand(OBS_LEN, 2))
    torch.testing.assert_close(f[:, 4:6], torch.zeros(OBS_LEN, 2), atol=1e-5, rtol=0)
    heading = f[:, 6:8]
    torch.testing.assert_close(heading, (V / V.norm()).expand(OBS_LEN, 2), atol=5e-3, rtol=0)
    expected_norm = V.norm() / torch.sqrt(V.norm() ** 2 + HEADING_EPS**2)
    torch.testing.assert_close(heading.norm(dim=-1), expected_norm.expand(OBS_LEN))


def test_masked_steps_and_gaps() -> None:
    pos = _walker()
    pos[:3] = float("nan")  # masked values must be ignored, NaN included
    mask = torch.tensor([False] * 3 + [True] * 5)
    f = state_features(pos, mask, pos[-1], DT)
    assert torch.isfinite(f).all()
    assert (f[:3] == 0).all()
    torch.testing.assert_close(f[3:, 2:4], (V / VEL_SCALE).expand(5, 2))  # first obs borrows
    # Interior gap at step 5: no difference across it; step 6 borrows from step 7.
    gap = torch.tensor([True] * 5 + [False] + [True] * 2)
    pos = _walker()
    pos[6:] += 10.0  # a jump across the gap would be visible if differenced
    g = state_features(pos, gap, pos[-1], DT)
    assert (g[5] == 0).all()
    torch.testing.assert_close(g[6, 2:4], g[7, 2:4])
    torch.testing.assert_close(g[7, 2:4], V / VEL_SCALE)


def test_two_point_history_and_standing_agent() -> None:
    pos = _walker()
    mask = torch.tensor([False] * 6 + [True] * 2)
    f = state_features(pos, mask, pos[-1], DT)
    torch.testing.assert_close(f[6:, 2:4], (V / VEL_SCALE).expand(2, 2))
    assert (f[6:, 4:6].abs() < 1e-5).all()
    still = torch.ones(OBS_LEN, 2)
    s = state_features(still, torch.ones(OBS_LEN, dtype=torch.bool), still[-1], DT)
    assert (s == 0).all()  # zero velocity -> zero heading, no atan2 noise
    single = state_features(pos, torch.tensor([False] * 7 + [True]), pos[-1], DT)
    assert (single == 0).all()


def test_broadcasting_over_neighbours() -> None:
    gen = torch.Generator().manual_seed(1)
    nbr = torch.randn(3, 4, OBS_LEN, 2, generator=gen)
    mask = torch.rand(3, 4, OBS_LEN, generator=gen) > 0.3
    origin = torch.randn(3, 2, generator=gen)
    f = state_features(nbr, mask, origin[:, None, :], DT)
    assert f.shape == (3, 4, OBS_LEN, STATE_DIM)
    for b in range(3):
        for m in range(4):
            torch.testing.assert_close(f[b, m], state_features(nbr[b, m], mask[b, m], origin[b]))


def test_future_velocity_round_trip() -> None:
    gen = torch.Generator().manual_seed(2)
    fut = torch.randn(5, PRED_LEN, 2, generator=gen) * 5
    origin = torch.randn(5, 2, generator=gen) * 5
    vel = future_velocity(fut, origin, DT)
    torch.testing.assert_close(vel[:, 0], (fut[:, 0] - origin) / DT)
    torch.testing.assert_close(integrate_velocity(vel, origin, DT), fut, atol=1e-5, rtol=0)
    # Extra leading dims (e.g. K samples) work too.
    many = integrate_velocity(vel[None].expand(3, -1, -1, -1), origin[None].expand(3, -1, -1))
    torch.testing.assert_close(many[1], fut, atol=1e-5, rtol=0)


def test_collate_shapes_and_max_neighbours(windows: WindowSet) -> None:
    idx = np.arange(len(windows))
    batch = collate(windows, idx, rotate=False, generator=None)
    m = int(windows.nbr_counts.max())
    assert batch.nbr.shape == (len(idx), m, OBS_LEN, STATE_DIM)
    assert (batch.nbr_mask.any(-1).sum(-1).numpy() == windows.nbr_counts).all()
    torch.testing.assert_close(batch.origin, torch.from_numpy(windows.hist[:, -1]))
    torch.testing.assert_close(batch.fut_pos, torch.from_numpy(windows.fut))
    torch.testing.assert_close(batch.hist[:, -1, 0:2], torch.zeros(len(idx), 2))
    capped = collate(windows, idx, rotate=False, generator=None, max_neighbours=2)
    assert capped.nbr.shape[1] == 2
    torch.testing.assert_close(capped.nbr, batch.nbr[:, :2])
    lonely = np.flatnonzero(windows.nbr_counts == 0)[:3]
    empty = collate(windows, lonely, rotate=False, generator=None)
    assert empty.nbr.shape[1] == 1 and not empty.nbr_mask.any()


def test_rotation_invariants_and_determinism(windows: WindowSet) -> None:
    idx = np.arange(0, len(windows), 2)
    plain = collate(windows, idx, rotate=False, generator=None)
    rot = collate(windows, idx, rotate=True, generator=torch.Generator().manual_seed(7))
    again = collate(windows, idx, rotate=True, generator=torch.Generator().manual_seed(7))
    other = collate(windows, idx, rotate=True, generator=torch.Generator().manual_seed(8))
    for a, b in zip(vars(rot).values(), vars(again).values(), strict=True):
        assert torch.equal(a, b)
    assert not torch.allclose(rot.fut_pos, other.fut_pos)
    assert not torch.allclose(rot.nbr, plain.nbr)
    torch.testing.assert_close(rot.origin, plain.origin)

    def same_norms(a: torch.Tensor, b: torch.Tensor) -> None:
        torch.testing.assert_close(a.norm(dim=-1), b.norm(dim=-1), atol=1e-4, rtol=1e-4)

    for sl in (slice(0, 2), slice(2, 4), slice(4, 6), slice(6, 8)):  # pos, vel, acc, heading
        same_norms(rot.hist[..., sl], plain.hist[..., sl])
        same_norms(rot.nbr[..., sl], plain.nbr[..., sl])
    same_norms(rot.fut_vel, plain.fut_vel)
    same_norms(rot.fut_pos - rot.origin[:, None], plain.fut_pos - plain.origin[:, None])
    torch.testing.assert_close(
        integrate_velocity(rot.fut_vel, rot.origin), rot.fut_pos, atol=1e-4, rtol=0
    )


def test_serving_matches_training(windows: WindowSet) -> None:
    idx = np.arange(len(windows))
    train = collate(windows, idx, rotate=False, generator=None)
    m = train.nbr.shape[1]
    nbr = np.full((len(idx), m, OBS_LEN, 2), np.nan, np.float32)
    for j, i in enumerate(idx):
        lo, hi = windows.nbr_offsets[i], windows.nbr_offsets[i + 1]
        nbr[j, : hi - lo] = windows.nbr_hist[lo:hi]
    # Drop the two oldest steps: serving may pass shorter histories.
    serve = batch_from_positions(
        torch.from_numpy(windows.hist[idx, 2:]),
        torch.from_numpy(windows.hist_mask[idx, 2:]),
        torch.from_numpy(nbr[:, :, 2:]),
        train.nbr_mask[:, :, 2:],
    )
    keep = ~train.hist_mask[:, :2].any(-1)  # windows with <= 6 observed steps
    assert keep.sum() > 5
    torch.testing.assert_close(serve.hist[keep], train.hist[keep])
    nkeep = keep & ~train.nbr_mask[:, :, :2].any((-1, -2))
    torch.testing.assert_close(serve.nbr[nkeep], train.nbr[nkeep])
    assert (serve.fut_vel == 0).all() and (serve.fut_pos == 0).all()


def test_batch_from_two_points() -> None:
    pos = _walker(2)[None]
    batch = batch_from_positions(
        pos,
        torch.ones(1, 2, dtype=torch.bool),
        torch.zeros(1, 0, 2, 2),
        torch.zeros(1, 0, 2, dtype=torch.bool),
    )
    assert isinstance(batch, Batch) and batch.nbr.shape == (1, 1, OBS_LEN, STATE_DIM)
    assert batch.hist_mask[0].tolist() == [False] * 6 + [True] * 2
    torch.testing.assert_close(batch.hist[0, 6:, 2:4], (V / VEL_SCALE).expand(2, 2))
    torch.testing.assert_close(batch.origin, pos[:, -1])
    assert batch.to("cpu").hist.shape == batch.hist.shape
    with pytest.raises(ValueError, match="current"):
        batch_from_positions(
            pos,
            torch.tensor([[True, False]]),
            torch.zeros(1, 0, 2, 2),
            torch.zeros(1, 0, 2, dtype=torch.bool),
        )


def test_batch_validates_shapes() -> None:
    b = batch_from_positions(
        _walker()[None],
        torch.ones(1, OBS_LEN, dtype=torch.bool),
        torch.zeros(1, 1, OBS_LEN, 2),
        torch.zeros(1, 1, OBS_LEN, dtype=torch.bool),
    )
    with pytest.raises(ValueError, match="fut_vel"):
        Batch(b.hist, b.hist_mask, b.nbr, b.nbr_mask, b.fut_vel[:, :3], b.fut_pos, b.origin)


def test_numpy_features_equal_the_torch_features_bit_for_bit() -> None:
    """Serving computes features in NumPy, training in torch: the same float32 values."""
    from cddm.data.features import state_features, state_features_np

    rng = np.random.default_rng(0)
    for it in range(200):
        b, m = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        scale = float(rng.choice([0.01, 1.0, 100.0]))
        pos = (rng.normal(0, 5, (b, m, 8, 2)) * scale).astype(np.float32)
        mask = rng.random((b, m, 8)) > rng.random()
        pos[~mask] = np.nan if it % 2 else 3.0  # masked values are ignored, even NaN
        origin = rng.normal(0, 5, (b, 1, 2)).astype(np.float32)
        want = state_features(
            torch.from_numpy(pos), torch.from_numpy(mask), torch.from_numpy(origin), 0.4
        ).numpy()
        got = state_features_np(pos, mask, origin, 0.4)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, want)
