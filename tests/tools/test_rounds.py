"""tools.rounds: a run's rounds and their K come from reports and cards, not names."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tools import rounds


def _round(run: Path, name: str, n: int, steps: int, roles=("student", "teacher"), report=True):
    d = run / name
    for role in roles:
        (d / role).mkdir(parents=True)
        card = {"role": role, "steps": steps, "method": "cpd", "round": n}
        (d / role / "card.json").write_text(json.dumps(card))
    if report:
        (d / "report.json").write_text(json.dumps({"round": n, "steps": steps}))
    return d


def test_k_comes_from_the_card(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "cpd-exact"
    r1 = _round(run, "round01-k8", 1, 4)  # the directory name says 8: the card says 4
    r2 = _round(run, "zz-second", 2, 2, roles=("student",))
    _round(run, "round03-k1", 3, 1, report=False)  # unfinished: no report yet
    assert rounds.finished_rounds(run, "student") == [(4, r1 / "student"), (2, r2 / "student")]
    assert rounds.finished_rounds(run, "teacher") == [(4, r1 / "teacher")]
    assert rounds.round_checkpoint(run, "student", 4) == r1 / "student"
    with pytest.raises(rounds.RoundError, match="no finished round"):
        rounds.round_checkpoint(run, "student", 8)
    assert rounds.main([str(run), "--role", "student"]) == 0
    assert capsys.readouterr().out == f"4\t{r1 / 'student'}\n2\t{r2 / 'student'}\n"
    assert rounds.main([str(run), "--role", "teacher", "--steps", "4"]) == 0
    assert capsys.readouterr().out == f"{r1 / 'teacher'}\n"
    assert rounds.main([str(run), "--steps", "1"]) == 2
    assert "K=1" in capsys.readouterr().err


def test_a_card_that_disagrees_with_its_report_is_an_error(tmp_path: Path) -> None:
    d = _round(tmp_path / "run", "round01-k4", 1, 4)
    (d / "report.json").write_text(json.dumps({"round": 1, "steps": 8}))
    with pytest.raises(rounds.RoundError, match="card says 4 steps"):
        rounds.finished_rounds(tmp_path / "run", "student")
    assert rounds.main([str(tmp_path / "nope")]) == 2
