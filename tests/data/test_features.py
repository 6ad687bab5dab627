"""Tests for feature computation, collation and the serving batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cddm.data.ethucy import DT, Recording
from cddm.data.features import (
    HEADING_EPS,
    HEADING_MIN_SPEED,
    STATE_DIM,
    VEL_SCALE,
    Batch,
    batch_from_positions,
    collate,
    future_velocity,
    heading_rotations_np,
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
        assert (a is None and b is None) or torch.equal(a, b)
    assert rot.rotation is None  # a training batch's rotation is part of its windows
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


def _turn(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]], np.float32)


def _rotated_windows(ws: WindowSet, rot: np.ndarray, shift: np.ndarray) -> WindowSet:
    """The same windows with every position turned by ``rot`` and moved by ``shift``."""
    from dataclasses import replace as dc_replace

    def move(a: np.ndarray) -> np.ndarray:
        return (a @ rot.T + shift).astype(np.float32)

    return dc_replace(ws, hist=move(ws.hist), fut=move(ws.fut), nbr_hist=move(ws.nbr_hist))


def test_heading_rotations_put_the_heading_on_x() -> None:
    """The last step's displacement where it is fast enough, else the whole history's,
    else the world's axes; every matrix a rotation."""
    dt = 0.5
    pos = np.zeros((4, 4, 2), np.float32)
    mask = np.ones((4, 4), bool)
    pos[0, :, :] = np.arange(4)[:, None] * np.array([0.0, 2.0])  # north at 4 m/s
    pos[1, :3] = [[0, 0], [1, 1], [2, 2]]  # north-east, then a creep west at 0.2 m/s
    pos[1, 3] = [1.9, 2.0]
    pos[2, :, :] = 5.0  # standing still: identity
    pos[3, 3] = [-3.0, 0.0]  # only the current step observed (and it went west, unseen)
    mask[3, :3] = False
    rot = heading_rotations_np(pos, mask, dt)
    np.testing.assert_allclose(
        rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(2), rot.shape), atol=1e-6
    )
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-6)
    np.testing.assert_allclose(rot[0] @ [0.0, 1.0], [1.0, 0.0], atol=1e-6)
    # the creep (0.2 m/s < HEADING_MIN_SPEED) is noise: the whole history's heading, +x
    assert 0.1 / dt < HEADING_MIN_SPEED
    d = pos[1, 3] - pos[1, 0]
    np.testing.assert_allclose(rot[1] @ (d / np.linalg.norm(d)), [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(rot[2], np.eye(2), atol=0)
    np.testing.assert_allclose(rot[3], np.eye(2), atol=0)


def test_the_heading_frame_does_not_see_the_worlds_orientation(windows: WindowSet) -> None:
    """Turning and moving every window of the world gives the same heading-frame batch
    (features and targets) for every agent that has a heading: the world's orientation
    is not an input. Agents standing still keep the world's axes."""
    rot = heading_rotations_np(windows.hist, windows.hist_mask, DT)
    idx = np.flatnonzero(np.abs(rot - np.eye(2)).sum(axis=(1, 2)) > 0)
    assert 0 < len(idx) < len(windows)  # both kinds of agent are in the crowd
    a = collate(windows, idx, rotate=False, generator=None, frame="heading")
    moved = _rotated_windows(windows, _turn(2.2), np.array([40.0, -7.0], np.float32))
    b = collate(
        moved, idx, rotate=True, generator=torch.Generator().manual_seed(1), frame="heading"
    )
    for name in ("hist", "nbr", "fut_vel"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name), atol=1e-4, rtol=1e-4)
    still = np.setdiff1d(np.arange(len(windows)), idx)[:4]
    plain = collate(windows, still, rotate=False, generator=None)
    torch.testing.assert_close(
        collate(windows, still, rotate=False, generator=None, frame="heading").hist, plain.hist
    )
    assert a.rotation is None and b.rotation is None
    # where the last step is fast enough to give the heading, the ego's current
    # velocity lies along +x
    vel = a.hist[:, -1, 2:4] * VEL_SCALE
    fast = vel.norm(dim=-1) >= HEADING_MIN_SPEED * 1.01
    assert fast.sum() > 10
    torch.testing.assert_close(vel[fast, 1], torch.zeros(int(fast.sum())), atol=1e-5, rtol=0)
    assert (vel[fast, 0] > 0).all()
    with pytest.raises(ValueError, match="frame must be one of"):
        collate(windows, idx[:2], rotate=False, generator=None, frame="ego")


def test_serving_batch_in_the_heading_frame_matches_training(windows: WindowSet) -> None:
    """batch_from_positions in the heading frame gives collate's heading-frame features,
    and its placement maps the model's positions back to the caller's world."""
    idx = np.arange(0, len(windows), 3)
    train = collate(windows, idx, rotate=False, generator=None, frame="heading")
    starts = windows.nbr_offsets[idx]
    counts = windows.nbr_offsets[idx + 1] - starts
    m = max(int(counts.max()), 1)
    nbr = np.zeros((len(idx), m, OBS_LEN, 2), np.float32)
    nbr_mask = np.zeros((len(idx), m, OBS_LEN), bool)
    for row, (s0, c) in enumerate(zip(starts, counts, strict=True)):
        nbr[row, :c] = windows.nbr_hist[s0 : s0 + c]
        nbr_mask[row, :c] = windows.nbr_mask[s0 : s0 + c]
    serve = batch_from_positions(
        windows.hist[idx], windows.hist_mask[idx], nbr, nbr_mask, frame="heading"
    )
    torch.testing.assert_close(serve.hist, train.hist, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(serve.nbr, train.nbr, atol=1e-5, rtol=1e-5)
    assert serve.rotation is not None
    # the heading-frame future (collate's) placed back in the world is the real future
    model_frame_future = train.fut_pos[:, None]  # [B, 1, P, 2]
    back = serve.placement.to_world(model_frame_future)[:, 0]
    torch.testing.assert_close(back, torch.from_numpy(windows.fut[idx]), atol=1e-4, rtol=1e-5)
    with pytest.raises(ValueError, match="frame must be one of"):
        batch_from_positions(windows.hist[idx], windows.hist_mask[idx], nbr, nbr_mask, frame="x")


@pytest.mark.parametrize("frame", ["world", "heading"])
def test_the_cv_residual_target_round_trips_to_the_future(windows: WindowSet, frame) -> None:
    """A cv_residual batch's target, integrated and placed (the drift added back), is
    its future; a walker at constant velocity has a zero target; serving's drift is
    training's."""
    idx = np.arange(len(windows))
    batch = collate(windows, idx, rotate=False, generator=None, frame=frame, cv_residual=True)
    plain = collate(windows, idx, rotate=False, generator=None, frame=frame)
    assert batch.drift is not None and plain.drift is None
    torch.testing.assert_close(batch.hist, plain.hist)
    assert not torch.allclose(batch.fut_vel, plain.fut_vel)
    pos = integrate_velocity(batch.fut_vel, batch.origin, DT)
    back = batch.placement.to_world(pos)
    torch.testing.assert_close(back, batch.fut_pos, atol=1e-4, rtol=1e-5)
    # the drift is the last observed step: the velocity feature of the current step
    vel = batch.hist[:, -1, 2:4] * VEL_SCALE
    torch.testing.assert_close(batch.drift / DT, vel, atol=1e-5, rtol=1e-5)

    steps = OBS_LEN + PRED_LEN
    walk = _walker(steps).numpy().astype(np.float64)
    ws = build_windows(
        [Recording("w", np.arange(steps, dtype=np.int64), np.zeros(steps, np.int64), walk)],
        full_only=True,
    )
    assert len(ws) >= 1
    one = collate(
        ws, np.arange(len(ws)), rotate=False, generator=None, frame=frame, cv_residual=True
    )
    torch.testing.assert_close(one.fut_vel, torch.zeros_like(one.fut_vel), atol=1e-5, rtol=0)

    serve = batch_from_positions(
        windows.hist[:5], windows.hist_mask[:5], np.zeros((5, 0, OBS_LEN, 2), np.float32),
        np.zeros((5, 0, OBS_LEN), bool), frame=frame, cv_residual=True,
    )  # fmt: skip
    torch.testing.assert_close(serve.drift, batch.drift[:5], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("frame", ["world", "heading"])
@pytest.mark.parametrize("cv_residual", [False, True])
def test_mirror_reflects_half_the_windows_left_to_right(
    windows: WindowSet, frame: str, cv_residual: bool
) -> None:
    """``mirror`` reflects the chosen windows across the frame's x axis through the ego
    (the y of every offset, velocity, acceleration, heading, target and drift negated,
    every x kept), leaves the others as they were, and draws nothing from the
    rotation's generator."""
    idx = np.arange(len(windows))
    gen_a, gen_b = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    kw = {"rotate": True, "frame": frame, "cv_residual": cv_residual}
    plain = collate(windows, idx, generator=gen_a, **kw)
    mirrored = collate(windows, idx, generator=gen_b, mirror=torch.Generator().manual_seed(5), **kw)
    assert torch.equal(gen_a.get_state(), gen_b.get_state())
    flip = torch.rand(len(idx), generator=torch.Generator().manual_seed(5)) < 0.5
    assert 0.3 < flip.float().mean() < 0.7
    sign = torch.where(flip, -1.0, 1.0)
    rel = plain.fut_pos - plain.origin[:, None]
    want = torch.stack([rel[..., 0], rel[..., 1] * sign[:, None]], -1) + plain.origin[:, None]
    torch.testing.assert_close(mirrored.fut_pos, want, atol=1e-4, rtol=1e-5)
    named = ["hist", "nbr", "fut_vel"] + (["drift"] if cv_residual else [])
    for name in named:
        a, b = getattr(plain, name), getattr(mirrored, name)
        per_window = sign.view(-1, *([1] * (a.dim() - 1)))  # over [B, (M,) (T,) 1]
        # features and targets are x, y pairs: (pos, vel, acc, heading) and (vx, vy)
        torch.testing.assert_close(b[..., 0::2], a[..., 0::2], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(b[..., 1::2], a[..., 1::2] * per_window, atol=1e-5, rtol=1e-5)
        assert not torch.equal(b, a), name
