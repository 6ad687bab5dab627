"""tools.report.fit: each chain's fit losses and val scores side by side, per K."""

from __future__ import annotations

import json
from pathlib import Path

from tools.report.fit import section


def _report(path: Path, k: int, losses: dict[str, float], ade: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    val = {"min_ade": ade, "min_fde": 2 * ade, "joint_fde": 3 * ade}
    path.write_text(json.dumps({"steps": k, "losses": losses, "student_val": val}))


def test_the_fit_table_sets_the_chains_side_by_side(tmp_path: Path) -> None:
    assert section(tmp_path) == []
    rounds = tmp_path / "full" / "nuscenes" / "rounds"
    for n, k in enumerate((4, 2), start=1):
        _report(rounds / "pd-exact" / f"round{n:02d}-k{k}.json", k, {"student": 0.01 * n}, 0.5)
        cpd = {"student": 0.3, "student_teacher": 0.05 * n, "accelerate": 0.002}
        _report(rounds / "cpd-exact" / f"round{n:02d}-k{k}.json", k, cpd, 0.6)
    # the first round's length and wall time (a report from before they were kept: none)
    path = rounds / "cpd-exact" / "round01-k4.json"
    path.write_text(
        json.dumps({**json.loads(path.read_text()), "iterations": 1500, "seconds": 3361})
    )
    _report(rounds / "sweep-exact" / "lam0" / "round01-k4.json", 4, {"student": 0.03}, 0.55)
    (rounds / "pd-exact" / "notes.json").write_text("{}")  # not a round report: ignored
    record = {"distill_config": {"lam": 0.25}}
    (rounds / "cpd-exact" / "config.json").write_text(json.dumps(record))
    lines = section(tmp_path)
    assert any("| CPD (lambda 0.25) val |" in x for x in lines)  # what the chain ran with
    rows = [x for x in lines if x.startswith("| 4 |") or x.startswith("| 2 |")]
    assert rows == [
        "| 4 | 0.0100 | 0.0500 | 0.0020 | 0.0300 | 0.500 / 1.000 | 0.600 / 1.200 | 0.550 / 1.100 "
        "| 1500, 56 min |",
        "| 2 | 0.0200 | 0.1000 | 0.0020 | – | 0.500 / 1.000 | 0.600 / 1.200 | – | – |",
    ]
    assert lines[lines.index(rows[-1]) + 2].endswith(": K=4 5.0x, K=2 5.0x.")
    # lambda 0 (0.55 / 1.10) against PD (0.5 / 1.0) where both have the round
    assert lines[lines.index(rows[-1]) + 3].endswith("this subset): K=4 +10.0%.")
