"""`cddm train --hidden`: a student of another denoiser width than the preset's (the
paper's Table IV), on the smoke preset and the synthetic scene."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cddm.cli import main
from cddm.store.checkpoint import load_checkpoint
from cddm.training.config import PRESETS


def test_a_student_of_another_width_shares_the_teachers_encoder(
    tmp_path: Path, synthetic_root: Path
) -> None:
    common = ["--scene", "eth", "--preset", "smoke", "--data-root", str(synthetic_root)]
    common.append("--no-progress")
    teacher = tmp_path / "teacher"
    assert main(["train", *common, "--role", "teacher", "--out", str(teacher)]) == 0
    wide = PRESETS["smoke"].student.hidden * 3
    out = tmp_path / f"student-h{wide}"
    args = ["train", *common, "--role", "student", "--hidden", str(wide)]
    assert main([*args, "--encoder-from", str(teacher / "best"), "--out", str(out)]) == 0
    model, card = load_checkpoint(out / "best")
    assert card.hidden == wide and card.role == "student"
    assert model.config.denoiser.hidden == wide
    assert json.loads((out / "finished.json").read_text())["train_config"]["hidden"] == wide
    big, _ = load_checkpoint(teacher / "best")
    mine, its = model.encoder.state_dict(), big.encoder.state_dict()
    assert mine.keys() == its.keys()
    assert all(mine[k].equal(its[k]) for k in mine)  # the encoder is the teacher's, frozen


@pytest.mark.parametrize("value", ["0", "-4", "wide"])
def test_hidden_must_be_a_positive_integer(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["train", "--role", "student", "--out", "x", "--hidden", value])
    assert info.value.code == 2
    assert "--hidden" in capsys.readouterr().err


def test_a_call_that_trains_nothing_keeps_the_machine_record_of_the_one_that_did(
    tmp_path: Path, synthetic_root: Path
) -> None:
    # a queue re-runs a scene's script after a restart: the finished teacher is skipped,
    # and its summary must still say what it trained under, not what the skip ran under
    args = ["train", "--scene", "eth", "--preset", "smoke", "--data-root", str(synthetic_root)]
    args += ["--no-progress", "--role", "teacher", "--out", str(tmp_path / "t")]
    assert main(args) == 0
    path = tmp_path / "t" / "summary.json"
    first = json.loads(path.read_text())
    assert first["threads"] == torch.get_num_threads()
    assert first["machine"]["cores"] >= 1 and first["machine"]["cpu"]  # the machine it ran on
    other = {**first["machine"], "cpu": "another machine"}
    path.write_text(json.dumps({**first, "threads": 64, "load_avg_1m": 63.5, "machine": other}))
    assert main(args) == 0
    again = json.loads(path.read_text())
    assert (again["threads"], again["load_avg_1m"]) == (64, 63.5)
    assert again["machine"]["cpu"] == "another machine"
    # a summary from before the machine was recorded does not get this one's
    del again["machine"]
    path.write_text(json.dumps(again))
    assert main(args) == 0
    assert "machine" not in json.loads(path.read_text())
    assert {k: again[k] for k in ("best_epoch", "epochs_run", "seconds")} == {
        k: first[k] for k in ("best_epoch", "epochs_run", "seconds")
    }
