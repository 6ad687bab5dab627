"""Shared fixtures for the data tests; registers the opt-in ``data`` marker."""

from __future__ import annotations

from pathlib import Path

import pytest

from cddm.data import nuscenes
from cddm.data.ethucy import DataError, resolve_data_root


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "data: needs the real ETH-UCY files (set CDDM_DATA_ROOT); skipped otherwise"
    )
    config.addinivalue_line(
        "markers",
        "nuscenes: needs the real nuScenes prediction labels (set CDDM_NUSCENES_ROOT); "
        "skipped otherwise",
    )


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The real data root ($CDDM_DATA_ROOT, else ./data/eth_ucy), or skip the test."""
    root = resolve_data_root(None)
    if not root.is_dir():
        pytest.skip(f"ETH-UCY data root {root} not found; set CDDM_DATA_ROOT to run")
    return root


@pytest.fixture(scope="session")
def nuscenes_root() -> Path:
    """The real nuScenes prediction split ($CDDM_NUSCENES_ROOT), or skip the test."""
    try:
        root = nuscenes.resolve_data_root(None)
    except DataError:
        pytest.skip(f"set {nuscenes.DATA_ROOT_ENV} to the nuScenes prediction labels to run")
    if not (root / "test").is_dir():
        pytest.skip(f"nuScenes data root {root} has no test/ split")
    return root
