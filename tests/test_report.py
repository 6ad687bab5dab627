"""docs/results.md generation from results JSON (structure, not numbers)."""

from __future__ import annotations

import json
from pathlib import Path

from tools.report.results import write_results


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


def test_report_val_section_and_budget(tmp_path: Path) -> None:
    d = tmp_path / "results" / "cpu" / "eth" / "distill"
    d.mkdir(parents=True)
    (d.parent / "student.json").write_text(json.dumps(_eval([128, 4, 2], 0.5)))
    (d / "ddim-student.json").write_text(json.dumps(_eval([4, 2], 0.5)))
    (d / "val-ddim-student.json").write_text(json.dumps(_eval([128, 4, 2], 0.3)))
    for k in (4, 2):
        (d / f"cpd-exact-student-k{k}.json").write_text(json.dumps(_eval([k], 0.6)))
        (d / f"pd-exact-student-k{k}.json").write_text(json.dumps(_eval([k], 0.55)))
        (d / f"val-cpd-exact-student-k{k}.json").write_text(json.dumps(_eval([k], 0.2)))
        (d / f"val-pd-exact-student-k{k}.json").write_text(json.dumps(_eval([k], 0.25)))
        (d / f"cpd-exact-it480-student-k{k}.json").write_text(json.dumps(_eval([k], 0.52)))
    cfg = {"config": {"iterations": 480, "batch_size": 128}, "rounds": [{"seconds": 60.0}]}
    (d / "cpd-exact-it480-train.json").write_text(json.dumps(cfg))
    row = {"label": "PD H=16", "steps": 2, "min_ade": 0.5, "min_fde": 1.0}
    row |= {"mean_ade": 1.5, "endpoint_spread": 0.75}
    sp = {"scene": "eth", "split": "test", "windows_evaluated": 8, "windows_total": 9}
    lam = [
        {**row, "label": f"CDDM lambda={v}", "endpoint_spread": 1 - v, "min_fde": 1 + v}
        for v in (0.5, 0.25)
    ]
    sp |= {"num_samples": 20, "rows": [row, *lam]}
    (d / "spread.json").write_text(json.dumps(sp))
    text = write_results(tmp_path / "results", tmp_path / "docs" / "results.md").read_text()
    assert "| PD H=16 | 2 | 0.500 / 1.000 | 1.500 | 0.750 |" in text
    assert "- K=2, lambda 0.25, 0.5: spread 0.750, 0.500 (falls with lambda); minFDE" in text
    # CDDM is best on val (0.2 < 0.25 < 0.3) and worst on test (0.6 > 0.55 > 0.5).
    assert "- val, K=4: CDDM ahead of both PD and DDIM on ADE and FDE: eth yes." in text
    assert "- test, K=2: CDDM ahead of both PD and DDIM on ADE and FDE: eth no." in text
    assert "| eth | val | 0.428 / 0.600 | 0.304 / 0.600 | 0.254 / 0.500 | 0.204 / 0.400 |" in text
    assert "| cpd-exact-it480 | 480 | 0.524 / 1.040 | 0.522 / 1.040 | – | – |" in text
    assert "4x iterations per round 0.524 / 1.040 at K=4, 0.522 / 1.040 at K=2." in text


def test_distill_target_check_says_met_or_not(tmp_path: Path) -> None:
    from cddm.data.ethucy import SCENES
    from tools.report.distill import _target_check

    tmp_path = tmp_path / "cpu"  # distill_section reads <results>/cpu
    for s in SCENES:
        d = tmp_path / s / "distill"
        d.mkdir(parents=True)
        (d.parent / "teacher.json").write_text(json.dumps(_eval([128], 0.15)))
        (d.parent / "student.json").write_text(json.dumps(_eval([128, 4, 2], 0.3)))
        for k in (4, 2):
            (d / f"cpd-exact-student-k{k}.json").write_text(json.dumps(_eval([k], 0.21)))
            (d / f"pd-exact-student-k{k}.json").write_text(json.dumps(_eval([k], 0.25)))
    k4, k2 = _target_check(tmp_path)
    # CDDM 0.214 / 0.42 vs paper 0.26 / 0.44: met; vs our baseline 0.278 / 0.3: FDE +40%.
    assert k4.startswith("- Target at K=4, five-scene average 0.214 / 0.420:")
    assert "paper's CDDM row 0.26 / 0.44: met" in k4
    assert "128-step 0.278 / 0.300 (-23% / +40%): NOT met;" in k4
    assert "ahead of PD: met; ahead of DDIM: met." in k4
    assert "paper's CDDM row 0.27 / 0.45: met" in k2
    from tools.report.distill import distill_section

    text = "\n".join(distill_section(tmp_path.parent, tmp_path / "docs"))
    assert "(fig4_avg_steps.png)" in text
    assert (tmp_path / "docs" / "fig4_avg_steps.png").is_file()
