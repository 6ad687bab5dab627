"""A compact snapshot carries a run to another machine: restore, then train on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cddm.store import checkpoint
from cddm.training import state as run_state
from cddm.training.pretrain import pretrain
from cddm.training.snapshot import main, restore_snapshot, save_snapshot
from tests.conftest import TINY

DATA = {"dataset": "synthetic"}


def _epochs(run: Path) -> list[dict]:
    lines = (run / "log.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["event"] == "epoch"]


def test_snapshot_restore_and_continue(tmp_path: Path, synthetic_windows) -> None:
    train, val = synthetic_windows
    cfg = TINY.override(epochs=3)
    run, snap, moved = tmp_path / "run", tmp_path / "snap", tmp_path / "moved"
    kw = dict(role="teacher", train_set=train, val_set=val, data=DATA, progress=False)
    pretrain(cfg, out=run, stop_after=2, **kw)  # type: ignore[arg-type]
    save_snapshot(run, snap)
    # compact: fp16 weights and EMA, no AdamW moments
    kept = checkpoint.load_tensors(snap / "snapshot.safetensors")
    assert not any(k.startswith("opt.") for k in kept)
    assert {v.dtype for k, v in kept.items() if k.startswith(("model.", "ema."))} == {torch.float16}

    restore_snapshot(snap, moved)
    tensors, meta = run_state.load_state(run_state.latest_state(moved))  # type: ignore[arg-type]
    original, _ = run_state.load_state(run_state.latest_state(run))  # type: ignore[arg-type]
    for k, v in original.items():
        if k.startswith("model."):
            torch.testing.assert_close(tensors[k], v, rtol=1e-3, atol=1e-4)
    assert meta["epoch"] == 2 and meta["restored_from_snapshot"] == [2]
    with pytest.raises(FileExistsError):
        restore_snapshot(snap, moved)

    info = pretrain(cfg, out=moved, **kw)  # type: ignore[arg-type]
    assert [r["epoch"] for r in _epochs(moved)] == [1, 2, 3]  # the log came along
    assert info.epochs_run == 3 and (moved / "best" / "card.json").is_file()
    best, card = checkpoint.load_checkpoint(moved / "best")
    assert card.epoch is not None and next(best.parameters()).dtype == torch.float32
    assert card.extra.get("rounded_by_snapshot") == "fp16" or card.epoch == 3


def test_a_mirrored_run_keeps_its_mirror_generator_through_a_snapshot(
    tmp_path: Path, synthetic_windows
) -> None:
    train, val = synthetic_windows
    cfg = TINY.override(epochs=3, mirror=True)
    run, snap, moved = tmp_path / "run", tmp_path / "snap", tmp_path / "moved"
    kw = dict(role="teacher", train_set=train, val_set=val, data=DATA, progress=False)
    pretrain(cfg, out=run, stop_after=2, **kw)  # type: ignore[arg-type]
    save_snapshot(run, snap)
    restore_snapshot(snap, moved)
    original, _ = run_state.load_state(run_state.latest_state(run))  # type: ignore[arg-type]
    tensors, _ = run_state.load_state(run_state.latest_state(moved))  # type: ignore[arg-type]
    assert torch.equal(tensors["mirror_rng"], original["mirror_rng"])  # exact, not rounded
    info = pretrain(cfg, out=moved, **kw)  # type: ignore[arg-type]  # resumes, not refused
    assert info.epochs_run == 3 and [r["epoch"] for r in _epochs(moved)] == [1, 2, 3]


def test_cli_refuses_a_run_without_state(tmp_path: Path, capsys) -> None:
    assert main(["save", str(tmp_path / "none"), str(tmp_path / "snap")]) == 2
    assert "no training state" in capsys.readouterr().err


def test_a_snapshot_takes_the_best_its_state_names(
    tmp_path: Path, synthetic_windows, monkeypatch
) -> None:
    """Snapshotted between the save of its state and the swap of the best it staged,
    a run carries the staged best (the one its state names), not the best/ before it."""
    train, val = synthetic_windows
    cfg = TINY.override(epochs=3, lr=3e-3)
    run, snap, moved = tmp_path / "run", tmp_path / "snap", tmp_path / "moved"
    kw = dict(role="teacher", train_set=train, val_set=val, data=DATA, progress=False)
    real, calls = run_state.promote_best, {"n": 0}

    def stopped(out: Path) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        real(out)

    monkeypatch.setattr(run_state, "promote_best", stopped)
    with pytest.raises(KeyboardInterrupt):
        pretrain(cfg, out=run, **kw)  # type: ignore[arg-type]
    monkeypatch.undo()
    assert checkpoint.read_card(run / "best").epoch == 1
    save_snapshot(run, snap)
    assert checkpoint.read_card(snap / "best").epoch == 2
    restore_snapshot(snap, moved)
    assert checkpoint.read_card(moved / "best").epoch == 2
