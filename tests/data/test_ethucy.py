"""Tests for the raw ETH-UCY reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cddm.data.ethucy import (
    DATA_ROOT_ENV,
    DataError,
    load_split,
    read_recording,
    resolve_data_root,
)


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_parses_and_sorts(tmp_path: Path) -> None:
    f = _write(
        tmp_path / "rec.txt",
        "20\t2.0\t1.5\t-2.0\n10\t2.0\t1.0\t-2.0\n\n10.0 1.0  0.0 0.5\n",
    )
    rec = read_recording(f)
    assert rec.name == "rec"
    assert rec.frames.dtype == np.int64 and rec.ped_ids.dtype == np.int64
    assert rec.xy.dtype == np.float64
    np.testing.assert_array_equal(rec.frames, [1, 1, 2])
    np.testing.assert_array_equal(rec.ped_ids, [1, 2, 2])
    np.testing.assert_allclose(rec.xy, [[0.0, 0.5], [1.0, -2.0], [1.5, -2.0]])


@pytest.mark.parametrize(
    ("line", "fragment"),
    [
        ("30\t1\t2.0", "expected 4 numeric columns, got 3"),
        ("30\t1\tabc\t2.0", "non-numeric"),
        ("30\t1\tnan\t2.0", "non-finite"),
        ("35\t1\t1.0\t2.0", "not a multiple of 10"),
        ("30\t1.5\t1.0\t2.0", "not an integer"),
    ],
)
def test_malformed_line_names_file_and_line(tmp_path: Path, line: str, fragment: str) -> None:
    f = _write(tmp_path / "bad.txt", f"10\t1\t0.0\t0.0\n20\t1\t0.1\t0.0\n{line}\n")
    with pytest.raises(DataError) as info:
        read_recording(f)
    msg = str(info.value)
    assert "bad.txt:3:" in msg
    assert fragment in msg


def test_duplicate_row(tmp_path: Path) -> None:
    f = _write(tmp_path / "dup.txt", "10\t1\t0\t0\n20\t1\t0\t0\n10\t1\t5\t5\n")
    with pytest.raises(DataError, match=r"dup\.txt:3: duplicate row .* line 1"):
        read_recording(f)


def test_missing_scene_dir_lists_what_exists(tmp_path: Path) -> None:
    (tmp_path / "hotel" / "test").mkdir(parents=True)
    with pytest.raises(DataError) as info:
        load_split(tmp_path, "eth", "test")
    msg = str(info.value)
    assert "hotel" in msg and DATA_ROOT_ENV in msg and "--data-root" in msg


def test_unknown_scene_and_empty_split(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="valid scenes are eth, hotel"):
        load_split(tmp_path, "nowhere", "test")
    with pytest.raises(DataError, match="valid splits"):
        load_split(tmp_path, "eth", "dev")
    (tmp_path / "eth" / "val").mkdir(parents=True)
    with pytest.raises(DataError, match=r"no \.txt files"):
        load_split(tmp_path, "eth", "val")


def test_load_split_sorted_by_name(tmp_path: Path) -> None:
    for name in ("b", "a"):
        _write(tmp_path / "zara1" / "train" / f"{name}.txt", "10\t1\t0\t0\n")
    _write(tmp_path / "zara1" / "train" / "notes.md", "ignored")
    assert [r.name for r in load_split(tmp_path, "zara1", "train")] == ["a", "b"]


def test_resolve_data_root(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(DATA_ROOT_ENV, "from/env")
    assert resolve_data_root("cli/root") == Path("cli/root")
    assert resolve_data_root(None) == Path("from/env")
    monkeypatch.delenv(DATA_ROOT_ENV)
    assert resolve_data_root(None) == Path("data/eth_ucy")
