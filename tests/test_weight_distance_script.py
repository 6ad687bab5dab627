"""scripts/weight_distance.py: the relative L2 distance of every pair of denoisers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.training.config import model_config
from tests.conftest import TINY
from tests.scripts import load_script


def _save(model: TrajectoryModel, where: Path) -> Path:
    checkpoint.save_checkpoint(where, model, Card(role="student", steps=8, method="pretrain"))
    return where


def test_pairs_are_relative_to_the_first_and_sizes_must_match(
    tmp_path: Path, tiny_model, monkeypatch: pytest.MonkeyPatch
) -> None:
    script = load_script("weight_distance", monkeypatch)
    a = _save(tiny_model, tmp_path / "a")
    with torch.no_grad():
        for p in tiny_model.denoiser.parameters():
            p.mul_(1.1)  # every weight 10% larger: 10% of a's norm away
    b = _save(tiny_model, tmp_path / "b")
    out = tmp_path / "d.json"
    assert script.main(["--name", f"x={a}", "--name", f"y={b}", "--out", str(out)]) == 0
    ((pair,),) = [json.loads(out.read_text())["pairs"]]
    assert (pair["a"], pair["b"]) == ("x", "y")
    assert pair["relative_l2"] == pytest.approx(0.1, rel=1e-5)
    smaller = _save(TrajectoryModel(model_config(TINY.override(hidden=4))), tmp_path / "c")
    with pytest.raises(SystemExit, match="differ in size"):
        script.main(["--name", f"x={a}", "--name", f"z={smaller}"])
    with pytest.raises(SystemExit):
        script.main(["--name", f"{a}"])  # not NAME=DIR
