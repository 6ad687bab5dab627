"""Shared fixtures: a tiny synthetic pedestrian scene and tiny models."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cddm.data.ethucy import read_recording
from cddm.data.windows import WindowSet, build_windows
from cddm.model.trajectory import TrajectoryModel
from cddm.training.config import PRESETS, model_config

# The smoke preset without dropout, so that runs are exactly reproducible.
TINY = PRESETS["smoke"].teacher.override(decoder_dropout=0.0, encoder_dropout=0.0)


def write_synthetic_scene(path: Path, *, seed: int, peds: int = 12, frames: int = 60) -> Path:
    """Walkers with random constant velocities (+ small jitter), staggered
    entries, in a 6 m square so that many are neighbours. Raw ETH-UCY format."""
    rng = np.random.default_rng(seed)
    rows = []
    for ped in range(peds):
        start = int(rng.integers(0, frames // 3))
        length = int(rng.integers(22, frames - start + 1))
        p0 = rng.uniform(-3, 3, size=2)
        v = rng.normal(0, 0.5, size=2) + np.array([0.8, 0.0]) * rng.choice([-1, 1])
        for k in range(length):
            xy = p0 + v * 0.4 * k + rng.normal(0, 0.01, size=2)
            rows.append((10 * (start + k), ped + 1, xy[0], xy[1]))
    rows.sort()
    path.write_text("".join(f"{f:.1f}\t{p:.1f}\t{x:.3f}\t{y:.3f}\n" for f, p, x, y in rows))
    return path


def write_synthetic_root(root: Path, scene: str = "eth") -> Path:
    """A data root with train/val/test splits of one synthetic scene."""
    for i, split in enumerate(("train", "val", "test")):
        d = root / scene / split
        d.mkdir(parents=True)
        for j in range(2 if split == "train" else 1):
            write_synthetic_scene(d / f"synthetic{j}_{split}.txt", seed=10 * i + j)
    return root


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_root(tmp_path_factory.mktemp("eth_ucy"))


@pytest.fixture(scope="session")
def synthetic_windows(synthetic_root: Path) -> tuple[WindowSet, WindowSet]:
    """(train windows with short histories, full val windows)."""
    train = [read_recording(p) for p in sorted((synthetic_root / "eth" / "train").glob("*.txt"))]
    val = [read_recording(p) for p in sorted((synthetic_root / "eth" / "val").glob("*.txt"))]
    return build_windows(train, full_only=False), build_windows(val, full_only=True)


@pytest.fixture
def tiny_model() -> TrajectoryModel:
    import torch

    torch.manual_seed(0)
    return TrajectoryModel(model_config(TINY)).eval()
