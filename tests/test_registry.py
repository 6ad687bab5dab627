"""Registry: publish, list, servable steps, verify, corrupt-hash refusal, crash safety."""

from __future__ import annotations

from pathlib import Path

import pytest

from cddm.cli import main
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.store.registry import Registry, RegistryError


def _publish(reg: Registry, model, version: str, role: str, steps: int) -> Path:
    return reg.publish("ped", version, model, Card(role=role, steps=steps, method="cpd", round=0))


def test_publish_list_and_servable(tmp_path: Path, tiny_model) -> None:
    reg = Registry(tmp_path / "reg")
    assert reg.models() == []
    _publish(reg, tiny_model, "r1-student-k4", "student", 4)
    _publish(reg, tiny_model, "r2-student-k2", "student", 2)
    _publish(reg, tiny_model, "r2-teacher-k2", "teacher", 2)
    assert reg.models() == ["ped"]
    assert reg.versions("ped") == ["r1-student-k4", "r2-student-k2", "r2-teacher-k2"]
    assert reg.servable("ped") == {4: "r1-student-k4", 2: "r2-student-k2"}
    card = reg.card("ped", "r1-student-k4")
    assert card.dt == pytest.approx(0.4) and card.horizon == 12 and card.history == 8
    assert card.standardisation is not None and card.standardisation["vel_scale_m_s"] == 2.0
    assert card.flops is not None
    assert card.flops["denoiser_step"] > 0 and card.flops["encoder"] > 0
    model, _ = reg.load("ped", "r2-student-k2")
    assert sum(p.numel() for p in model.parameters()) == sum(
        p.numel() for p in tiny_model.parameters()
    )
    with pytest.raises(RegistryError, match="already exists"):
        _publish(reg, tiny_model, "r1-student-k4", "student", 4)
    with pytest.raises(RegistryError, match="unknown version"):
        reg.load("ped", "nope")
    with pytest.raises(RegistryError, match="unknown model"):
        reg.versions("cars")
    with pytest.raises(RegistryError, match="invalid version"):
        _publish(reg, tiny_model, "../escape", "student", 4)
    with pytest.raises(RegistryError, match="not supported"):
        Registry("s3://bucket/reg")


def test_verify_and_corrupt_hash_refusal(tmp_path: Path, tiny_model, capsys) -> None:
    reg = Registry(tmp_path / "reg")
    path = _publish(reg, tiny_model, "v1", "student", 2)
    _publish(reg, tiny_model, "v2", "student", 4)
    assert reg.verify() == []
    assert main(["registry", "verify", "--root", str(reg.root)]) == 0
    w = path / checkpoint.WEIGHTS
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0x01
    w.write_bytes(bytes(data))
    (reg.root / "ped" / "v2" / checkpoint.CARD).unlink()
    problems = {p.version: p.message for p in reg.verify()}
    assert problems["v1"].startswith("corrupt") and problems["v2"].startswith("incomplete")
    with pytest.raises(RegistryError, match="sha256"):
        reg.load("ped", "v1")
    assert main(["registry", "verify", "--root", str(reg.root)]) == 1
    assert "corrupt" in capsys.readouterr().out


def test_crash_midway_leaves_no_half_version(tmp_path: Path, tiny_model, monkeypatch) -> None:
    reg = Registry(tmp_path / "reg")
    real = checkpoint.save_checkpoint

    def crash(directory: Path, *args, **kwargs):
        real(directory, *args, **kwargs)
        (directory / checkpoint.CARD).write_text("{trunc")
        raise KeyboardInterrupt("power cut")

    monkeypatch.setattr(checkpoint, "save_checkpoint", crash)
    with pytest.raises(KeyboardInterrupt):
        _publish(reg, tiny_model, "v1", "student", 2)
    assert reg.versions("ped") == []
    assert not any((reg.root / "ped").iterdir())  # the temporary directory was removed
    # A hard kill (no cleanup) leaves a hidden temp dir: ignored by listing, reported by verify.
    (reg.root / "ped" / ".tmp-v1-deadbeef").mkdir()
    assert reg.versions("ped") == []
    assert [p.message.split()[0] for p in reg.verify()] == ["leftover"]


def test_export_copies_byte_for_byte(tmp_path: Path, tiny_model, capsys) -> None:
    reg = Registry(tmp_path / "a")
    src = _publish(reg, tiny_model, "v1", "student", 2)
    out = reg.export("ped", "v1", tmp_path / "b")
    assert (out / checkpoint.WEIGHTS).read_bytes() == (src / checkpoint.WEIGHTS).read_bytes()
    assert main(["registry", "list", "--root", str(tmp_path / "b")]) == 0
    assert "v1" in capsys.readouterr().out


def test_publish_checkpoints_from_a_run(tmp_path: Path, tiny_model, capsys) -> None:
    """``cddm registry publish``: a run's round checkpoints become versions named by
    their cards; publishing again skips them; other weights under a taken name fail."""
    cks = []
    for n, k in ((1, 4), (2, 2)):
        ck = tmp_path / "run" / f"round0{n}-k{k}" / "student"
        checkpoint.save_checkpoint(
            ck, tiny_model, Card(role="student", steps=k, method="cpd", round=n)
        )
        cks.append(str(ck))
    root = str(tmp_path / "reg")
    args = ["registry", "publish", "--root", root, "--model", "eth", "--checkpoint", *cks]
    assert main(args) == 0
    reg = Registry(root)
    assert reg.versions("eth") == ["r01-student-k4", "r02-student-k2"]
    assert reg.servable("eth") == {4: "r01-student-k4", 2: "r02-student-k2"}
    assert main(args) == 0 and "already there" in capsys.readouterr().out
    assert main(["registry", "verify", "--root", root]) == 0
    other = tmp_path / "other" / "student"
    changed = TrajectoryModel(tiny_model.config)  # fresh weights, the same card name
    checkpoint.save_checkpoint(other, changed, Card(role="student", steps=2, method="cpd", round=2))
    cmd = ["registry", "publish", "--root", root, "--model", "eth", "--checkpoint", str(other)]
    assert main(cmd) == 2
    assert main(["registry", "publish", "--root", root, "--model", "eth"]) == 2
