"""The registry fault matrix (issue 13): for each fault, what ``cddm registry verify``
says (non-zero, naming the version) and what the service does (refuses that version
alone, logs it with its path, lists it in /v1/models and the metrics, serves the rest)."""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from cddm.cli import main
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.store.registry import Registry
from service.main import build_plane
from tests.service.conftest import settings_for


def _registry(tmp: Path, tiny_model: TrajectoryModel) -> Registry:
    reg = Registry(tmp / "reg")
    for steps in (4, 2):
        reg.publish("ped", f"r0{steps}-student-k{steps}", tiny_model, Card("student", steps, "cpd"))
    return reg


def _edit_card(version: Path, change: Callable[[dict], None], reseal: bool = False) -> None:
    card = json.loads((version / checkpoint.CARD).read_text())
    change(card)
    (version / checkpoint.CARD).write_text(json.dumps(card))
    if reseal:  # someone who also rewrote the manifest: the card's content is checked too
        checkpoint.write_manifest(version)


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def _outside_link(version: Path, name: str, elsewhere: Path) -> None:
    elsewhere.mkdir(exist_ok=True)
    shutil.copy(version / name, elsewhere / name)  # same bytes: the hashes still match
    (version / name).unlink()
    os.symlink(elsewhere / name, version / name)


def _folder_link(version: Path, elsewhere: Path) -> None:
    shutil.copytree(version, elsewhere / version.name)
    shutil.rmtree(version)
    os.symlink(elsewhere / version.name, version)


FAULTS: dict[str, tuple[Callable[[Path, Path], None], str]] = {
    "edited steps": (lambda v, _: _edit_card(v, lambda c: c.update(steps=4)), "corrupt"),
    "edited dt": (lambda v, _: _edit_card(v, lambda c: c.update(dt=0.5)), "corrupt"),
    "missing steps": (lambda v, _: _edit_card(v, lambda c: c.pop("steps"), True), "invalid"),
    "dt beside the config": (
        lambda v, _: _edit_card(v, lambda c: c.update(dt=0.5), True),
        "invalid",
    ),
    "hidden size mismatch": (
        lambda v, _: _edit_card(
            v,
            lambda c: c["config"]["denoiser"].update(hidden=2 * c["config"]["denoiser"]["hidden"]),
            True,
        ),
        "invalid",
    ),
    "flipped byte": (lambda v, _: _flip(v / checkpoint.WEIGHTS), "corrupt"),
    "truncated weights": (
        lambda v, _: (v / checkpoint.WEIGHTS).write_bytes(
            (v / checkpoint.WEIGHTS).read_bytes()[:100]
        ),
        "corrupt",
    ),
    "deleted card": (lambda v, _: (v / checkpoint.CARD).unlink(), "incomplete"),
    "deleted manifest": (lambda v, _: (v / checkpoint.MANIFEST).unlink(), "unsealed"),
    "weights linked outside": (
        lambda v, out: _outside_link(v, checkpoint.WEIGHTS, out),
        "unsafe",
    ),
    "version folder linked outside": (lambda v, out: _folder_link(v, out), "unsafe"),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_each_fault_is_caught_and_refused_alone(
    fault: str, tmp_path: Path, tiny_model: TrajectoryModel, capsys, caplog
) -> None:
    reg = _registry(tmp_path, tiny_model)
    damage, kind = FAULTS[fault]
    bad = reg.root / "ped" / "r02-student-k2"
    damage(bad, tmp_path / "elsewhere")
    # verify: non-zero, naming the version and the kind of fault
    assert main(["registry", "verify", "--root", str(reg.root)]) == 1
    out = capsys.readouterr().out
    assert f"ped/r02-student-k2: {kind}" in out, out
    assert "r04-student-k4" not in out
    # the service: the healthy version serves, the bad one is refused and reported
    plane = build_plane(settings_for(reg.root))
    with caplog.at_level(logging.ERROR, logger="cddm.service"):
        plane.store.load_all(warmup=False)
    assert plane.ready
    summary = plane.store.get("ped").summary
    assert summary.servable == {4: "r04-student-k4"}
    refused = plane.store.refused["ped"]
    assert "r02-student-k2" in refused, refused
    assert any("r02-student-k2" in r.getMessage() for r in caplog.records)
    plane.publish_model_info()
    metric = plane.metrics.refused_versions.labels("ped", "r02-student-k2")._value.get()
    assert metric == 1


def test_a_model_with_every_version_refused_fails_alone(tmp_path: Path, tiny_model) -> None:
    reg = _registry(tmp_path, tiny_model)
    reg.publish("car", "r01-student-k2", tiny_model, Card("student", 2, "cpd"))
    for v in reg.versions("ped"):
        _flip(reg.root / "ped" / v / checkpoint.WEIGHTS)
    plane = build_plane(settings_for(reg.root, default_model="car"))
    plane.store.load_all(warmup=False)
    assert plane.ready and "car" in plane.store.models and "ped" not in plane.store.models
    assert plane.store.state("ped").value == "failed"
    assert "refused" in (plane.store.status["ped"].reason or "")


@pytest.mark.parametrize("root", ["missing", "empty", "file"])
def test_no_usable_registry_is_not_ready(root: str, tmp_path: Path, caplog) -> None:
    path = tmp_path / root
    if root == "empty":
        path.mkdir()
    elif root == "file":
        path.write_text("not a registry")
    plane = build_plane(settings_for(path))
    with caplog.at_level(logging.ERROR, logger="cddm.service"):
        plane.store.load_all(warmup=False)
    assert not plane.ready and plane.status == "failed"
    assert any("holds no model" in r.getMessage() for r in caplog.records)


def test_seal_covers_an_old_registry_and_refuses_corrupt_weights(tmp_path, tiny_model) -> None:
    reg = _registry(tmp_path, tiny_model)
    for v in reg.versions("ped"):
        (reg.root / "ped" / v / checkpoint.MANIFEST).unlink()  # published before manifests
    _flip(reg.root / "ped" / "r02-student-k2" / checkpoint.WEIGHTS)
    assert main(["registry", "seal", "--root", str(reg.root)]) == 2
    assert (reg.root / "ped" / "r04-student-k4" / checkpoint.MANIFEST).is_file()
    assert not (reg.root / "ped" / "r02-student-k2" / checkpoint.MANIFEST).exists()
    assert torch.equal(
        reg.load("ped", "r04-student-k4")[0].denoiser.embed.layer.weight,
        tiny_model.denoiser.embed.layer.weight,
    )
