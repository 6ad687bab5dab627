"""The shipped-registry rebuild (scripts/ship_full_registry.sh) end to end on the smoke
preset and five synthetic scenes: CPD on the `all` models with the val-chosen
configuration, built and verified in a staging registry, then swapped in for the
shipped model, whose every version is a sealed student of the new chain."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cddm.cli import main
from cddm.data.ethucy import SCENES
from cddm.store.registry import Registry
from tests.conftest import write_synthetic_root

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def five_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("eth_ucy5")
    for scene in SCENES:
        write_synthetic_root(root, scene)
    return root


def test_ship_rebuilds_the_pedestrian_model_from_the_chosen_chain(
    tmp_path: Path, five_scenes: Path
) -> None:
    runs, dest = tmp_path / "runs", tmp_path / "registry"
    common = ["--preset", "smoke", "--data-root", str(five_scenes), "--no-progress"]
    assert main(["pretrain", "--scene", "all", *common, "--out", str(runs / "all")]) == 0
    env = {
        **os.environ,
        "PRESET": "smoke",
        "RUNS": str(runs),
        "RESULTS": str(tmp_path / "results"),
        "DEST": str(dest),
        "GOLDEN": str(tmp_path / "answers.json"),
        "CDDM_DATA_ROOT": str(five_scenes),
        "CDDM": str(Path(sys.executable).parent / "cddm"),
        "PY": sys.executable,
    }

    def ship(**extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["bash", "scripts/ship_full_registry.sh"],
            cwd=ROOT,
            env={**env, **extra},
            capture_output=True,
            text=True,
        )

    refused = ship()  # no val sweep yet: the stated rule refuses, nothing is shipped
    assert refused.returncode != 0 and "configurations" in refused.stderr
    assert not dest.exists()
    first = ship(CHOICE="exact 0.5")
    assert first.returncode == 0, first.stdout + first.stderr
    reg = Registry(dest)
    assert reg.models() == ["pedestrian"] and set(reg.servable("pedestrian")) >= {8, 4, 2}
    old = {v: reg.card("pedestrian", v).weights_sha256 for v in reg.versions("pedestrian")}
    second = ship(CHOICE="paper 0.25")  # a new choice: a new chain replaces the model
    assert second.returncode == 0, second.stdout + second.stderr
    reg = Registry(dest)
    cards = {v: reg.card("pedestrian", v) for v in reg.versions("pedestrian")}
    assert {c.role for c in cards.values()} == {"student"}
    rounds = {v: c for v, c in cards.items() if c.round}  # round 0: the pretrained student
    assert {c.lam for c in rounds.values()} == {0.25} and {c.steps for c in rounds.values()} == {
        4,
        2,
    }
    assert all(c.weights_sha256 != old[v] for v, c in rounds.items())
    assert sorted(p.name for p in dest.iterdir()) == ["pedestrian"]  # no staging left behind
    assert (tmp_path / "results" / "all" / "choice.txt").read_text().split() == ["paper", "0.25"]
    # the new model's seeded answers, recorded for the pinned-answer test
    answers = json.loads((tmp_path / "answers.json").read_text())
    assert {a["version"] for a in answers.values()} == {
        v for v, c in rounds.items() if c.steps in (4, 2)
    }
