"""scripts/cv_baseline.py: holding the last velocity is exact on straight constant-speed
tracks and not on turning ones; the script writes both splits of a nuScenes root."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from cddm.data import nuscenes
from tests.nuscenes_synthetic import write_root
from tests.scripts import load_script


def test_constant_velocity_is_exact_only_on_straight_tracks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cv = load_script("cv_baseline", monkeypatch)
    root = write_root(tmp_path / "ns")
    ws = nuscenes.load_windows(root, "val", samples_only=True)
    step = ws.hist[:, -1] - ws.hist[:, -2]
    ahead = np.arange(1, ws.fut.shape[1] + 1, dtype=np.float32)[None, :, None]
    straight = dataclasses.replace(ws, fut=ws.hist[:, -1][:, None] + step[:, None] * ahead)
    exact = cv.constant_velocity(straight)
    assert exact["ade"] < 1e-4 and exact["fde"] < 1e-4 and exact["windows"] == len(ws)
    real = cv.constant_velocity(ws)  # some synthetic vehicles turn
    assert real["fde"] > real["ade"] > 0.01
    out = tmp_path / "cv.json"
    assert cv.main(["--data-root", str(root), "--out", str(out)]) == 0
    got = json.loads(out.read_text())["nuscenes"]
    assert set(got) == {"val", "test"} and got["val"]["ade"] == real["ade"]
