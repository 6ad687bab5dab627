"""The val-sweep driver end to end on the smoke preset and the synthetic scene."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from cddm.cli import main
from cddm.eval.manifest import read_manifest

ROOT = Path(__file__).resolve().parents[1]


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
    env = {
        **os.environ,
        "PRESET": "smoke",
        "RUNS": str(runs),
        "RESULTS": str(results),
        "SCENES": "eth",
        "LAMS": "0,0.5",
        "WINDOWS": "8",
        "CDDM_DATA_ROOT": str(synthetic_root),
        "CDDM": str(Path(sys.executable).parent / "cddm"),
        "PY": sys.executable,
    }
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
