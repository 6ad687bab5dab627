"""The neighbour rule and the left padding of cddm.data.neighbours."""

from __future__ import annotations

import numpy as np
import pytest

from cddm.data.neighbours import left_pad, pad_histories, scene_neighbours, select_neighbours


def test_neighbours_inclusive_nearest_first_ties_in_agent_order() -> None:
    # step 0: agents a0..a5; step 1: two agents. Ego a0 at the origin.
    xy = np.array(
        [
            [0.0, 0.0],  # a0, the ego of step 0
            [0.0, -2.0],  # a1: 2 m
            [3.0, 0.0],  # a2: exactly the radius, kept
            [2.0, 0.0],  # a3: 2 m, a tie with a1, listed after it
            [0.0, 3.0000001],  # a4: just beyond the radius
            [-1.0, 0.0],  # a5: nearest
            [10.0, 10.0],  # b0, the ego of step 1
            [10.0, 10.5],  # b1
        ]
    )
    offsets, rows = select_neighbours(
        xy, np.array([0, 6, 8]), np.array([0, 1, 0]), np.array([0, 6, 3]), 3.0
    )
    assert offsets.tolist() == [0, 4, 5, 9]
    assert rows[0:4].tolist() == [5, 1, 3, 2]  # a0: nearest first, a1 before a3, a2 kept
    assert rows[4:5].tolist() == [7]  # b0 sees only its own step
    assert rows[5:9].tolist() == [2, 0, 1, 5]  # a3: a2 (1 m), a0 (2 m), a1 and a5 (2.83, 3)
    assert offsets.dtype == rows.dtype == np.int64
    # one step with everyone present (the service's case): the same answer
    dense, valid = scene_neighbours(xy[:6], np.array([0, 3]), 3.0)
    assert dense.tolist() == [rows[0:4].tolist(), rows[5:9].tolist()] and valid.all()
    assert dense.dtype == np.int64


@pytest.mark.parametrize("seed", range(5))
def test_the_dense_scene_rule_is_the_csr_rule(seed: int) -> None:
    # random scenes on a coarse grid, so that ties and exact-radius distances occur
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 30))
    xy = rng.integers(-4, 5, size=(n, 2)).astype(np.float64) * 0.75
    egos = rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False)
    offsets, rows = select_neighbours(
        xy, np.array([0, n]), np.zeros(egos.size, np.int64), egos, 3.0
    )
    dense, valid = scene_neighbours(xy, egos, 3.0)
    assert dense.shape == valid.shape == (egos.size, int(np.diff(offsets).max(initial=0)))
    for a in range(egos.size):
        assert dense[a][valid[a]].tolist() == rows[offsets[a] : offsets[a + 1]].tolist()
        assert valid[a].tolist() == sorted(valid[a].tolist(), reverse=True)  # a prefix


def test_nobody_near_gives_no_dense_column() -> None:
    dense, valid = scene_neighbours(np.array([[0.0, 0.0], [50.0, 0.0]]), np.array([0, 1]), 3.0)
    assert dense.shape == valid.shape == (2, 0)


def test_no_neighbours_gives_empty_segments() -> None:
    xy = np.array([[0.0, 0.0], [50.0, 0.0]])
    offsets, rows = select_neighbours(xy, np.array([0, 2]), np.array([0, 0]), np.array([0, 1]), 3.0)
    assert offsets.tolist() == [0, 0, 0] and rows.shape == (0,)


def test_left_pad_repeats_the_earliest_observed_point() -> None:
    window = np.full((2, 4, 2), np.nan)
    window[0] = [[9, 9], [1, 2], [3, 4], [5, 6]]  # 3 observed; the 9s are before a gap
    window[1, 3] = [7, 8]  # 1 observed
    pos, mask = left_pad(window, np.array([3, 1]))
    assert pos.dtype == np.float32 and mask.dtype == bool
    assert pos[0].tolist() == [[1, 2], [1, 2], [3, 4], [5, 6]]
    assert pos[1].tolist() == [[7, 8]] * 4
    assert mask.tolist() == [[False, True, True, True], [False, False, False, True]]
    with pytest.raises(ValueError, match=r"1\.\.4"):
        left_pad(window, np.array([0, 1]))


def test_pad_histories_right_aligns() -> None:
    pos, mask = pad_histories([np.array([[1.0, 1.0], [2.0, 2.0]]), np.ones((3, 2))], 3)
    assert pos[0].tolist() == [[1, 1], [1, 1], [2, 2]] and mask[0].tolist() == [0, 1, 1]
    assert mask[1].all()
    with pytest.raises(ValueError, match="4 points"):
        pad_histories([np.ones((4, 2))], 3)
