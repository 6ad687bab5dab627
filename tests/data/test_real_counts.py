"""Opt-in: full-window counts of every real test split (the usual published numbers)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cddm.data.windows import load_windows

EXPECTED_TEST_WINDOWS = {"eth": 364, "hotel": 1197, "univ": 24334, "zara1": 2356, "zara2": 5910}


@pytest.mark.data
@pytest.mark.parametrize("scene", sorted(EXPECTED_TEST_WINDOWS))
def test_test_split_full_windows(data_root: Path, scene: str) -> None:
    ws = load_windows(data_root, scene, "test", full_only=True)
    assert len(ws) == EXPECTED_TEST_WINDOWS[scene]
    assert bool(ws.hist_mask.all())  # evaluation windows have all 8 observed steps


@pytest.mark.data
def test_all_scenes_union_takes_each_recording_once(data_root: Path) -> None:
    from cddm.data.ethucy import DataError, load_split

    names = [r.name for r in load_split(data_root, "all", "train")]
    assert len(names) == len(set(names)) == 8  # 8 recordings, each with a train portion
    with pytest.raises(DataError, match="no test split"):
        load_split(data_root, "all", "test")
