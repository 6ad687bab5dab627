"""scripts/sample_spread.py on a `full` layout (smoke preset, synthetic scene): every
model it finds scored on the same val windows, the rest skipped, and the report's
table and lambda lines built from the file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from cddm.cli import main as cli
from tests.scripts import load_script
from tools.report.distill import full_spread_section

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def sample_spread(monkeypatch: pytest.MonkeyPatch):
    return load_script("sample_spread", monkeypatch)


def test_full_layout_scores_what_exists_on_val(
    sample_spread, tmp_path: Path, synthetic_root: Path, monkeypatch
) -> None:
    runs, results = tmp_path / "runs", tmp_path / "results"
    scene = runs / "full" / "eth"
    common = ["--scene", "eth", "--preset", "smoke", "--data-root", str(synthetic_root)]
    assert cli(["pretrain", *common, "--no-progress", "--out", str(scene)]) == 0
    pair = [
        "--teacher",
        str(scene / "teacher" / "best"),
        "--student",
        str(scene / "student" / "best"),
    ]
    chain = ["--method", "cpd", "--target", "exact", "--lam", "0.5"]
    assert (
        cli(["distill", *common, *pair, *chain, "--no-progress", "--out", str(scene / "cpd-exact")])
        == 0
    )
    sweep = ["--lams", "0,0.5", "--teachers-from", str(scene / "cpd-exact")]
    out = ["--out", str(scene / "sweep-exact")]
    assert cli(["distill", *common, *pair, "--method", "cpd", *sweep, "--no-progress", *out]) == 0
    monkeypatch.setenv("CDDM_DATA_ROOT", str(synthetic_root))
    args = ["--layout", "full", "--scene", "eth", "--runs", str(runs), "--results", str(results)]
    assert sample_spread.main([*args, "--max-windows", "8", "--num-samples", "4"]) == 0
    got = json.loads((results / "full" / "eth" / "spread-val.json").read_text())
    assert got["split"] == "val" and got["windows_evaluated"] == 8
    assert got["machine"]["cores"] >= 1 and got["machine"]["cpu"]  # where it was measured
    labels = {(r["label"], r["steps"]) for r in got["rows"]}
    for k in (4, 2):  # no PD chain, no paper-target sweep: skipped
        assert {("Baseline H=256", k), ("CDDM chain lambda=0.5", k)} <= labels
        assert {("CDDM lambda=0", k), ("CDDM lambda=0.5", k)} <= labels
        assert ("PD H=16", k) not in labels and ("CDDM paper target lambda=0", k) not in labels
    assert ("Baseline H=256", 128) in labels
    for r in got["rows"]:
        assert all(math.isfinite(r[m]) for m in ("min_ade", "min_fde", "mean_ade"))
        assert r["endpoint_spread"] > 0 and r["min_ade"] <= r["mean_ade"]
        assert not Path(r["checkpoint"]).is_absolute()
    lines = full_spread_section(results)
    assert any(x.startswith("### Sample spread (eth val") for x in lines)
    assert sum(x.startswith("- CDDM, K=") for x in lines) == 2  # one lambda line per K
    assert sum(x.startswith("| CDDM lambda=") for x in lines) == 4
    # no data root: a clear error, not a crash
    monkeypatch.delenv("CDDM_DATA_ROOT")
    with pytest.raises(SystemExit):
        sample_spread.main(args)
