"""The val-sweep driver end to end on the smoke preset and the synthetic scene."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from cddm.cli import main
from cddm.eval.manifest import read_manifest

ROOT = Path(__file__).resolve().parents[1]


def _env(runs: Path, results: Path, root: Path) -> dict[str, str]:
    return {
        **os.environ,
        "PRESET": "smoke",
        "RUNS": str(runs),
        "RESULTS": str(results),
        "SCENES": "eth",
        "LAMS": "0,0.5",
        "WINDOWS": "8",
        "CDDM_DATA_ROOT": str(root),
        "CDDM": str(Path(sys.executable).parent / "cddm"),
        "PY": sys.executable,
    }


def test_val_sweep_records_every_target_lambda_and_k(tmp_path: Path, synthetic_root: Path) -> None:
    runs, results = tmp_path / "runs", tmp_path / "results"
    assert (
        main(
            [
                "pretrain",
                "--scene",
                "eth",
                "--preset",
                "smoke",
                "--data-root",
                str(synthetic_root),
                "--out",
                str(runs / "eth"),
                "--no-progress",
            ]
        )
        == 0
    )
    env = _env(runs, results, synthetic_root)
    for _ in range(2):  # the second run finds everything done
        res = subprocess.run(
            ["bash", "scripts/run_val_sweep.sh"], cwd=ROOT, env=env, capture_output=True, text=True
        )
        assert res.returncode == 0, res.stdout + res.stderr
    entries = read_manifest(results / "manifest.jsonl")
    got = sorted((e.run, e.steps) for e in entries)
    want = sorted(
        (f"sweep-{t}-lam{lam}", k)
        for t in ("exact", "paper")
        for lam in ("0", "0.5")
        for k in (4, 2)
    )
    assert got == want and {e.split for e in entries} == {"val"}
    # the eight students were trained together, on the same teacher passes
    for t in ("exact", "paper"):
        record = json.loads((runs / "eth" / f"sweep-{t}" / "config.json").read_text())
        assert record["targets"] == ["exact", "paper"]


def test_a_sweep_begun_one_target_at_a_time_goes_on_as_it_began(
    tmp_path: Path, synthetic_root: Path
) -> None:
    runs, results = tmp_path / "runs", tmp_path / "results"
    data = ["--scene", "eth", "--preset", "smoke", "--data-root", str(synthetic_root)]
    assert main(["pretrain", *data, "--out", str(runs / "eth"), "--no-progress"]) == 0
    run = runs / "eth"
    common = [*data, "--no-progress", "--teacher", str(run / "teacher" / "best")]
    common += ["--student", str(run / "student" / "best"), "--method", "cpd"]
    chain = [
        "distill",
        *common,
        "--target",
        "exact",
        "--lam",
        "0.5",
        "--out",
        str(run / "cpd-exact"),
    ]
    assert main(chain) == 0
    sweep = ["distill", *common, "--lams", "0,0.5", "--teachers-from", str(run / "cpd-exact")]
    assert main([*sweep, "--target", "exact", "--out", str(run / "sweep-exact")]) == 0
    res = subprocess.run(
        ["bash", "scripts/run_val_sweep.sh"],
        cwd=ROOT,
        env=_env(runs, results, synthetic_root),
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    for t in ("exact", "paper"):
        record = json.loads((run / f"sweep-{t}" / "config.json").read_text())
        assert "targets" not in record and record["distill_config"]["target"] == t
    assert len(read_manifest(results / "manifest.jsonl")) == 8
