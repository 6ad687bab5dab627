"""What a long evaluation's saved progress guarantees (cddm.eval.progress, cddm evaluate --out):
a kill at any point leaves a state that a rerun completes, and progress that does not
belong to this evaluation is refused before any sampling, naming the file or setting."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from cddm.cli import main
from cddm.eval import evaluate as evaluate_mod
from cddm.eval.evaluate import evaluate_checkpoint
from cddm.eval.progress import Progress, read_tensors, write_tensors
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.store.durable import write_text_atomic

ARGS = dict(scene="eth", steps=[2], seeds=[0], num_samples=3, max_windows=12, batch_size=4)


@pytest.fixture
def ck(tmp_path: Path, tiny_model) -> Path:
    checkpoint.save_checkpoint(
        tmp_path / "ck", tiny_model, Card(role="teacher", steps=8, method="pretrain")
    )
    return tmp_path / "ck"


def _stopped_after_one_batch(ck: Path, where: Path, root: Path, monkeypatch) -> None:
    real = Progress.save

    def dies_after_first(self, k, seed, part) -> None:
        real(self, k, seed, part)
        raise KeyboardInterrupt

    monkeypatch.setattr(Progress, "save", dies_after_first)
    with pytest.raises(KeyboardInterrupt):
        evaluate_checkpoint(ck, data_root=root, progress_dir=where, **ARGS)
    monkeypatch.setattr(Progress, "save", real)


def test_write_tensors_leaves_the_old_file_whole_when_the_write_fails(
    tmp_path: Path, monkeypatch
) -> None:
    path = tmp_path / "p.safetensors"
    write_tensors(path, {"a": torch.arange(3.0)}, {"n": 1})

    class Boom(Exception):
        pass

    written = []

    def dies_mid_write(tensors, filename, metadata=None) -> None:  # as a full disk would
        Path(filename).write_bytes(b"half a file")
        written.append(Path(filename))
        raise Boom

    import cddm.eval.progress as progress

    monkeypatch.setattr(progress, "save_file", dies_mid_write)
    with pytest.raises(Boom):
        write_tensors(path, {"a": torch.arange(4.0)}, {"n": 2})
    assert written and written[0] != path  # it wrote to a temporary name, not over path
    tensors, meta = read_tensors(path)
    assert meta == {"n": 1} and tensors["a"].tolist() == [0.0, 1.0, 2.0]
    assert [p.name for p in tmp_path.iterdir()] == ["p.safetensors"]  # no temporary left


def test_a_damaged_progress_file_is_refused_naming_it(
    tmp_path: Path, ck: Path, synthetic_root: Path, monkeypatch
) -> None:
    where = tmp_path / "progress"
    _stopped_after_one_batch(ck, where, synthetic_root, monkeypatch)
    (f,) = where.glob("*.safetensors")
    f.write_bytes(f.read_bytes()[:100])  # cut short, as by a full disk
    with pytest.raises(ValueError, match=f"{f.name} is damaged"):
        evaluate_checkpoint(ck, data_root=synthetic_root, progress_dir=where, **ARGS)


def test_progress_is_checked_before_the_first_batch(
    tmp_path: Path, ck: Path, synthetic_root: Path, monkeypatch
) -> None:
    where = tmp_path / "progress"
    _stopped_after_one_batch(ck, where, synthetic_root, monkeypatch)
    sampled = []
    real = evaluate_mod.evaluate_windows
    monkeypatch.setattr(
        evaluate_mod,
        "evaluate_windows",
        lambda *a, **kw: sampled.append(kw["steps"]) or real(*a, **kw),
    )
    # K=4 runs first and has no progress; K=2's progress was made with N=3, not 5: the
    # refusal comes before K=4 is sampled, not after
    other = ARGS | {"steps": [4, 2], "num_samples": 5}
    with pytest.raises(ValueError, match="num_samples=3"):
        evaluate_checkpoint(ck, data_root=synthetic_root, progress_dir=where, **other)
    assert sampled == []
    # progress of a (K, seed) this evaluation does not run would be lost: refused
    with pytest.raises(ValueError, match="another step count or seed"):
        evaluate_checkpoint(
            ck, data_root=synthetic_root, progress_dir=where, **(ARGS | {"steps": [4]})
        )
    assert sampled == []


def test_progress_is_refused_for_changed_model_settings_or_window_data(
    tmp_path: Path, ck: Path, synthetic_root: Path, monkeypatch
) -> None:
    where = tmp_path / "progress"
    _stopped_after_one_batch(ck, where, synthetic_root, monkeypatch)
    # the same weights under another card (another data frame, say): other answers
    other_ck = tmp_path / "ck2"
    shutil.copytree(ck, other_ck)
    card = json.loads((other_ck / "card.json").read_text())
    card["data"] = {**card.get("data", {}), "frame": "heading"}
    (other_ck / "card.json").write_text(json.dumps(card))
    checkpoint.write_manifest(other_ck)
    with pytest.raises(ValueError, match="card_sha256"):
        evaluate_checkpoint(other_ck, data_root=synthetic_root, progress_dir=where, **ARGS)
    # the same window indices over other data (a changed recording)
    moved = tmp_path / "moved"
    shutil.copytree(synthetic_root, moved)
    rec = sorted((moved / "eth" / "test").glob("*.txt"))[0]
    lines = rec.read_text().splitlines()
    f, p, x, y = lines[0].split("\t")
    lines[0] = "\t".join([f, p, str(float(x) + 0.5), y])
    rec.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="data_sha256"):
        evaluate_checkpoint(ck, data_root=moved, progress_dir=where, **ARGS)
    # the same settings go on
    res = evaluate_checkpoint(ck, data_root=synthetic_root, progress_dir=where, **ARGS)
    assert res["resumed"] == [{"k": 2, "seed": 0, "windows": 4}]
    # the process that finished it says where it ran, with its thread count
    assert res["machine"]["threads"] == torch.get_num_threads() and res["machine"]["cpu"]


def test_the_fingerprint_holds_the_precision_as_resolved(
    tmp_path: Path, ck: Path, synthetic_root: Path, monkeypatch
) -> None:
    where = tmp_path / "progress"
    monkeypatch.setattr(evaluate_mod, "native_bf16", lambda device="cpu": False)
    _stopped_after_one_batch(ck, where, synthetic_root, monkeypatch)  # fp32, as written
    # "auto" on a machine with no bf16 units is fp32: the same numbers, so it goes on
    res = evaluate_checkpoint(
        ck, data_root=synthetic_root, progress_dir=where, precision="auto", **ARGS
    )
    assert res["resumed"] == [{"k": 2, "seed": 0, "windows": 4}]
    shutil.rmtree(where)
    _stopped_after_one_batch(ck, where, synthetic_root, monkeypatch)
    # "auto" where bf16 is native is bf16: refused
    monkeypatch.setattr(evaluate_mod, "native_bf16", lambda device="cpu": True)
    with pytest.raises(ValueError, match="precision='fp32'"):
        evaluate_checkpoint(
            ck, data_root=synthetic_root, progress_dir=where, precision="auto", **ARGS
        )


def test_cli_writes_manifest_then_result_then_drops_progress(
    tmp_path: Path, ck: Path, synthetic_root: Path, monkeypatch
) -> None:
    out = tmp_path / "res" / "r.json"
    manifest = tmp_path / "res" / "manifest.jsonl"
    ev = ["evaluate", "--checkpoint", str(ck), "--data-root", str(synthetic_root), "--scene", "eth"]
    ev += ["--steps", "2", "--seeds", "0", "--num-samples", "3", "--max-windows", "12"]
    ev += ["--out", str(out), "--manifest", str(manifest), "--run", "t"]
    calls = []
    real = write_text_atomic

    def killed_in_the_write(path: Path, text: str) -> None:
        calls.append(path)
        raise KeyboardInterrupt  # after the manifest, before the result

    import cddm.store.durable as durable

    monkeypatch.setattr(durable, "write_text_atomic", killed_in_the_write)
    with pytest.raises(KeyboardInterrupt):
        main(ev)
    assert calls == [out] and not out.exists()
    assert manifest.is_file() and (out.parent / "r.json.partial").is_dir()  # progress kept
    entries = manifest.read_text().splitlines()
    monkeypatch.setattr(durable, "write_text_atomic", real)
    assert main(ev) == 0
    assert json.loads(out.read_text())["resumed"] == [{"k": 2, "seed": 0, "windows": 12}]
    assert manifest.read_text().splitlines() == entries  # the rerun's equal entries: not again
    assert not (out.parent / "r.json.partial").exists()
    assert not [p for p in out.parent.iterdir() if p.suffix == ".tmp"]
