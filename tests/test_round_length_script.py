"""scripts/round_length.py: one round past its stop rule, every check's student scored
on the selection subset and on other val windows (smoke preset, synthetic data)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from cddm.cli import main as cli
from cddm.training.distill import PRESETS
from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def round_length(monkeypatch: pytest.MonkeyPatch):
    return load_script("round_length", monkeypatch)


@pytest.mark.parametrize("method", ["pd", "cpd"])
def test_every_check_is_kept_and_scored_twice(
    round_length, method: str, tmp_path: Path, synthetic_root: Path, monkeypatch
) -> None:
    runs = tmp_path / "runs"
    pretrain = ["pretrain", "--scene", "eth", "--preset", "smoke", "--no-progress"]
    assert cli([*pretrain, "--data-root", str(synthetic_root), "--out", str(runs)]) == 0
    monkeypatch.setenv("CDDM_DATA_ROOT", str(synthetic_root))
    args = ["--scene", "eth", "--preset", "smoke", "--iterations", "6", "--every", "2"]
    args += ["--windows", "8", "--seeds", "2", "--out", str(tmp_path / "out.json")]
    if method == "pd":
        args += ["--teacher", str(runs / "student" / "best")]
    else:
        args += ["--method", "cpd", "--teacher", str(runs / "teacher" / "best")]
        args += ["--student", str(runs / "student" / "best")]
    assert round_length.main(args) == 0
    got = json.loads((tmp_path / "out.json").read_text())
    assert got["method"] == method and got["lam"] == (0.5 if method == "cpd" else 0.0)
    assert [r["iteration"] for r in got["rows"]] == [2, 4, 6]  # not stopped by the rule
    smoke = PRESETS["smoke"]  # the rule it replays is the preset's, not the one it ran
    assert got["stop_rule"] == {
        "round_patience": smoke.round_patience,
        "round_min_delta": smoke.round_min_delta,
    }
    for row in got["rows"]:
        assert all(math.isfinite(row[k]) for k in ("selection_score", "estimate_score"))
        assert row["estimate_sd"] >= 0
    # the students differ from check to check (each check's own EMA was kept)
    assert len({r["estimate_score"] for r in got["rows"]}) > 1
    with pytest.raises(SystemExit):
        round_length.main([*args[:-4], "--iterations", "5", "--every", "2"])
