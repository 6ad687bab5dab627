"""tools.report.round_length replays the stop rule on a round's selection scores and
reads off the estimate of the student each patience keeps."""

from __future__ import annotations

import json
from pathlib import Path

from tools.report.round_length import kept_row, section


def _rows(selection: list[float], estimate: list[float]) -> list[dict]:
    return [
        {
            "iteration": 100 * (i + 1),
            "selection_score": s,
            "estimate_score": e,
            "estimate_sd": 0.001,
        }
        for i, (s, e) in enumerate(zip(selection, estimate, strict=True))
    ]


def test_each_patience_keeps_the_lowest_selection_score_up_to_its_stop() -> None:
    # a chance dip at 500 (a "gain" of 0.5%) keeps patience 5 going; patience 3 stops at 400
    sel = [1.00, 1.001, 1.002, 1.003, 0.995, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    est = [0.90, 0.899, 0.898, 0.897, 0.905, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9]
    rows = _rows(sel, est)
    assert kept_row(rows, 3, 0.0025) == (400, rows[0])
    assert kept_row(rows, 5, 0.0025) == (1000, rows[4])  # 5 scores after the gain at 500
    assert kept_row(rows, 2, 0.0025) == (300, rows[0])


def test_the_section_sets_the_kept_estimates_side_by_side(tmp_path: Path) -> None:
    assert section(tmp_path) == []
    sel = [1.00, 1.001, 1.002, 1.003, 0.995, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    est = [0.90, 0.899, 0.898, 0.897, 0.905, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9]
    res = {
        "teacher": "runs/full/x/cpd-exact/round01-k64/teacher",
        "method": "cpd",
        "dataset": "nuscenes",
        "steps": 32,
        "iterations": 1200,
        "every": 100,
        "selection_windows": 256,
        "estimate_windows": 1024,
        "seeds": 3,
        "wall_seconds": 600.0,
        "rows": _rows(sel, est),
    }
    (tmp_path / "a.json").write_text(json.dumps(res))
    lines = section(tmp_path)
    row = next(
        line
        for line in lines
        if line.startswith("| CPD 64 -> 32, nuscenes: `runs/full/x/cpd-exact/round01-k64` |")
    )
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "0.9000 / 0.8980 / 0.9000 / 0.9000"
    assert cells[2] == "0.8970 (400)"
    assert cells[3:6] == ["300, 0.9000 (± 0.0010)", "400, 0.9000 (± 0.0010)",
                          "1000, 0.9050 (± 0.0010)"]  # fmt: skip
    assert cells[6] == "-0.55%"  # patience 3 keeps the better student here
    # a file that records the rule it ran with (patience 3): that one, shown once
    (tmp_path / "a.json").write_text(
        json.dumps({**res, "stop_rule": {"round_patience": 3, "round_min_delta": 0.0025}})
    )
    header = next(line for line in section(tmp_path) if line.startswith("| round |"))
    assert header.count("patience 3: stops") == 1 and "patience 2 vs 3" in header
    assert "Rounds whose preset had patience 3, 0.25% minimum gain:" in section(tmp_path)
    # beside a file from before the field (patience 5 then): a table for each rule
    (tmp_path / "b.json").write_text(json.dumps(res))
    lines = section(tmp_path)
    headers = [line for line in lines if line.startswith("| round |")]
    assert len(headers) == 2 and "patience 3 vs 5" in headers[0] and "2 vs 3" in headers[1]
