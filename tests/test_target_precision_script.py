"""scripts/target_precision.py: every round of a chain, its targets in fp32 and in bf16
on the same draws (smoke preset, synthetic data)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cddm.cli import main as cli
from cddm.diffusion.target import TARGETS
from tests.scripts import load_script


@pytest.fixture
def target_precision(monkeypatch: pytest.MonkeyPatch):
    return load_script("target_precision", monkeypatch)


def test_each_round_is_measured_against_the_teacher_it_distilled_from(
    target_precision, tmp_path: Path, synthetic_root: Path, monkeypatch
) -> None:
    runs = tmp_path / "runs"
    pretrain = ["pretrain", "--scene", "eth", "--preset", "smoke", "--no-progress"]
    assert cli([*pretrain, "--data-root", str(synthetic_root), "--out", str(runs)]) == 0
    chain = runs / "cpd"
    distill = ["distill", "--scene", "eth", "--data-root", str(synthetic_root)]
    distill += ["--preset", "smoke", "--no-progress", "--out", str(chain)]
    distill += ["--teacher", str(runs / "teacher" / "best")]
    assert cli([*distill, "--student", str(runs / "student" / "best")]) == 0
    monkeypatch.setenv("CDDM_DATA_ROOT", str(synthetic_root))
    out = tmp_path / "targets.json"
    args = ["--chain", str(chain), "--batches", "2", "--out", str(out)]
    assert target_precision.main([*args, "--teacher", str(runs / "teacher" / "best")]) == 0
    got = json.loads(out.read_text())
    rounds = sorted(p.name for p in chain.glob("round*-k*"))
    assert [r["round"] for r in got["rounds"]] == list(range(1, len(rounds) + 1))
    assert [f"round{r['round']:02d}-k{r['k']}" for r in got["rounds"]] == rounds
    for r in got["rounds"]:
        assert set(r["seconds"]) == {"fp32", "bf16"}
        for t in TARGETS:
            # bf16 ran (the targets differ), and by little against what is left to learn
            assert 0 < r[t]["bf16_diff_ms"] < r[t]["target_ms"]
            assert r[t]["ratio"] == pytest.approx(r[t]["bf16_diff_ms"] / r[t]["student_err_ms"])
    # round 1 is measured against the teacher the chain names, not any checkpoint given
    with pytest.raises(SystemExit, match="not the teacher"):
        target_precision.main([*args, "--teacher", str(runs / "student" / "best")])
