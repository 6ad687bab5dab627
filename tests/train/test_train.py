"""Pretraining, resumption, checkpoints and evaluation on the synthetic scene."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from cddm.cli import main
from cddm.data.features import collate
from cddm.eval.evaluate import evaluate_checkpoint
from cddm.eval.paired import load_window_errors, paired_difference, windows_path
from cddm.eval.progress import Progress
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.training import state as run_state
from cddm.training.config import PRESETS
from cddm.training.pretrain import pretrain
from tests.conftest import TINY

DATA = {"dataset": "synthetic"}


def _epochs(run: Path) -> list[dict]:
    lines = (run / "log.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["event"] == "epoch"]


def test_smoke_training_lowers_the_loss(tmp_path: Path, synthetic_windows) -> None:
    train, val = synthetic_windows
    cfg = TINY.override(epochs=6, lr=3e-3)
    info = pretrain(
        cfg,
        role="teacher",
        train_set=train,
        val_set=val,
        out=tmp_path / "t",
        data=DATA,
        progress=False,
    )
    losses = [r["train_loss"] for r in _epochs(tmp_path / "t")]
    assert len(losses) == 6
    assert losses[-1] < 0.8 * losses[0]
    assert (info.best_dir / "weights.safetensors").is_file()
    card = checkpoint.read_card(info.best_dir)
    assert card.role == "teacher" and card.hidden == 8 and card.steps == 8
    assert card.metrics is not None and card.metrics["val_windows"] == min(16, len(val))


@pytest.mark.parametrize("variant", ["plain", "dropout", "mirror"])
def test_resume_reproduces_uninterrupted_run(
    tmp_path: Path, synthetic_windows, variant: str
) -> None:
    train, val = synthetic_windows
    # with dropout on, the global generator's state must be part of the saved state;
    # with mirrored windows, the mirror's generator's
    cfg = (PRESETS["smoke"].teacher if variant == "dropout" else TINY).override(
        epochs=3, mirror=variant == "mirror"
    )
    pretrain(
        cfg,
        role="teacher",
        train_set=train,
        val_set=val,
        out=tmp_path / "a",
        data=DATA,
        progress=False,
    )
    # The same run interrupted after 2 of 3 epochs, then resumed.
    out_c = tmp_path / "c"
    pretrain(
        cfg,
        role="teacher",
        train_set=train,
        val_set=val,
        out=out_c,
        data=DATA,
        progress=False,
        stop_after=2,
    )
    assert json.loads((out_c / "state" / "state.json").read_text())["epoch"] == 2
    pretrain(
        cfg, role="teacher", train_set=train, val_set=val, out=out_c, data=DATA, progress=False
    )
    a = checkpoint.load_tensors(tmp_path / "a" / "state" / "state.safetensors")
    c = checkpoint.load_tensors(out_c / "state" / "state.safetensors")
    for k in a:
        if k.startswith("model."):
            torch.testing.assert_close(a[k], c[k], msg=f"{k} differs after resume")
    assert [r["epoch"] for r in _epochs(out_c)] == [1, 2, 3]
    # a changed configuration does not silently continue the run
    with pytest.raises(ValueError, match="another training configuration"):
        pretrain(
            cfg.override(epochs=4),
            role="teacher",
            train_set=train,
            val_set=val,
            out=out_c,
            data=DATA,
            progress=False,
        )


def test_mirrored_training_draws_other_windows_and_is_part_of_the_run(
    tmp_path: Path, synthetic_windows
) -> None:
    """TrainConfig.mirror reaches the batches (the trained weights differ from the same
    run without it) and a run cannot be resumed with it switched."""
    train, val = synthetic_windows
    kw = {"role": "teacher", "train_set": train, "val_set": val, "data": DATA, "progress": False}
    weights = {}
    for mirror in (False, True):
        out = tmp_path / f"m{int(mirror)}"
        pretrain(TINY.override(epochs=1, mirror=mirror), out=out, **kw)
        weights[mirror] = checkpoint.load_tensors(out / "state" / "state.safetensors")
    keys = [k for k in weights[False] if k.startswith("model.")]
    assert any(not torch.equal(weights[False][k], weights[True][k]) for k in keys)
    with pytest.raises(ValueError, match="another training configuration"):
        pretrain(TINY.override(epochs=1, mirror=True), out=tmp_path / "m0", **kw)


def test_student_shares_the_frozen_teacher_encoder(tmp_path: Path, synthetic_windows) -> None:
    train, val = synthetic_windows
    teacher = pretrain(
        TINY,
        role="teacher",
        train_set=train,
        val_set=val,
        out=tmp_path / "t",
        data=DATA,
        progress=False,
    )
    student = pretrain(
        TINY.override(hidden=4),
        role="student",
        train_set=train,
        val_set=val,
        out=tmp_path / "s",
        data=DATA,
        encoder_from=teacher.best_dir,
        progress=False,
    )
    t_model, t_card = checkpoint.load_checkpoint(teacher.best_dir)
    s_model, s_card = checkpoint.load_checkpoint(student.best_dir)
    for (k, a), (_, b) in zip(
        t_model.encoder.state_dict().items(), s_model.encoder.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), k
    assert s_card.encoder_from == t_card.weights_sha256
    assert s_card.hidden == 4 and s_card.role == "student"
    from cddm.model import fused

    native = fused.encoder_unsupported(t_model.encoder) is None
    assert s_card.precision["frozen_encoder"] == ("native" if native else "torch")
    assert "frozen_encoder" not in t_card.precision  # a teacher's encoder trains
    with pytest.raises(ValueError, match="encoder_from"):
        pretrain(
            TINY,
            role="student",
            train_set=train,
            val_set=val,
            out=tmp_path / "x",
            data=DATA,
            progress=False,
        )


def test_checkpoint_round_trip_is_bit_identical(
    tmp_path: Path, tiny_model, synthetic_windows
) -> None:
    train, _ = synthetic_windows
    batch = collate(train, np.arange(4), rotate=False, generator=None)
    checkpoint.save_checkpoint(
        tmp_path / "ck", tiny_model, Card(role="teacher", steps=8, method="pretrain")
    )
    loaded, card = checkpoint.load_checkpoint(tmp_path / "ck")
    noise = torch.randn(4, 3, 12, 2, generator=torch.Generator().manual_seed(0))
    a = tiny_model.sample(batch, num_samples=3, steps=4, noise=noise)
    b = loaded.sample(batch, num_samples=3, steps=4, noise=noise)
    assert torch.equal(a, b)
    assert card.parameters is not None
    assert card.parameters["denoiser"] == sum(p.numel() for p in tiny_model.denoiser.parameters())
    # A corrupted weights file is refused with a clear error.
    w = tmp_path / "ck" / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[-1] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match="sha256"):
        checkpoint.load_checkpoint(tmp_path / "ck")


def test_evaluate_checkpoint_reports_seeds_and_windows(
    tmp_path: Path, tiny_model, synthetic_root
) -> None:
    checkpoint.save_checkpoint(
        tmp_path / "ck", tiny_model, Card(role="teacher", steps=8, method="pretrain")
    )
    res = evaluate_checkpoint(
        tmp_path / "ck",
        data_root=synthetic_root,
        scene="eth",
        steps=[2, 1],
        seeds=[0, 1, 2],
        num_samples=4,
        max_windows=10,
    )
    assert res["windows_evaluated"] == min(10, res["windows_total"])
    assert set(res["results"]) == {"2", "1"}
    ade = res["results"]["2"]["min_ade"]
    assert len(ade["per_seed"]) == 3 and ade["std"] > 0
    assert ade["mean"] == pytest.approx(sum(ade["per_seed"]) / 3)
    # the standard error over the windows: positive, below the mean error itself
    assert 0 < ade["window_se"] < ade["mean"]
    # More samples can only lower the best-of-N error (same seed, nested draws are not
    # guaranteed, so compare N=1 against N=20 on average).
    r1 = evaluate_checkpoint(
        tmp_path / "ck", data_root=synthetic_root, scene="eth", steps=[2], seeds=[0], num_samples=1
    )
    r20 = evaluate_checkpoint(
        tmp_path / "ck", data_root=synthetic_root, scene="eth", steps=[2], seeds=[0], num_samples=20
    )
    assert r20["results"]["2"]["min_ade"]["mean"] < r1["results"]["2"]["min_ade"]["mean"]


def test_a_stopped_evaluation_resumes_to_the_same_numbers(
    tmp_path: Path, tiny_model, synthetic_root, monkeypatch
) -> None:
    checkpoint.save_checkpoint(
        tmp_path / "ck", tiny_model, Card(role="teacher", steps=8, method="pretrain")
    )
    args = dict(data_root=synthetic_root, scene="eth", steps=[2, 1], seeds=[0, 1], num_samples=3)
    args |= dict(max_windows=14, batch_size=4)  # 4 batches per (K, seed)
    whole = evaluate_checkpoint(tmp_path / "ck", **args)
    assert whole["resumed"] == []
    saves, real_save = [], Progress.save

    def dies_on_the_sixth_save(self, k, seed, part) -> None:
        saves.append((k, seed, part.windows))
        if len(saves) == 6:
            raise KeyboardInterrupt  # the process is killed mid-way through K=2, seed 1
        real_save(self, k, seed, part)

    where = tmp_path / "progress"
    monkeypatch.setattr(Progress, "save", dies_on_the_sixth_save)
    with pytest.raises(KeyboardInterrupt):
        evaluate_checkpoint(tmp_path / "ck", progress_dir=where, **args)
    assert saves[-1] == (2, 1, 8)
    monkeypatch.setattr(Progress, "save", real_save)
    again = evaluate_checkpoint(tmp_path / "ck", progress_dir=where, **args)
    # seed 0 of K=2 was done: nothing of it is sampled again; seed 1 goes on after 1 batch
    resumed = [{"k": 2, "seed": 0, "windows": 14}, {"k": 2, "seed": 1, "windows": 4}]
    assert again["resumed"] == resumed
    for k in ("2", "1"):
        for m in ("min_ade", "min_fde", "joint_fde"):
            assert again["results"][k][m]["per_seed"] == whole["results"][k][m]["per_seed"]
            assert again["results"][k][m]["window_se"] == whole["results"][k][m]["window_se"]
    # progress made under other settings is refused, naming the setting
    with pytest.raises(ValueError, match="num_samples=3"):
        evaluate_checkpoint(tmp_path / "ck", progress_dir=where, **(args | {"num_samples": 5}))
    # through the CLI: the progress lies beside --out until the result is written
    out = tmp_path / "res.json"
    ev = ["evaluate", "--checkpoint", str(tmp_path / "ck"), "--data-root", str(synthetic_root)]
    ev += ["--scene", "eth", "--steps", "2,1", "--seeds", "0", "--num-samples", "3"]
    ev += ["--max-windows", "14", "--out", str(out)]
    monkeypatch.setattr(Progress, "save", dies_on_the_sixth_save)
    saves.clear()
    saves.extend([None] * 4)  # one batch per K: K=2 is saved, the process dies in K=1
    with pytest.raises(KeyboardInterrupt):
        main(ev)
    assert (tmp_path / "res.json.partial").is_dir() and not out.exists()
    monkeypatch.setattr(Progress, "save", real_save)
    assert main(ev) == 0
    assert json.loads(out.read_text())["resumed"] == [{"k": 2, "seed": 0, "windows": 14}]
    assert not (tmp_path / "res.json.partial").exists()
    assert load_window_errors(tmp_path / "res.windows.safetensors").seeds(1) == [0]


def test_paired_differences_of_two_evaluations_on_the_same_windows(
    tmp_path: Path, tiny_model, synthetic_root
) -> None:
    other = copy.deepcopy(tiny_model)
    with torch.no_grad():
        for q in other.denoiser.parameters():
            q.mul_(0.9)
    for name, m in (("a", tiny_model), ("b", other)):
        checkpoint.save_checkpoint(tmp_path / name, m, Card(role="student", steps=2, method="pd"))
    args = dict(data_root=synthetic_root, scene="eth", steps=[2], seeds=[0, 1], num_samples=3)
    res = {}
    for name in ("a", "b"):
        out = tmp_path / f"{name}.json"
        res[name] = evaluate_checkpoint(tmp_path / name, windows_out=windows_path(out), **args)
    a, b = (load_window_errors(tmp_path / f"{n}.windows.safetensors") for n in ("a", "b"))
    assert a.seeds(2) == [0, 1] and len(a.windows) == res["a"]["windows_evaluated"]
    for m in ("min_ade", "min_fde"):
        d = paired_difference(a, 2, b, 2, m)
        means = [res[n]["results"]["2"][m]["mean"] for n in ("a", "b")]
        assert d.difference == pytest.approx(means[0] - means[1], abs=1e-6)
        assert d.se > 0 and d.windows == len(a.windows) and d.seeds == 2
        assert paired_difference(a, 2, a, 2, m).difference == 0
    # only evaluations of the same windows are paired
    evaluate_checkpoint(
        tmp_path / "b", windows_out=tmp_path / "few.windows.safetensors", max_windows=5, **args
    )
    few = load_window_errors(tmp_path / "few.windows.safetensors")
    with pytest.raises(ValueError, match="same windows"):
        paired_difference(a, 2, few, 2, "min_ade")
    with pytest.raises(ValueError, match="no sampling seed"):
        paired_difference(a, 2, b, 4, "min_ade")


def test_cli_reports_a_missing_data_root(tmp_path: Path, capsys) -> None:
    rc = main(
        [
            "train",
            "--scene",
            "eth",
            "--role",
            "teacher",
            "--preset",
            "smoke",
            "--out",
            str(tmp_path / "r"),
            "--data-root",
            str(tmp_path / "nope"),
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "nope" in err and "CDDM_DATA_ROOT" in err


def test_cli_pretrain_and_evaluate_smoke(tmp_path: Path, synthetic_root) -> None:
    out = tmp_path / "run"
    assert (
        main(
            [
                "pretrain",
                "--scene",
                "eth",
                "--preset",
                "smoke",
                "--out",
                str(out),
                "--data-root",
                str(synthetic_root),
                "--no-progress",
            ]
        )
        == 0
    )
    assert (out / "student" / "best" / "card.json").is_file()
    res = tmp_path / "res.json"
    assert (
        main(
            [
                "evaluate",
                "--scene",
                "eth",
                "--checkpoint",
                str(out / "student" / "best"),
                "--data-root",
                str(synthetic_root),
                "--steps",
                "2",
                "--seeds",
                "0,1,2",
                "--num-samples",
                "3",
                "--out",
                str(res),
            ]
        )
        == 0
    )
    assert json.loads(res.read_text())["results"]["2"]["min_fde"]["mean"] > 0


def test_window_subsets_nest(synthetic_windows) -> None:
    from cddm.eval.evaluate import window_subset

    train, _ = synthetic_windows
    small, large = window_subset(train, 16), window_subset(train, 64)
    assert len(small) == 16 and set(small) <= set(large)
    assert len(window_subset(train, None)) == len(train)


def test_resume_from_an_interrupted_state_swap(tmp_path: Path, synthetic_windows) -> None:
    train, val = synthetic_windows
    cfg = TINY.override(epochs=3)
    out = tmp_path / "r"
    pretrain(
        cfg,
        role="teacher",
        train_set=train,
        val_set=val,
        out=out,
        data=DATA,
        progress=False,
        stop_after=2,
    )
    # Killed between the two renames of the next save: only state.old/ is left.
    (out / "state").rename(out / "state.old")
    (out / "state.tmp").mkdir()  # and a half-written temporary directory
    pretrain(cfg, role="teacher", train_set=train, val_set=val, out=out, data=DATA, progress=False)
    assert [r["epoch"] for r in _epochs(out)] == [1, 2, 3]
    assert (out / "state").is_dir() and not (out / "state.old").exists()


def test_early_stopping_ends_the_run_after_patience_epochs_without_improvement(
    tmp_path: Path, synthetic_windows
) -> None:
    train, val = synthetic_windows
    # lr ~ 0: the model never improves after its first epoch's checkpoint
    cfg = TINY.override(epochs=6, lr=1e-12, patience=2)
    out = tmp_path / "es"
    info = pretrain(
        cfg, role="teacher", train_set=train, val_set=val, out=out, data=DATA, progress=False
    )
    epochs = _epochs(out)
    best = max(r["epoch"] for r in epochs if r["best"])
    assert info.stopped_early and info.epochs_run == best + 2 < 6
    assert [r["epoch"] for r in epochs] == list(range(1, best + 3))
    # Resuming a run that stopped early trains nothing more.
    again = pretrain(
        cfg, role="teacher", train_set=train, val_set=val, out=out, data=DATA, progress=False
    )
    assert again.epochs_run == info.epochs_run and len(_epochs(out)) == len(epochs)


def test_val_every_scores_every_nth_epoch_and_the_last(tmp_path: Path, synthetic_windows) -> None:
    train, val = synthetic_windows
    cfg = TINY.override(epochs=5, lr=3e-3, val_every=2)
    out = tmp_path / "v"
    info = pretrain(
        cfg, role="teacher", train_set=train, val_set=val, out=out, data=DATA, progress=False
    )
    epochs = _epochs(out)
    assert [r["validated"] for r in epochs] == [False, True, False, True, True]
    for r in epochs:  # an epoch without a score has no val fields and is never the best
        assert ("val_min_ade" in r) == r["validated"]
        assert r["validated"] or not r["best"]
    assert info.best_epoch in (2, 4, 5)
    card = checkpoint.read_card(info.best_dir)
    assert card.epoch == info.best_epoch and card.train_config["val_every"] == 2


def test_patience_is_checked_only_after_a_scored_epoch(tmp_path: Path, synthetic_windows) -> None:
    train, val = synthetic_windows
    # lr ~ 0: nothing (beyond rounding) improves after the first score, at epoch 2;
    # patience 3 runs out at best + 3, which has no score, so the run stops at the next
    # scored epoch, best + 4
    cfg = TINY.override(epochs=9, lr=1e-12, patience=3, val_every=2)
    out = tmp_path / "p"
    info = pretrain(
        cfg, role="teacher", train_set=train, val_set=val, out=out, data=DATA, progress=False
    )
    best = max(r["epoch"] for r in _epochs(out) if r["best"])
    assert best in (2, 4) and info.best_epoch == best
    assert info.stopped_early and info.epochs_run == best + 4


def test_a_resumed_run_may_change_only_when_it_scores_and_stops(
    tmp_path: Path, synthetic_windows
) -> None:
    train, val = synthetic_windows
    cfg = TINY.override(epochs=4)
    kw = {"role": "teacher", "train_set": train, "val_set": val, "data": DATA, "progress": False}
    pretrain(cfg, out=tmp_path / "a", **kw)
    out = tmp_path / "c"
    pretrain(cfg, out=out, stop_after=2, **kw)
    # a state written before the setting existed: its train_config has no val_every
    state_json = out / "state" / "state.json"
    meta = json.loads(state_json.read_text())
    del meta["train_config"]["val_every"]
    state_json.write_text(json.dumps(meta))
    pretrain(cfg.override(val_every=2), out=out, **kw)
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    changed = [r for r in rows if r["event"] == "config_changed"]
    assert changed == [{"event": "config_changed", "epoch": 2, "from_to": {"val_every": [1, 2]}}]
    assert [r["validated"] for r in _epochs(out)] == [True, True, False, True]
    saved = json.loads(state_json.read_text())["train_config"]
    assert saved["val_every"] == 2
    # scoring val less often does not move the training: the same weights as run a
    a = checkpoint.load_tensors(tmp_path / "a" / "state" / "state.safetensors")
    c = checkpoint.load_tensors(out / "state" / "state.safetensors")
    for k in a:
        if k.startswith("model."):
            torch.testing.assert_close(a[k], c[k], msg=f"{k} differs")
    # any other change is still refused
    with pytest.raises(ValueError, match="another training configuration"):
        pretrain(cfg.override(val_every=2, lr=2e-3), out=out, **kw)


def test_an_early_stop_is_lifted_by_a_patience_that_would_not_have_stopped_it(
    tmp_path: Path, synthetic_windows
) -> None:
    """A run stopped early goes on from its saved state under a patience that would not
    have stopped it (to the weights of a run that never stopped), stays stopped under
    the same one, and, without its training state, is refused by name."""
    train, val = synthetic_windows
    kw = {"role": "teacher", "train_set": train, "val_set": val, "data": DATA, "progress": False}
    # lr ~ 0: nothing improves after the first scores, so patience 2 stops it early
    stopping = TINY.override(epochs=8, lr=1e-12, patience=2)
    free = dataclasses.replace(stopping, patience=None)
    pretrain(free, out=tmp_path / "a", **kw)
    out = tmp_path / "c"
    first = pretrain(stopping, out=out, **kw)
    assert first.stopped_early and first.epochs_run < 8
    assert (out / "finished.json").is_file()
    assert pretrain(stopping, out=out, **kw) == first  # the same patience: still stopped
    gone = tmp_path / "gone"
    shutil.copytree(out, gone)
    shutil.rmtree(gone / "state")
    with pytest.raises(ValueError, match="it would go on, but its training state is gone"):
        pretrain(free, out=gone, **kw)
    # a lower patience could have stopped it before it did: refused, with state or without
    for where in (out, gone):
        with pytest.raises(ValueError, match=r"a lower patience \(1\)"):
            pretrain(stopping.override(patience=1), out=where, **kw)
    # the lift is saved before any epoch trains: a call killed then leaves a state that
    # no longer says it stopped, and no record that says it finished
    pretrain(free, out=out, stop_after=first.epochs_run, **kw)
    assert "stopped_early" not in json.loads((out / "state" / "state.json").read_text())
    assert not (out / "finished.json").exists()
    info = pretrain(free, out=out, **kw)
    assert not info.stopped_early and info.epochs_run == 8
    assert [r["epoch"] for r in _epochs(out)] == list(range(1, 9))
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    lifted = [r for r in rows if r["event"] == "early_stop_lifted"]
    assert lifted == [{"event": "early_stop_lifted", "epoch": first.epochs_run, "patience": None}]
    changed = [r for r in rows if r["event"] == "config_changed"]
    assert changed[0]["from_to"] == {"patience": [2, None]}
    assert "stopped_early" not in json.loads((out / "finished.json").read_text())
    a = checkpoint.load_tensors(tmp_path / "a" / "state" / "state.safetensors")
    c = checkpoint.load_tensors(out / "state" / "state.safetensors")
    for k in a:
        if k.startswith("model."):
            torch.testing.assert_close(a[k], c[k], msg=f"{k} differs")


def test_a_patience_running_out_at_the_last_epoch_is_no_early_stop(
    tmp_path: Path, synthetic_windows
) -> None:
    """The schedule ended it, not the patience: a longer patience later finds it done
    (with or without its state), not a stopped run to go on with or to refuse."""
    train, val = synthetic_windows
    kw = {"role": "teacher", "train_set": train, "val_set": val, "data": DATA, "progress": False}
    # lr ~ 0: epoch 2 does not improve on epoch 1, and patience 1 runs out at epoch 2
    cfg = TINY.override(epochs=2, lr=1e-12, patience=1)
    out = tmp_path / "end"
    info = pretrain(cfg, out=out, **kw)
    assert info.best_epoch == 1 and info.epochs_run == 2 and not info.stopped_early
    longer = dataclasses.replace(cfg, patience=None)
    again = pretrain(longer, out=out, **kw)
    assert again == info and (info.epochs_trained, again.epochs_trained) == (2, 0)
    # the call that trained nothing leaves the record of the one that did
    assert json.loads((out / "finished.json").read_text())["train_config"]["patience"] == 1
    shutil.rmtree(out / "state")
    assert pretrain(longer, out=out, **kw) == info
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert not [r for r in rows if r["event"] in ("early_stop", "early_stop_lifted")]


def test_a_finished_run_is_known_without_its_training_state(
    tmp_path: Path, synthetic_windows
) -> None:
    train, val = synthetic_windows
    cfg = TINY.override(epochs=3)
    kw = {"role": "teacher", "train_set": train, "val_set": val, "data": DATA, "progress": False}
    out = tmp_path / "f"
    pretrain(cfg, out=out, stop_after=2, **kw)
    assert not (out / "finished.json").exists()  # interrupted: not finished
    info = pretrain(cfg, out=out, **kw)
    record = json.loads((out / "finished.json").read_text())
    assert record["epoch"] == 3 and record["train_config"] == cfg.to_dict()
    # the state (four models' worth) is not carried between machines; the record is
    shutil.rmtree(out / "state")
    again = pretrain(cfg, out=out, **kw)
    assert again == info and len(_epochs(out)) == 3
    with pytest.raises(ValueError, match="another training configuration"):
        pretrain(cfg.override(lr=2e-3), out=out, **kw)
    shutil.rmtree(out / "best")
    with pytest.raises(ValueError, match="best/ checkpoint is missing"):
        pretrain(cfg, out=out, **kw)


def test_a_second_run_into_the_same_directory_is_refused(tmp_path: Path, synthetic_windows) -> None:
    train, val = synthetic_windows
    out = tmp_path / "busy"
    busy = rf"in use by another run \(pid {os.getpid()}\)"
    with run_state.exclusive(out), pytest.raises(RuntimeError, match=busy):
        pretrain(
            TINY, role="teacher", train_set=train, val_set=val, out=out, data=DATA, progress=False
        )
    assert not (out / "state").exists()
    # the lock goes with its holder
    pretrain(TINY, role="teacher", train_set=train, val_set=val, out=out, data=DATA, progress=False)
    assert (out / "state").is_dir()


def test_bf16_training_runs_and_is_logged(tmp_path: Path, synthetic_windows) -> None:
    from cddm.model import dropout

    train, val = synthetic_windows
    cfg = TINY.override(epochs=1, precision="bf16")
    info = pretrain(
        cfg,
        role="teacher",
        train_set=train,
        val_set=val,
        out=tmp_path / "b",
        data=DATA,
        progress=False,
    )
    (rec,) = _epochs(tmp_path / "b")
    assert rec["precision"] == "bf16" and np.isfinite(rec["train_loss"])
    # weights, EMA and checkpoints stay fp32; the card says what ran
    model, card = checkpoint.load_checkpoint(info.best_dir)
    native = "native" if dropout.available() else "torch"  # bf16 draws the native masks too
    want = {"train": "bf16", "val": "fp32", "compile": "eager", "dropout": native}
    assert card.precision == {
        **want,
        "attention_dropout": native,
        "trunk": "torch",  # bf16: torch's layers
        "epochs": {"bf16": 1},
    }
    assert {p.dtype for p in model.parameters()} == {torch.float32}


def test_the_card_and_log_say_which_dropout_masks_and_trunk_trained(
    tmp_path: Path, synthetic_windows
) -> None:
    from cddm.model import dropout, trunk

    train, val = synthetic_windows
    cfg = TINY.override(epochs=1)
    assert 2 * cfg.hidden <= trunk.MAX_WIDTH  # the tiny model is a trunk the native one runs
    want = "native" if dropout.available() else "torch"
    want_trunk = "native" if trunk.available() else "torch"
    info = pretrain(
        cfg, role="teacher", train_set=train, val_set=val, out=tmp_path / "n", data=DATA,
        progress=False,
    )  # fmt: skip
    (rec,) = _epochs(tmp_path / "n")
    _, card = checkpoint.load_checkpoint(info.best_dir)
    assert rec["dropout"] == want and card.precision["dropout"] == want
    assert rec["trunk"] == want_trunk and card.precision["trunk"] == want_trunk
    with dropout.use("torch"), trunk.use("torch"):
        info = pretrain(
            cfg, role="teacher", train_set=train, val_set=val, out=tmp_path / "t", data=DATA,
            progress=False,
        )  # fmt: skip
    (rec,) = _epochs(tmp_path / "t")
    _, card = checkpoint.load_checkpoint(info.best_dir)
    assert card.precision["dropout"] == "torch"
    assert rec["trunk"] == "torch" and card.precision["trunk"] == "torch"


def test_a_student_on_the_native_frozen_context_trains_as_on_torchs(
    tmp_path: Path, synthetic_windows, monkeypatch: pytest.MonkeyPatch
) -> None:
    from cddm.model import fused

    if fused.available() is False:
        pytest.skip("cddm.model._fused not built")
    train, val = synthetic_windows
    teacher = pretrain(
        TINY, role="teacher", train_set=train, val_set=val, out=tmp_path / "t", data=DATA,
        progress=False,
    )  # fmt: skip

    def student(out: str) -> list[dict]:
        pretrain(
            TINY.override(hidden=4, epochs=2), role="student", train_set=train, val_set=val,
            out=tmp_path / out, data=DATA, encoder_from=teacher.best_dir, progress=False,
        )  # fmt: skip
        return _epochs(tmp_path / out)

    native = student("native")
    monkeypatch.setattr(fused, "frozen_context", lambda *a: None)
    torch_ctx = student("torch")
    _, card = checkpoint.load_checkpoint(tmp_path / "torch" / "best")
    assert card.precision["frozen_encoder"] == "torch"
    for a, b in zip(native, torch_ctx, strict=True):  # f agrees to ~1e-6: the same run
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-4)
        assert a["val_min_ade"] == pytest.approx(b["val_min_ade"], rel=1e-4)


def test_a_resumed_run_may_change_precision_and_counts_its_epochs_in_each(
    tmp_path: Path, synthetic_windows
) -> None:
    train, val = synthetic_windows
    cfg = TINY.override(epochs=4)
    kw = {"role": "teacher", "train_set": train, "val_set": val, "data": DATA, "progress": False}
    out = tmp_path / "mixed"
    pretrain(cfg, out=out, stop_after=2, **kw)
    # a state of before the count: its epochs are counted by their log lines (here the
    # second says bf16, as a gpu run's "auto" did), an epoch without one at the state's own
    state_json = out / "state" / "state.json"
    meta = json.loads(state_json.read_text())
    del meta["epochs_by_precision"]
    state_json.write_text(json.dumps(meta))
    log = out / "log.jsonl"
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    for r in rows:
        if r["event"] == "epoch" and r["epoch"] == 2:
            r["precision"] = "bf16"
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    from cddm.training.pretrain import _logged_precisions

    assert _logged_precisions(out, 2, {"precision": "fp32"}) == {"fp32": 1, "bf16": 1}
    assert _logged_precisions(out, 3, {"precision": "auto"}) == {"fp32": 2, "bf16": 1}
    for r in rows:
        if r["event"] == "epoch" and r["epoch"] == 2:
            r["precision"] = "fp32"
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    info = pretrain(cfg.override(precision="bf16"), out=out, **kw)
    assert info.epochs_run == 4
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    changed = [r for r in rows if r["event"] == "config_changed"]
    assert changed == [
        {"event": "config_changed", "epoch": 2, "from_to": {"precision": ["fp32", "bf16"]}}
    ]
    assert [r["precision"] for r in _epochs(out)] == ["fp32", "fp32", "bf16", "bf16"]
    saved = json.loads(state_json.read_text())
    assert saved["epochs_by_precision"] == {"fp32": 2, "bf16": 2}
    assert saved["train_config"]["precision"] == "bf16"
    card = checkpoint.read_card(info.best_dir)  # counted up to the best epoch
    by = card.precision["epochs"]
    assert sum(by.values()) == info.best_epoch and by["fp32"] == min(2, info.best_epoch)


class _Killed(Exception):
    """Stands for a kill at one instant of an epoch's end."""


@pytest.mark.parametrize("where", ["before_state", "before_swap"])
def test_a_kill_at_an_epochs_end_leaves_a_best_that_goes_with_the_state(
    tmp_path: Path, synthetic_windows, monkeypatch, where: str
) -> None:
    """A new best is staged while the epoch is scored and becomes best/ only once the
    state naming it is saved: killed before that save, best/ is still the state's best
    (the staged one is dropped and its epoch trained again); killed after it but before
    the swap, the resumed run swaps it in. best/ is whole at every instant."""
    from cddm.training import pretrain as pretrain_mod

    train, val = synthetic_windows
    cfg = TINY.override(epochs=3, lr=3e-3)
    out = tmp_path / "k"
    kw = dict(role="teacher", train_set=train, val_set=val, out=out, data=DATA, progress=False)
    target = (pretrain_mod, "_save") if where == "before_state" else (run_state, "promote_best")
    real = getattr(*target)
    calls = {"n": 0}

    def kill_at_the_third(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise _Killed
        return real(*args, **kwargs)

    monkeypatch.setattr(*target, kill_at_the_third)
    with pytest.raises(_Killed):
        pretrain(cfg, **kw)  # type: ignore[arg-type]
    monkeypatch.undo()
    assert _epochs(out)[-1]["epoch"] == 3 and _epochs(out)[-1]["best"]  # epoch 3 staged
    assert checkpoint.read_card(out / "best.staged").epoch == 3
    assert checkpoint.read_card(out / "best").epoch == 2  # not yet swapped in
    state = json.loads((out / "state" / "state.json").read_text())
    assert state["epoch"] == (2 if where == "before_state" else 3)
    named = run_state.best_for(out, state["best_epoch"])
    assert named == out / ("best" if where == "before_state" else "best.staged")

    info = pretrain(cfg, **kw)  # type: ignore[arg-type]
    assert not (out / "best.staged").exists() and not (out / "best.old").exists()
    card = checkpoint.read_card(out / "best")
    assert card.epoch == info.best_epoch == 3
    checkpoint.load_checkpoint(out / "best")  # whole: its manifest's hashes hold
    epochs = [r["epoch"] for r in _epochs(out)]
    # killed before its state: epoch 3 is trained again; after: it is not
    assert epochs == ([1, 2, 3, 3] if where == "before_state" else [1, 2, 3])
    assert (out / "finished.json").is_file()
