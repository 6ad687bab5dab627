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
