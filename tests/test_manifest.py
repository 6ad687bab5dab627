"""The results manifest: entries, appending, reading, and `cddm evaluate --manifest`."""

from __future__ import annotations

import fcntl
import json
import threading
from pathlib import Path

import pytest

from cddm.cli import main
from cddm.eval.manifest import (
    ManifestEntry,
    ManifestError,
    append_entries,
    append_entry,
    entry_method,
    read_manifest,
)
from cddm.store import checkpoint
from cddm.store.card import Card


def _entry(**kw: object) -> ManifestEntry:
    base: dict[str, object] = dict(
        run="cpd-exact",
        method="cpd",
        role="student",
        scene="eth",
        split="test",
        steps=4,
        seeds=(0, 1, 2),
        num_samples=20,
        windows_evaluated=364,
        file="eth/distill/a.json",
    )
    base.update(kw)
    return ManifestEntry(**base)  # type: ignore[arg-type]


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "results" / "manifest.jsonl"  # the directory is created
    entries = [_entry(), _entry(steps=2, file="eth/distill/b.json"), _entry(role="teacher")]
    append_entries(path, entries[:2])
    append_entry(path, entries[2])
    assert read_manifest(path) == entries
    line = json.loads(path.read_text().splitlines()[0])
    assert (
        line["seeds"] == [0, 1, 2] and line["steps"] == 4 and line["file"] == "eth/distill/a.json"
    )


def test_a_reader_waits_for_a_writer_midway_through_an_append(tmp_path: Path) -> None:
    """An append that crosses a page is not visible whole at once: readers take a shared
    lock that a writer's exclusive one keeps out, and see all of it once it is done."""
    path = tmp_path / "manifest.jsonl"
    append_entry(path, _entry())
    got: list[list[ManifestEntry]] = []
    with path.open("ab") as writer:
        fcntl.flock(writer.fileno(), fcntl.LOCK_EX)  # a writer's append in progress
        writer.write(json.dumps(_entry(steps=2).to_json())[:40].encode())  # half a line
        writer.flush()
        reader = threading.Thread(target=lambda: got.append(read_manifest(path)))
        reader.start()
        reader.join(0.3)
        assert reader.is_alive() and not got  # it waits, rather than fail on half a line
        writer.write(json.dumps(_entry(steps=2).to_json())[40:].encode() + b"\n")
        writer.flush()
        fcntl.flock(writer.fileno(), fcntl.LOCK_UN)
    reader.join(5)
    assert got == [[_entry(), _entry(steps=2)]]
    # and a writer does the same with another writer's lock
    with path.open("ab") as other:
        fcntl.flock(other.fileno(), fcntl.LOCK_EX)
        appender = threading.Thread(target=append_entry, args=(path, _entry(steps=8)))
        appender.start()
        appender.join(0.3)
        assert appender.is_alive() and len(path.read_text().splitlines()) == 2
    appender.join(5)
    assert [e.steps for e in read_manifest(path)] == [4, 2, 8]


def test_latest_entry_of_a_key_wins(tmp_path: Path) -> None:
    path = tmp_path / "manifest.jsonl"
    append_entry(path, _entry(windows_evaluated=10))
    append_entry(path, _entry(num_samples=5))  # another N: another entry
    append_entry(path, _entry(windows_evaluated=364, file="eth/rerun.json"))  # re-run
    got = read_manifest(path)
    assert [(e.num_samples, e.windows_evaluated, e.file) for e in got] == [
        (20, 364, "eth/rerun.json"),
        (5, 364, "eth/distill/a.json"),
    ]
    lines = len(path.read_text().splitlines())
    append_entry(path, _entry(windows_evaluated=364, file="eth/rerun.json"))  # no change
    assert len(path.read_text().splitlines()) == lines


@pytest.mark.parametrize(
    "bad, why",
    [
        ("{not json", "not a manifest entry"),
        ('{"run": "x"}', "missing"),
        (json.dumps({**_entry().to_json(), "steps": "4"}), "steps"),
        (json.dumps({**_entry().to_json(), "extra": 1}), "unknown extra"),
        (json.dumps({**_entry().to_json(), "file": "/abs/a.json"}), "relative"),
        (json.dumps({**_entry().to_json(), "file": "../a.json"}), "relative"),
    ],
)
def test_a_bad_line_names_file_and_line(tmp_path: Path, bad: str, why: str) -> None:
    path = tmp_path / "manifest.jsonl"
    path.write_text(json.dumps(_entry().to_json()) + "\n\n" + bad + "\n")
    with pytest.raises(ManifestError, match=why) as info:
        read_manifest(path)
    assert f"{path}:3:" in str(info.value)
    with pytest.raises(ManifestError, match=f"{path}:3:"):
        append_entry(path, _entry(steps=8))  # refuses to add to a broken manifest


def test_method_is_the_ablation_when_there_is_one() -> None:
    assert entry_method("cpd", "no-init") == "no-init"
    assert entry_method("cpd", "none") == "cpd"
    assert entry_method("pretrain", None) == "pretrain"


def _evaluate(ckpt: Path, root: Path, results: Path, *extra: str) -> int:
    return main(
        [
            "evaluate",
            "--scene",
            "eth",
            "--data-root",
            str(root),
            "--checkpoint",
            str(ckpt),
            "--seeds",
            "0",
            "--num-samples",
            "2",
            "--max-windows",
            "8",
            *extra,
        ]
    )


def test_evaluate_records_k_from_the_card_not_the_path(
    tmp_path: Path, tiny_model, synthetic_root: Path
) -> None:
    ckpt = tmp_path / "runs" / "cpd-exact" / "round01-k8" / "student"  # the name says 8
    card = Card(role="student", steps=4, method="cpd", round=1, ablation="none")
    checkpoint.save_checkpoint(ckpt, tiny_model, card)
    results = tmp_path / "results"
    manifest = results / "manifest.jsonl"
    out = results / "eth" / "distill" / "round01-k8.json"
    common = ("--manifest", str(manifest), "--run", "cpd-exact")
    assert (
        _evaluate(ckpt, synthetic_root, results, "--steps", "card", *common, "--out", str(out)) == 0
    )
    (entry,) = read_manifest(manifest)
    assert entry.steps == 4 and entry.run == "cpd-exact" and entry.method == "cpd"
    assert entry.role == "student" and entry.file == "eth/distill/round01-k8.json"
    assert entry.seeds == (0,) and entry.num_samples == 2 and entry.windows_evaluated == 8
    assert set(json.loads(out.read_text())["results"]) == {"4"}
    # Several K in one call: one entry per K, all naming the file.
    out2 = results / "eth" / "more.json"
    assert (
        _evaluate(ckpt, synthetic_root, results, "--steps", "4,2", *common, "--out", str(out2)) == 0
    )
    got = {(e.steps, e.file) for e in read_manifest(manifest)}
    assert got == {(4, "eth/more.json"), (2, "eth/more.json")}  # K=4 re-run: the latest wins


def test_evaluate_manifest_arguments_are_checked_first(
    tmp_path: Path, tiny_model, synthetic_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = tmp_path / "ck"
    checkpoint.save_checkpoint(ckpt, tiny_model, Card(role="teacher", steps=8, method="pretrain"))
    manifest = tmp_path / "results" / "manifest.jsonl"
    out = tmp_path / "elsewhere" / "r.json"
    m = ("--manifest", str(manifest))
    assert _evaluate(ckpt, synthetic_root, tmp_path, *m, "--out", str(out)) == 2  # no --run
    assert _evaluate(ckpt, synthetic_root, tmp_path, *m, "--run", "pretrain") == 2  # no --out
    assert _evaluate(ckpt, synthetic_root, tmp_path, *m, "--run", "x", "--out", str(out)) == 2
    assert "is not inside" in capsys.readouterr().err
    assert not out.exists() and not manifest.exists()
