"""The GPU script's CPU dry run: smoke presets on the synthetic scene, end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_script_dry_run_on_cpu(tmp_path: Path, synthetic_root: Path) -> None:
    out = tmp_path / "out"
    env = {
        **os.environ,
        "PRESET": "smoke",
        "DISTILL_PRESET": "smoke",
        "DEVICE": "cpu",
        "SCENES": "eth",
        "OUT": str(out),
        "RUNS": str(tmp_path / "runs"),
        "CDDM_DATA_ROOT": str(synthetic_root),
        "CDDM": str(Path(sys.executable).parent / "cddm"),
        "BUDGET_S": "300",
        # the `gpu` preset's large-model passes run in bf16 (auto on a GPU): so here too
        "TEACHER_PRECISION": "bf16",
    }
    res = subprocess.run(
        ["bash", "scripts/gpu_full.sh"], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert res.returncode == 0, res.stdout + res.stderr
    scene = out / "eth"
    for name in ("teacher_train.json", "student_train.json", "student_card.json"):
        assert (scene / name).is_file(), name
    reports = sorted((scene / "cpd").glob("round*/report.json"))
    assert [json.loads(r.read_text())["steps"] for r in reports] == [4, 2]
    for r in reports:
        report = json.loads(r.read_text())
        assert report["teacher_precision"] == "bf16", r
        assert set(report["teacher_passes"]) == {"bf16"}, r
    versions = sorted(p.name for p in (scene / "registry" / "eth").iterdir())
    assert versions == ["r00-student-k8", "r01-student-k4", "r02-student-k2"]
    assert "0 problems" in (scene / "registry_verify.txt").read_text()
    assert (out / "machine.json").is_file() and (out / "eth.log").is_file()
