"""The one-off migration of the old result names into the manifest."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cddm.eval.manifest import read_manifest
from tools import migrate_manifest as mm

ROOT = Path(__file__).resolve().parents[2]


def _res(scene: str, ks: list[int], *, split="test", n=20, role="student", trained=None) -> str:
    return json.dumps(
        {
            "checkpoint": {"role": role, "train_steps": trained if trained else 128},
            "scene": scene,
            "split": split,
            "num_samples": n,
            "seeds": [0, 1, 2],
            "windows_evaluated": 9,
            "results": {str(k): {} for k in ks},
        }
    )


def _tree(cpu: Path) -> None:
    d = cpu / "eth" / "distill"
    d.mkdir(parents=True)
    (cpu / "eth" / "teacher.json").write_text(_res("eth", [128, 2], role="teacher"))
    (cpu / "eth" / "student_card.json").write_text("{}")
    (d / "cpd-exact-teacher-k4.json").write_text(_res("eth", [4], role="teacher", trained=4))
    (d / "val-pd-exact-it480-student-k2.json").write_text(_res("eth", [2], split="val", trained=2))
    (d / "bestof-n5-k4.json").write_text(_res("eth", [4], n=5, trained=4))
    (d / "abl-no-init-student-k4.json").write_text(_res("eth", [4], trained=4))
    (d / "val-ddim-student.json").write_text(_res("eth", [128, 4], split="val"))
    (d / "cpd-exact-train.json").write_text("{}")


def test_old_names_become_entries(tmp_path: Path) -> None:
    cpu = tmp_path / "cpu"
    _tree(cpu)
    assert mm.main(["--results", str(cpu)]) == 0
    got = {
        (e.run, e.method, e.role, e.split, e.steps, e.num_samples, e.file)
        for e in read_manifest(cpu / "manifest.jsonl")
    }
    assert got == {
        ("pretrain", "pretrain", "teacher", "test", 128, 20, "eth/teacher.json"),
        ("pretrain", "pretrain", "teacher", "test", 2, 20, "eth/teacher.json"),
        ("cpd-exact", "cpd", "teacher", "test", 4, 20, "eth/distill/cpd-exact-teacher-k4.json"),
        (
            "pd-exact-it480",
            "pd",
            "student",
            "val",
            2,
            20,
            "eth/distill/val-pd-exact-it480-student-k2.json",
        ),
        ("cpd-exact", "cpd", "student", "test", 4, 5, "eth/distill/bestof-n5-k4.json"),
        (
            "abl-no-init",
            "no-init",
            "student",
            "test",
            4,
            20,
            "eth/distill/abl-no-init-student-k4.json",
        ),
        ("ddim", "pretrain", "student", "val", 128, 20, "eth/distill/val-ddim-student.json"),
        ("ddim", "pretrain", "student", "val", 4, 20, "eth/distill/val-ddim-student.json"),
    }
    assert mm.main(["--results", str(cpu)]) == 2  # never overwrites
    assert mm.main(["--results", str(cpu), "--check"]) == 0


def test_names_that_disagree_with_the_file_or_unknown_files_stop_it(tmp_path: Path) -> None:
    cpu = tmp_path / "cpu"
    _tree(cpu)
    bad = cpu / "eth" / "distill" / "cpd-exact-student-k8.json"
    bad.write_text(_res("eth", [8], trained=4))  # the checkpoint was a K=4 one
    with pytest.raises(mm.MigrationError, match="trained for 4 steps, not 8"):
        mm.migrate(cpu)
    bad.unlink()
    (cpu / "eth" / "mystery.json").write_text("{}")
    with pytest.raises(mm.MigrationError, match="neither an old evaluation result"):
        mm.migrate(cpu)
    assert mm.main(["--results", str(cpu)]) == 2
    assert not (cpu / "manifest.jsonl").exists()


def test_the_repository_manifest_covers_every_result() -> None:
    assert mm.main(["--results", str(ROOT / "results" / "cpu"), "--check"]) == 0
