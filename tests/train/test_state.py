"""Which best checkpoint goes with a run's state, whatever instant a kill left behind."""

from __future__ import annotations

from pathlib import Path

from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.training import state as run_state


def _best(model, where: Path, epoch: int) -> None:
    card = Card(role="teacher", steps=8, method="pretrain", epoch=epoch)
    checkpoint.save_checkpoint(where, model, card)


def _epoch(where: Path | None) -> int | None:
    return None if where is None else checkpoint.read_card(where).epoch


def test_the_best_the_state_names_wins_and_a_whole_one_is_never_dropped(
    tmp_path: Path, tiny_model
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    # nothing yet
    assert run_state.best_for(out, 3) is None
    # the state names epoch 4 (best_epoch 3): staged, not swapped in yet
    _best(tiny_model, out / "best", 3)
    _best(tiny_model, out / "best.staged", 4)
    assert _epoch(run_state.best_for(out, 3)) == 4
    # the state does not name it (killed before its save): best/ stays
    assert run_state.best_for(out, 2) == out / "best"
    # mid-swap: best/ moved aside, the staged one not yet in
    (out / "best").rename(out / "best.old")
    assert run_state.best_for(out, 3) == out / "best.staged"
    assert run_state.best_for(out, 2) == out / "best.old"
    run_state.settle_best(out, 3)
    assert _epoch(out / "best") == 4
    assert sorted(p.name for p in out.iterdir()) == ["best"]
    # a half-written staged checkpoint (no manifest yet) is never taken, and is dropped
    (out / "best.staged").mkdir()
    (out / "best.staged" / "card.json").write_text("{}")
    assert run_state.best_for(out, 4) == out / "best"
    run_state.settle_best(out, 4)
    assert sorted(p.name for p in out.iterdir()) == ["best"]
    # no card names the state's epoch (a run killed before the staging existed, its
    # best/ ahead of its state): best/ is kept, and a lone staged one is not dropped
    assert run_state.best_for(out, 1) == out / "best"
    (out / "best").rename(out / "best.staged")
    run_state.settle_best(out, 1)
    assert _epoch(out / "best") == 4 and not (out / "best.staged").exists()


def test_a_best_moved_aside_that_the_state_names_is_moved_back(tmp_path: Path, tiny_model) -> None:
    out = tmp_path / "run"
    out.mkdir()
    _best(tiny_model, out / "best", 5)  # not the state's
    _best(tiny_model, out / "best.old", 4)  # the state's (best_epoch 3)
    assert run_state.best_for(out, 3) == out / "best.old"
    run_state.settle_best(out, 3)
    assert _epoch(out / "best") == 4 and sorted(p.name for p in out.iterdir()) == ["best"]
    checkpoint.load_checkpoint(out / "best")  # whole
