"""Vehicles end to end on a synthetic nuScenes split: train a teacher and a student
with the CLI, distil one round, evaluate the official samples, and the model's data
side (dt 0.5 s, 8 + 6 steps, the vehicle standardisation and radius) in its card."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cddm.cli import main
from cddm.data import nuscenes
from cddm.store import checkpoint
from cddm.training.data import load_training_data
from tests.nuscenes_synthetic import write_root


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_root(tmp_path_factory.mktemp("nuscenes"))


def test_training_data_fixes_the_models_data_side(root: Path) -> None:
    data = load_training_data(root, "train", "nuscenes")
    assert data.train.obs_len == 8 and data.train.pred_len == 6
    assert data.val.hist_mask.all()  # the selection samples: all 8 observed
    md = data.model_data
    assert md["dt"] == 0.5 and md["history"] == 8 and md["horizon"] == 6
    assert md["neighbour_radius"] == nuscenes.NEIGHBOUR_RADIUS
    std = md["standardisation"]
    # vehicles at 5-12 m/s: a velocity scale of that order (not the pedestrians' 2),
    # measured on train; the target is the deviation from constant velocity, smaller
    assert md["frame"] == "heading" and md["cv_residual"] is True
    assert 3.0 < std.vel_scale_m_s < 12.0
    assert 0.0 < std.future_vel_scale_m_s < std.vel_scale_m_s
    plain = nuscenes.standardisation_from(data.train, cv_residual=False)
    assert 3.0 < plain.future_vel_scale_m_s < 12.0
    assert data.info["standardisation"] == std.to_dict()
    both = load_training_data(root, "trainval", "nuscenes")
    assert len(both.train) > len(data.train) and both.info["train_split"] == "train+val"


def test_cli_trains_distils_and_evaluates_vehicles(root: Path, tmp_path: Path) -> None:
    common = ["--dataset", "nuscenes", "--data-root", str(root), "--no-progress"]
    run = tmp_path / "run"
    assert main(["pretrain", "--preset", "smoke", "--out", str(run), *common]) == 0
    student, card = checkpoint.load_checkpoint(run / "student" / "best")
    cfg = student.config
    assert (cfg.dt, cfg.history, cfg.horizon, cfg.neighbour_radius) == (0.5, 8, 6, 40.0)
    assert cfg.standardisation.vel_scale_m_s > 3.0
    assert cfg.frame == "heading" and cfg.cv_residual
    assert card.data["dataset"] == "nuscenes" and card.data["scene"] == "train"
    assert main(
        [
            "distill",
            "--teacher", str(run / "teacher" / "best"),
            "--student", str(run / "student" / "best"),
            "--preset", "smoke",
            "--final-steps", "4",
            "--out", str(tmp_path / "cpd"),
            *common,
        ]
    ) == 0  # fmt: skip
    res_path = tmp_path / "res.json"
    assert main(
        [
            "evaluate",
            "--checkpoint", str(run / "student" / "best"),
            "--data-root", str(root),
            "--split", "test",
            "--steps", "2",
            "--seeds", "0",
            "--num-samples", "5",
            "--out", str(res_path),
        ]
    ) == 0  # fmt: skip
    res = json.loads(res_path.read_text())
    test = nuscenes.load_windows(root, "test", samples_only=True)
    assert res["dataset"] == "nuscenes" and res["windows_total"] == len(test) > 0
    assert 0 < res["results"]["2"]["min_ade"]["mean"] < res["results"]["2"]["min_fde"]["mean"]
    # the model samples the vehicle horizon in metres
    batch_model = student.eval()
    with torch.no_grad():
        from cddm.data.features import collate
        from cddm.model.trajectory import feature_args

        batch = collate(test, [0, 1], rotate=False, generator=None, **feature_args(cfg))
        out = batch_model.sample(batch, num_samples=4, steps=2)
    assert out.shape == (2, 4, 6, 2)


def test_a_student_must_share_its_teachers_data(root: Path, tmp_path: Path, synthetic_root) -> None:
    run = tmp_path / "ped"
    args = ["--preset", "smoke", "--no-progress", "--epochs", "1"]
    assert main(["train", "--role", "teacher", "--scene", "eth", "--data-root",
                 str(synthetic_root), "--out", str(run), *args]) == 0  # fmt: skip
    rc = main(
        [
            "train", "--role", "student", "--dataset", "nuscenes", "--data-root", str(root),
            "--encoder-from", str(run / "best"), "--out", str(tmp_path / "s"), *args,
        ]
    )  # fmt: skip
    assert rc == 2  # the pedestrian teacher's data side is not the vehicles'
    rc = main(
        [
            "distill", "--teacher", str(run / "best"), "--dataset", "nuscenes",
            "--data-root", str(root), "--preset", "smoke", "--out", str(tmp_path / "d"),
        ]
    )  # fmt: skip
    assert rc == 2  # nor distilled on them


def test_the_vehicle_driver_runs_every_stage_and_chooses_on_its_own_val(
    root: Path, tmp_path: Path
) -> None:
    """scripts/run_nuscenes_full.sh on the smoke preset: pretrain, PD, its own val sweep,
    then test with the configuration its val chose, registry-benchmark/nuscenes, and the
    served `vehicle` model rebuilt from train + val with that configuration."""
    import os
    import subprocess
    import sys

    from cddm.eval.manifest import read_manifest
    from cddm.store.registry import Registry

    runs, results, reg = tmp_path / "runs", tmp_path / "results", tmp_path / "bench"
    env = {
        **os.environ,
        "PRESET": "smoke",
        "RUNS": str(runs),
        "RESULTS": str(results),
        "WINDOWS": "8",
        "TEACHER_WINDOWS": "4",
        "REGISTRY": str(reg),
        "GOLDEN_DIR": str(tmp_path / "golden"),
        "SHIP_DEST": str(tmp_path / "shipped"),
        "GOLDEN": str(tmp_path / "golden" / "vehicle.json"),
        "CDDM_NUSCENES_ROOT": str(root),
        "CDDM": str(Path(sys.executable).parent / "cddm"),
        "PY": sys.executable,
    }
    env.pop("CDDM_DATA_ROOT", None)  # the vehicles need no pedestrian data
    repo = Path(__file__).resolve().parents[2]
    for stage in ("all", "test"):  # the second run finds its evaluations done
        res = subprocess.run(
            ["bash", "scripts/run_nuscenes_full.sh"],
            cwd=repo,
            env={**env, "STAGE": stage},
            capture_output=True,
            text=True,
        )
        assert res.returncode == 0, res.stdout + res.stderr
    entries = read_manifest(results / "manifest.jsonl")
    assert {e.scene for e in entries} == {"nuscenes"}
    lams = ("0", "0.25", "0.5", "0.75")
    val = sorted((e.run, e.steps) for e in entries if e.split == "val")
    assert val == sorted(
        (f"sweep-{t}-lam{lam}", k) for t in ("exact", "paper") for lam in lams for k in (4, 2)
    )
    target, lam = (results / "nuscenes" / "choice.txt").read_text().split()
    assert target in ("exact", "paper") and lam in lams
    test = sorted((e.run, e.steps) for e in entries if e.split == "test")
    assert test == sorted(
        [
            *(("baseline", 128), ("ddim", 4), ("ddim", 2)),
            *(("pd", 4), ("pd", 2), ("cddm", 4), ("cddm", 2)),
        ]
    )
    registry = Registry(reg)
    assert registry.models() == ["nuscenes"] and set(registry.servable("nuscenes")) == {4, 2}
    assert all(
        registry.card("nuscenes", v).lam == float(lam) for v in registry.versions("nuscenes")
    )
    shipped = Registry(tmp_path / "shipped")
    # the pretrained student (round 0) and every CPD round's, as for pedestrians
    assert shipped.models() == ["vehicle"] and set(shipped.servable("vehicle")) == {8, 4, 2}
    for v in shipped.versions("vehicle"):
        card = shipped.card("vehicle", v)
        assert card.role == "student" and card.method in ("pretrain", "cpd")
        assert card.method == "pretrain" or card.lam == float(lam)
        assert card.data["scene"] == "trainval" and card.data["train_split"] == "train+val"
    assert (results / "nuscenes-trainval" / "choice.txt").read_text().split() == [target, lam]
    assert json.loads((tmp_path / "golden" / "vehicle.json").read_text())
    # ddim-steps: DDIM at the PD chain's other K; here the chain's K (4, 2) are the test
    # stage's own, so nothing is sampled until one of those is missing
    test_dir = results / "nuscenes" / "test"

    def ddim_steps() -> None:
        res = subprocess.run(
            ["bash", "scripts/run_nuscenes_full.sh"],
            cwd=repo,
            env={**env, "STAGE": "ddim-steps"},
            capture_output=True,
            text=True,
        )
        assert res.returncode == 0, res.stdout + res.stderr

    ddim_steps()
    assert not list(test_dir.glob("ddim-k*.json"))
    ddim = json.loads((test_dir / "ddim.json").read_text())
    del ddim["results"]["2"]
    (test_dir / "ddim.json").write_text(json.dumps(ddim))
    ddim_steps()
    assert sorted(p.name for p in test_dir.glob("ddim-k*.json")) == ["ddim-k2.json"]
    again = json.loads((test_dir / "ddim-k2.json").read_text())
    assert again["checkpoint"]["role"] == "student" and list(again["results"]) == ["2"]
