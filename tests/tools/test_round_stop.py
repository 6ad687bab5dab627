"""tools.round_stop replays a chain's stop rule with a shorter patience."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tools.round_stop import main, replay, rounds, table


def _log(path: Path, events: list[dict]) -> Path:
    path.write_text("".join(json.dumps(e) + "\n" for e in events))
    return path


def test_replay_follows_the_round_stop_rule() -> None:
    scores = [(100, 1.0), (200, 0.999), (300, 0.99), (400, 0.995), (500, 0.98), (600, 0.985)]
    # 0.25%: 200 is no gain on 100, 300 is (anchor 0.99), 400 no, 500 is, 600 no
    got = replay(scores, patience=1, min_delta=0.0025)
    assert (got.stop, got.kept) == (200, 0.999)
    got = replay(scores, patience=2, min_delta=0.0025)
    assert (got.stop, got.kept) == (600, 0.98)  # ran to the end of the log
    got = replay(scores, patience=1, min_delta=0.0)  # any decrease is a gain
    assert (got.stop, got.kept) == (400, 0.99)


def test_rounds_and_the_table_from_a_chain_log(tmp_path: Path) -> None:
    events = [
        {"event": "iter", "steps": 64, "iter": 50, "loss": 0.1},
        *(
            {"event": "round_val", "iter": i, "score": s}
            for i, s in ((100, 0.8), (200, 0.79), (300, 0.8), (400, 0.81))
        ),
        {"event": "resume", "steps": 64, "iter": 200},  # a resume from the save at 200
        {"event": "round_val", "iter": 300, "score": 0.801},
        {"event": "round_val", "iter": 400, "score": 0.81},
        {"event": "round", "steps": 64, "iterations": 400},
        *({"event": "round_val", "iter": i, "score": 0.7} for i in (100, 200, 300)),
        {"event": "round", "steps": 32, "iterations": 300},
        {"event": "round_val", "iter": 100, "score": 0.6},  # a round in progress: not counted
    ]
    log = _log(tmp_path / "log.jsonl", events)
    found = rounds(log)
    assert [r.steps for r in found] == [64, 32]
    assert found[0].scores == [(100, 0.8), (200, 0.79), (300, 0.801), (400, 0.81)]
    lines = table(log, [1, 2], 0.0025)
    assert lines[3].startswith("| 64 | 400 | 0.7900 | stops at 300, keeps 0.7900 (+0.00%)")
    assert lines[4].startswith("| 32 | 300 | 0.7000 | stops at 200, keeps 0.7000 (+0.00%)")
    assert lines[-2] == (
        "- patience 1: 200 of 700 iterations saved (29%); kept score at most +0.00% above the run's"
    )


def test_a_sweep_log_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    events = [{"event": "round_val", "iter": i, "score": 0.5} for i in (100, 100, 200, 100)]
    log = _log(tmp_path / "log.jsonl", [*events, {"event": "round", "steps": 4}])
    assert main([str(log)]) == 2
    assert "lambda sweep" in capsys.readouterr().err


def test_a_lambda_of_a_sweep_log_is_replayed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scores = {0.0: (0.9, 0.8, 0.85), 0.5: (0.7, 0.71, 0.72)}
    events = [
        {"event": "round_val", "iter": 100 * (i + 1), "score": s[i], "lam": lam}
        for i in range(3)
        for lam, s in scores.items()
    ]
    log = _log(tmp_path / "log.jsonl", [*events, {"event": "round", "round": 1, "steps": 4}])
    assert main([str(log)]) == 2  # which lambda? a clear error
    assert "--lam" in capsys.readouterr().err
    assert rounds(log, 0.5)[0].scores == [(100, 0.7), (200, 0.71), (300, 0.72)]
    assert rounds(log, 0.0)[0].scores == [(100, 0.9), (200, 0.8), (300, 0.85)]
    assert main([str(log), "--lam", "0.5", "--patience", "1"]) == 0
    out = capsys.readouterr().out
    assert "(lambda 0.5): 1 rounds" in out and "stops at 200, keeps 0.7000" in out
