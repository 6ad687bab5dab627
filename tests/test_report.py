"""docs/results.md generation from results JSON (structure, not numbers)."""

from __future__ import annotations

import json
from pathlib import Path

from cddm.report import write_results


def _eval(steps: list[int], ade: float, windows: int = 10) -> dict:
    def summ(v: float) -> dict:
        return {"mean": v, "std": 0.01, "per_seed": [v - 0.01, v, v + 0.01]}

    return {
        "precision": "fp32",
        "windows_evaluated": windows,
        "windows_total": 364,
        "checkpoint": {"hidden": 16},
        "results": {
            str(k): {
                "min_ade": summ(ade + 0.001 * k),
                "min_fde": summ(2 * ade),
                "joint_fde": summ(2.5 * ade),
                "seconds": 1.0,
            }
            for k in steps
        },
    }


def test_report_tables_from_results(tmp_path: Path) -> None:
    cpu = tmp_path / "results" / "cpu" / "eth"
    (cpu / "distill").mkdir(parents=True)
    (cpu / "student.json").write_text(json.dumps(_eval([128, 32, 8, 4, 2], 0.5)))
    (cpu / "teacher.json").write_text(json.dumps(_eval([128, 32, 8, 4, 2], 0.4)))
    (cpu / "distill" / "cpd-exact-student-k4.json").write_text(json.dumps(_eval([4], 0.45)))
    (cpu / "distill" / "cpd-exact-teacher-k4.json").write_text(json.dumps(_eval([4], 0.42)))
    (cpu / "teacher_log.jsonl").write_text(
        json.dumps({"event": "epoch", "epoch": 1, "val_min_ade": 0.5, "val_min_fde": 0.9}) + "\n"
    )
    out = write_results(tmp_path / "results", tmp_path / "docs" / "results.md")
    text = out.read_text()
    assert "| eth | ours H=16 | 10/364 | 0.628±0.010 / 1.000±0.010 |" in text
    assert "| eth | ours CDDM | 0.628 / 1.000 |" in text  # K=128 is the pretrained student
    assert "0.454 / 0.900" in text  # the K=4 CDDM cell
    assert "| hotel | ours H=256 | not run yet |" in text
    assert "eth, CDDM H=16 K=4" in text  # headline ratio line
    assert (tmp_path / "docs" / "val_curves.png").is_file()
    assert (tmp_path / "docs" / "fig4_eth_steps.png").is_file()
