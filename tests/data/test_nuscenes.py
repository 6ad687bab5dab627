"""The nuScenes reader (AgentFormer label format) on files written here, and the
benchmark's window counts on the real labels (marked ``nuscenes``)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cddm.data import nuscenes as ns
from cddm.data.ethucy import DataError


def _row(frame: int, track: int, x: float, y: float, *, kind: str = "Car", flag: int = 0) -> str:
    cols = [f"{frame:.1f}", f"{track:.1f}", kind] + ["-1.0"] * 7
    cols += ["2.0", "1.5", "4.5", f"{x:.3f}", "1.0", f"{y:.3f}", "0.25", f"{flag:.1f}"]
    return " ".join(cols)


def write_scene(path: Path, tracks: dict[int, tuple[int, int, float, float]], flags=()) -> Path:
    """Vehicles driving straight: track -> (first frame, frames, x0, vx per step); rows
    in frame order as the published files are; (frame, track) pairs in ``flags`` flagged."""
    rows = []
    for track, (start, length, x0, vx) in tracks.items():
        for k in range(length):
            f = start + k
            rows.append(
                (f, track, _row(f, track, x0 + vx * k, 10.0 * track, flag=int((f, track) in flags)))
            )
    path.write_text("".join(r + "\n" for _, _, r in sorted(rows)))
    return path


def test_reads_columns_sorted_with_types_and_flags(tmp_path: Path) -> None:
    path = tmp_path / "scene-0001.txt"
    text = "\n".join(
        [
            _row(1, 2, 5.0, 6.0, kind="Truck", flag=1),
            _row(0, 2, 4.0, 6.0, kind="Truck"),
            "",
            _row(0, 1, 1.0, 2.0, kind="Bus"),
        ]
    )
    path.write_text(text + "\n")
    scene = ns.read_scene(path)
    assert scene.name == "scene-0001" and len(scene) == 3
    assert scene.frames.tolist() == [0, 0, 1] and scene.track_ids.tolist() == [1, 2, 2]
    assert scene.xy.tolist() == [[1.0, 2.0], [4.0, 6.0], [5.0, 6.0]]  # columns 13 and 15
    assert [ns.TYPES[k] for k in scene.kind] == ["Bus", "Truck", "Truck"]
    assert scene.sample.tolist() == [False, False, True]
    assert np.allclose(scene.yaw, 0.25)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("1.0 2.0 Car", "expected 18 columns, got 3"),
        (_row(0, 1, 1.0, 2.0, kind="Bicycle"), "column 2 (type, numbered from 0) is 'Bicycle'"),
        (_row(0, 1, 1.0, 2.0).replace("1.000 1.0 2.000", "abc 1.0 2.000"), "not a number"),
        (_row(0, 1, 1.0, 2.0).replace("1.000 1.0 2.000", "nan 1.0 2.000"), "non-finite"),
        ("0.5" + _row(0, 1, 1.0, 2.0)[3:], "frame index 0.5"),
        (_row(0, 1, 1.0, 2.0)[:-3] + "0.5", "prediction-sample flag, numbered from 0) is 0.5"),
    ],
)
def test_malformed_rows_name_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "scene-0002.txt"
    path.write_text(_row(0, 7, 0.0, 0.0) + "\n" + line + "\n")
    with pytest.raises(DataError, match=rf"scene-0002\.txt:2: .*{re.escape(message)}"):
        ns.read_scene(path)


def test_duplicate_frame_and_track_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "scene-0003.txt"
    path.write_text(
        _row(3, 1, 0.0, 0.0) + "\n" + _row(4, 1, 1.0, 0.0) + "\n" + _row(3, 1, 2.0, 0.0) + "\n"
    )
    with pytest.raises(
        DataError, match=r"scene-0003\.txt:3: duplicate row for frame 3 track 1 .*line 1"
    ):
        ns.read_scene(path)


def test_benchmark_windows_are_the_flagged_samples_with_8_plus_6_frames(tmp_path: Path) -> None:
    # track 1: frames 0..19 (20 frames); track 2 beside it at 10 m; track 3 at 30 m
    flags = {(7, 1), (13, 1), (14, 1), (6, 1), (10, 2), (10, 3)}
    path = write_scene(
        tmp_path / "scene-0004.txt",
        {1: (0, 20, 0.0, 5.0), 2: (2, 16, 0.0, 5.0), 3: (4, 12, 0.0, 5.0)},
        flags,
    )
    scene = ns.read_scene(path)
    ws = ns.build_scene_windows([scene], samples_only=True)
    # (6, 1): only 7 observed; (14, 1): only 5 future; (10, 3): frames 4..15, 7 observed.
    # Kept: (7, 1), (13, 1), (10, 2) - sorted by (t0, track).
    assert list(zip(ws.t0.tolist(), ws.ped_id.tolist(), strict=True)) == [(7, 1), (10, 2), (13, 1)]
    assert ws.obs_len == ns.OBS_LEN == 8 and ws.pred_len == ns.PRED_LEN == 6
    assert ws.hist.shape == (3, 8, 2) and ws.fut.shape == (3, 6, 2) and ws.hist_mask.all()
    assert np.allclose(ws.hist[0, -1], [35.0, 10.0]) and np.allclose(ws.fut[0, 0], [40.0, 10.0])
    # the tracks run 10 m apart sideways and 10 m apart along x (they start 2 frames
    # apart at 5 m per frame): neighbours 14.1 m away, the outer track 28.3 m from
    # track 1, within the 40 m vehicle radius
    assert ws.nbr_counts.tolist() == [2, 2, 2]
    near = ns.build_scene_windows([scene], samples_only=True, radius=15.0)
    assert near.nbr_counts.tolist() == [1, 2, 1]
    # training windows: every vehicle with a complete future and >= 2 observed steps
    every = ns.build_scene_windows([scene], samples_only=False, full_only=False)
    # track 1: t0 in 1..13, track 2: 3..11, track 3: 5..9 -> 13 + 9 + 5
    assert len(every) == 27 and set(every.ped_id.tolist()) == {1, 2, 3}


def test_split_layout_and_data_root_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ns.DATA_ROOT_ENV, raising=False)
    with pytest.raises(DataError, match="CDDM_NUSCENES_ROOT"):
        ns.resolve_data_root(None)
    monkeypatch.setenv(ns.DATA_ROOT_ENV, str(tmp_path))
    assert ns.resolve_data_root(None) == tmp_path
    assert ns.resolve_data_root("elsewhere") == Path("elsewhere")
    with pytest.raises(DataError, match="unknown split 'dev'"):
        ns.load_split(tmp_path, "dev")
    with pytest.raises(DataError, match="missing split directory"):
        ns.load_split(tmp_path, "test")
    (tmp_path / "test").mkdir()
    with pytest.raises(DataError, match=r"no \.txt scene files"):
        ns.load_split(tmp_path, "test")
    write_scene(tmp_path / "test" / "scene-0009.txt", {5: (0, 14, 0.0, 1.0)}, {(7, 5)})
    write_scene(tmp_path / "test" / "scene-0008.txt", {5: (0, 14, 0.0, 1.0)}, {(7, 5)})
    scenes = ns.load_split(tmp_path, "test")
    assert [s.name for s in scenes] == ["scene-0008", "scene-0009"]
    assert len(ns.load_windows(tmp_path, "test", samples_only=True)) == 2


@pytest.mark.nuscenes
def test_real_benchmark_counts(nuscenes_root: Path) -> None:
    """The paper's setting on the prediction split: SOURCE.md's counts of usable samples."""
    want = {"train": (475, 32186, 19299), "val": (185, 8560, 4936), "test": (138, 9041, 5466)}
    for split, (n_scenes, n_samples, n_windows) in want.items():
        scenes = ns.load_split(nuscenes_root, split)
        assert len(scenes) == n_scenes
        assert sum(int(s.sample.sum()) for s in scenes) == n_samples
        ws = ns.build_scene_windows(scenes, samples_only=True)
        assert len(ws) == n_windows, split
        assert ws.hist_mask.all() and np.isfinite(ws.fut).all()
    # what training reads: every vehicle with a complete future and MIN_OBS observed steps
    from cddm.training.data import MIN_OBS

    train = ns.load_split(nuscenes_root, "train")
    every = ns.build_scene_windows(train, samples_only=False, full_only=False, min_obs=MIN_OBS)
    assert len(every) == 50_719
