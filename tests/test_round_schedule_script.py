"""The round learning-rate schedule A/B driver end to end on the smoke preset."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from cddm.cli import main
from tools.report.round_schedule import section

ROOT = Path(__file__).resolve().parents[1]


def test_each_cap_runs_a_chain_and_scores_its_k4_and_k2_students_on_val(
    tmp_path: Path, synthetic_root: Path
) -> None:
    runs, results = tmp_path / "runs", tmp_path / "results"
    pretrain = ["pretrain", "--scene", "eth", "--preset", "smoke", "--no-progress"]
    assert main([*pretrain, "--data-root", str(synthetic_root), "--out", str(runs / "eth")]) == 0
    env = {
        **os.environ,
        "PRESET": "smoke",
        "SCENE": "eth",
        "TEACHER": str(runs / "eth" / "student" / "best"),
        "ITERS": "3 2",
        "WINDOWS": "8",
        "RUNS": str(runs / "ab"),
        "RESULTS": str(results),
        "CDDM_DATA_ROOT": str(synthetic_root),
        "CDDM": str(Path(sys.executable).parent / "cddm"),
        "PY": sys.executable,
    }
    for _ in range(2):  # the second run finds everything done
        res = subprocess.run(
            ["bash", "scripts/round_schedule_ab.sh"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
        )
        assert res.returncode == 0, res.stdout + res.stderr
    for cap in (3, 2):
        got = results / f"cap{cap}"
        rounds = sorted(got.glob("round*.json"))
        assert rounds and all(json.loads(p.read_text())["iterations"] <= cap for p in rounds)
        for k in (4, 2):
            score = json.loads((got / f"val-k{k}.json").read_text())
            assert score["split"] == "val" and str(k) in score["results"]
        config = json.loads((runs / "ab" / f"cap{cap}" / "config.json").read_text())
        cfg = config["distill_config"]
        assert cfg["iterations"] == cap and cfg["method"] == "pd"
    rows = [line for line in section(results) if line.startswith("| ") and " iterations | " in line]
    assert [r.split(" |")[0] for r in rows] == ["| 2 iterations", "| 3 iterations"]
