"""Tests for window construction on hand-made and random synthetic scenes."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from cddm.data.ethucy import Recording, load_split, read_recording
from cddm.data.windows import NEIGHBOUR_RADIUS, OBS_LEN, PRED_LEN, WindowSet, build_windows

# ped -> list of (step, x, y). Ped 1 and 2 walk side by side 1 m apart along x at
# 0.5 m/step; ped 2 has a gap at step 10; ped 3 is far away; ped 4 stands still
# near the path of ped 1 for steps 5..15 (too short for windows of its own).
SCENE: dict[int, list[tuple[int, float, float]]] = {
    1: [(t, 0.5 * t, 0.0) for t in range(0, 25)],
    2: [(t, 0.5 * t, 1.0) for t in list(range(0, 10)) + list(range(11, 41))],
    3: [(t, 0.3 * t, 100.0) for t in range(0, 31)],
    4: [(t, 2.0, 2.5) for t in range(5, 16)],
}


def _write_scene(path: Path, scene: dict[int, list[tuple[int, float, float]]]) -> Path:
    rows = [(10 * t, ped, x, y) for ped, pts in scene.items() for t, x, y in pts]
    rows.sort(key=lambda r: (-r[0], r[1]))  # deliberately not in file order
    path.write_text("".join(f"{f}\t{p}.0\t{x}\t{y}\n" for f, p, x, y in rows))
    return path


@pytest.fixture()
def scene(tmp_path: Path) -> Recording:
    return read_recording(_write_scene(tmp_path / "toy.txt", SCENE))


def _find(ws: WindowSet, ped: int, t0: int) -> int:
    hits = np.flatnonzero((ws.ped_id == ped) & (ws.t0 == t0))
    assert hits.size == 1, (ped, t0)
    return int(hits[0])


def _nbr_current(ws: WindowSet, w: int) -> np.ndarray:
    """Positions at t0 of the neighbours of window w, [K, 2]."""
    return ws.nbr_hist[ws.nbr_offsets[w] : ws.nbr_offsets[w + 1], -1]


def run_count_full_windows(recordings: list[Recording]) -> int:
    """Independent count: each maximal run of L consecutive steps gives max(0, L-19)."""
    total = 0
    for rec in recordings:
        steps: dict[int, list[int]] = defaultdict(list)
        for f, p in zip(rec.frames.tolist(), rec.ped_ids.tolist(), strict=True):
            steps[p].append(f)
        for frames in steps.values():
            frames.sort()
            run = 1
            for a, b in zip(frames, [*frames[1:], None], strict=True):
                if b is not None and b == a + 1:
                    run += 1
                    continue
                total += max(0, run - (OBS_LEN + PRED_LEN - 1))
                run = 1
    return total


def test_counts(scene: Recording) -> None:
    full = build_windows([scene], full_only=True)
    assert len(full) == 6 + 11 + 12 == run_count_full_windows([scene])
    assert full.hist_mask.all()
    part = build_windows([scene], full_only=False, min_obs=2)
    assert len(part) == 12 + 17 + 18
    assert sorted(part.t0[part.ped_id == 2].tolist()) == list(range(12, 29))
    one = build_windows([scene], full_only=False, min_obs=1)
    assert one.t0[one.ped_id == 1].min() == 0
    assert not np.isin(part.ped_id, [4]).any()


def test_history_future_and_padding(scene: Recording) -> None:
    ws = build_windows([scene], full_only=False, min_obs=2)
    w = _find(ws, ped=2, t0=12)  # run restarted at step 11 after the gap
    np.testing.assert_array_equal(ws.hist_mask[w], [False] * 6 + [True, True])
    np.testing.assert_allclose(ws.hist[w, :7], np.tile([5.5, 1.0], (7, 1)))
    np.testing.assert_allclose(ws.hist[w, 7], [6.0, 1.0])
    np.testing.assert_allclose(ws.fut[w, :, 0], 0.5 * np.arange(13, 25))
    assert ws.hist.dtype == np.float32 and ws.fut.dtype == np.float32
    w = _find(ws, ped=1, t0=3)
    np.testing.assert_array_equal(ws.hist_mask[w], [False] * 4 + [True] * 4)
    np.testing.assert_allclose(ws.hist[w, :, 0], [0, 0, 0, 0, 0, 0.5, 1.0, 1.5])


def test_neighbours(scene: Recording) -> None:
    ws = build_windows([scene], full_only=False, min_obs=2)
    # ped 1 at t0=5: ped 2 (1 m) then ped 4 (2.55 m), nearest first; ped 3 too far.
    w = _find(ws, ped=1, t0=5)
    np.testing.assert_allclose(_nbr_current(ws, w), [[2.5, 1.0], [2.0, 2.5]])
    nb = ws.nbr_offsets[w] + 1  # ped 4, present from step 5 only
    np.testing.assert_array_equal(ws.nbr_mask[nb], [False] * 7 + [True])
    np.testing.assert_allclose(ws.nbr_hist[nb], np.tile([2.0, 2.5], (OBS_LEN, 1)))
    # t0=10: ped 2 absent, ped 4 at 3.9 m -> no neighbours.
    assert ws.nbr_counts[_find(ws, ped=1, t0=10)] == 0
    # t0=12: ped 2 is back; its history uses only the run after the gap.
    w = _find(ws, ped=1, t0=12)
    np.testing.assert_allclose(_nbr_current(ws, w), [[6.0, 1.0]])
    np.testing.assert_array_equal(ws.nbr_mask[ws.nbr_offsets[w]], [False] * 6 + [True] * 2)
    # The far-away walker never has neighbours; nobody is their own neighbour.
    assert (ws.nbr_counts[ws.ped_id == 3] == 0).all()
    own = ws.hist[:, -1]
    for i in range(len(ws)):
        d = np.linalg.norm(_nbr_current(ws, i) - own[i], axis=-1)
        assert (d > 0).all() and (d <= NEIGHBOUR_RADIUS).all()
    assert ws.nbr_mask[:, -1].all()


def _brute_force(rec: Recording, min_obs: int, radius: float) -> list[tuple]:
    """Pure-Python reference: (ped, t0, hist mask, hist, fut, sorted neighbour tuples)."""
    pos = {
        (int(f), int(p)): (float(x), float(y))
        for f, p, (x, y) in zip(rec.frames, rec.ped_ids, rec.xy, strict=True)
    }

    def history(p: int, t0: int) -> tuple[list[bool], list[tuple[float, float]]]:
        n = 0
        while n < OBS_LEN and (t0 - n, p) in pos:
            n += 1
        mask = [False] * (OBS_LEN - n) + [True] * n
        first = pos[(t0 - n + 1, p)]
        pts = [pos[(t0 - OBS_LEN + 1 + k, p)] if mask[k] else first for k in range(OBS_LEN)]
        return mask, pts

    out = []
    for t0, p in sorted(pos):
        if not all((t0 + k, p) in pos for k in range(1, PRED_LEN + 1)):
            continue
        mask, pts = history(p, t0)
        if sum(mask) < min_obs:
            continue
        here = pos[(t0, p)]
        nbrs = []
        for (t, q), xy in pos.items():
            d = math.dist(xy, here)
            if t == t0 and q != p and d <= radius:
                nbrs.append((d, history(q, t0)))
        nbrs.sort(key=lambda n: n[0])
        fut = [pos[(t0 + k, p)] for k in range(1, PRED_LEN + 1)]
        out.append((p, t0, mask, pts, fut, [n[1] for n in nbrs]))
    return out


@pytest.mark.parametrize("min_obs", [1, 2, 5, OBS_LEN])
def test_matches_brute_force_on_random_scene(tmp_path: Path, min_obs: int) -> None:
    rng = np.random.default_rng(min_obs)
    scene: dict[int, list[tuple[int, float, float]]] = {}
    for ped in range(12):
        start, length = int(rng.integers(0, 30)), int(rng.integers(10, 45))
        steps = [t for t in range(start, start + length) if rng.random() > 0.05]
        xy = rng.uniform(-2, 2, size=2) + np.cumsum(rng.normal(0, 0.3, (len(steps), 2)), 0)
        scene[ped] = [(t, round(x, 2), round(y, 2)) for t, (x, y) in zip(steps, xy, strict=True)]
    rec = read_recording(_write_scene(tmp_path / "rand.txt", scene))
    ws = build_windows([rec], full_only=min_obs == OBS_LEN, min_obs=min_obs, radius=2.0)
    ref = _brute_force(rec, min_obs, 2.0)
    assert len(ws) == len(ref) > 0
    for i, (p, t0, mask, pts, fut, nbrs) in enumerate(ref):
        assert (ws.ped_id[i], ws.t0[i]) == (p, t0)
        np.testing.assert_array_equal(ws.hist_mask[i], mask)
        np.testing.assert_allclose(ws.hist[i], pts, atol=1e-5)
        np.testing.assert_allclose(ws.fut[i], fut, atol=1e-5)
        lo, hi = ws.nbr_offsets[i], ws.nbr_offsets[i + 1]
        assert hi - lo == len(nbrs)
        for k, (nmask, npts) in enumerate(nbrs):
            np.testing.assert_array_equal(ws.nbr_mask[lo + k], nmask)
            np.testing.assert_allclose(ws.nbr_hist[lo + k], npts, atol=1e-5)
    if min_obs == OBS_LEN:
        assert len(ws) == run_count_full_windows([rec])


def test_subset_and_summary(scene: Recording) -> None:
    ws = build_windows([scene, scene], full_only=False)
    assert ws.recording_names == ("toy", "toy") and set(ws.recording.tolist()) == {0, 1}
    idx = np.array([5, 0, 5, len(ws) - 1])
    sub = ws.subset(idx)
    assert len(sub) == 4
    for j, i in enumerate(idx):
        np.testing.assert_array_equal(sub.hist[j], ws.hist[i])
        np.testing.assert_array_equal(
            sub.nbr_hist[sub.nbr_offsets[j] : sub.nbr_offsets[j + 1]],
            ws.nbr_hist[ws.nbr_offsets[i] : ws.nbr_offsets[i + 1]],
        )
    s = ws.summary()
    assert s["windows"] == len(ws) == 2 * 47
    assert s["neighbours_max"] == int(ws.nbr_counts.max())
    assert len(ws.subset(np.zeros(0, dtype=np.int64))) == 0
    assert len(build_windows([], full_only=True)) == 0


@pytest.mark.data
def test_real_data_counts(data_root: Path) -> None:
    eth = build_windows(load_split(data_root, "eth", "test"), full_only=True)
    assert len(eth) == 364
    univ_recs = load_split(data_root, "univ", "test")
    univ = build_windows(univ_recs, full_only=True)
    assert len(univ) == run_count_full_windows(univ_recs) == 24334
