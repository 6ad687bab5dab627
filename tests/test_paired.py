"""Per-window errors on disk and the paired differences computed from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cddm.eval.paired import (
    WindowErrors,
    load_window_errors,
    paired_difference,
    save_window_errors,
    windows_path,
)


def test_windows_path_sits_beside_the_result() -> None:
    assert windows_path(Path("r/cddm-k2.json")) == Path("r/cddm-k2.windows.safetensors")


def test_round_trip_keeps_every_k_and_seed(tmp_path: Path) -> None:
    idx = np.array([7, 3, 11])
    errors = {
        (2, 0): {"min_ade": torch.tensor([1.0, 2.0, 3.0]), "min_fde": torch.tensor([2.0, 4, 6])},
        (4, 1): {"min_ade": torch.tensor([0.5, 0.5, 0.5]), "min_fde": torch.tensor([1.0, 1, 1])},
    }
    path = tmp_path / "x.windows.safetensors"
    save_window_errors(path, idx, errors)
    back = load_window_errors(path)
    assert back.windows.tolist() == [7, 3, 11]
    assert back.seeds(2) == [0] and back.seeds(4) == [1] and back.seeds(8) == []
    assert torch.equal(back.errors[(2, 0, "min_fde")], torch.tensor([2.0, 4, 6]))


def test_metrics_that_share_storage_are_saved(tmp_path: Path) -> None:
    both = torch.arange(6, dtype=torch.float64).reshape(2, 3)  # two views of one array
    same = torch.ones(3)
    errors = {
        (2, 0): {"min_ade": both[0], "min_fde": both[1]},
        (2, 1): {"min_ade": same, "min_fde": same},
    }
    path = tmp_path / "x.windows.safetensors"
    save_window_errors(path, np.arange(3), errors)
    back = load_window_errors(path)
    assert back.errors[(2, 0, "min_fde")].tolist() == [3.0, 4.0, 5.0]
    assert back.errors[(2, 0, "min_fde")].dtype == torch.float32


def test_a_metric_of_the_wrong_length_is_refused(tmp_path: Path) -> None:
    errors = {(2, 0): {"min_ade": torch.ones(2), "min_fde": torch.ones(3)}}
    with pytest.raises(ValueError, match="K=2 seed 0: 2 errors for 3 windows"):
        save_window_errors(tmp_path / "x.windows.safetensors", np.arange(3), errors)


def _errors(tmp_path: Path, name: str, idx: np.ndarray, per_seed: dict) -> WindowErrors:
    path = tmp_path / f"{name}.windows.safetensors"
    save_window_errors(path, idx, per_seed)
    return load_window_errors(path)


def test_paired_difference_averages_shared_seeds_then_windows(tmp_path: Path) -> None:
    idx = np.arange(4)
    base = torch.tensor([1.0, 2.0, 3.0, 4.0])
    a = _errors(
        tmp_path,
        "a",
        idx,
        {(128, s): {"min_ade": base + s, "min_fde": 2 * base} for s in (0, 1, 2)},
    )
    b = _errors(
        tmp_path,
        "b",
        idx,
        {
            (2, s): {"min_ade": base + torch.tensor([0.0, 1, 0, 1]), "min_fde": 2 * base}
            for s in (0, 1)
        },
    )
    d = paired_difference(a, 128, b, 2, "min_ade")
    # seeds 0 and 1 only (seed 2 is A's alone): per window (0.5, -0.5, 0.5, -0.5)
    diffs = torch.tensor([0.5, -0.5, 0.5, -0.5])
    assert d.seeds == 2 and d.windows == 4
    assert d.difference == pytest.approx(0.0)
    assert d.se == pytest.approx(float(diffs.std() / 2))
    fde = paired_difference(a, 128, b, 2, "min_fde")
    assert fde.difference == 0.0 and fde.se == 0.0


def test_paired_difference_refuses_what_cannot_be_paired(tmp_path: Path) -> None:
    one = {(2, 0): {"min_ade": torch.ones(3), "min_fde": torch.ones(3)}}
    a = _errors(tmp_path, "a", np.arange(3), one)
    other_windows = _errors(tmp_path, "b", np.array([0, 1, 5]), one)
    other_seed = _errors(
        tmp_path, "c", np.arange(3), {(2, 1): {"min_ade": torch.ones(3), "min_fde": torch.ones(3)}}
    )
    with pytest.raises(ValueError, match="not made on the same windows"):
        paired_difference(a, 2, other_windows, 2, "min_ade")
    with pytest.raises(ValueError, match="no sampling seed is shared by K=2 and K=2"):
        paired_difference(a, 2, other_seed, 2, "min_ade")
    with pytest.raises(ValueError, match="metric must be one of"):
        paired_difference(a, 2, a, 2, "joint_fde")
