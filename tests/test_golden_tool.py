"""tools/golden.py records what tests/service/test_golden.py pins: recorded anew from the
shipped registry, the pedestrian model's answers equal the pinned ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tools.golden import main

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "service" / "golden"


def test_recording_the_shipped_registry_reproduces_the_pinned_answers(tmp_path: Path) -> None:
    out = tmp_path / "answers.json"
    assert (
        main(["--registry", str(ROOT / "registry"), "--model", "pedestrian", "--out", str(out)])
        == 0
    )
    got, want = (
        json.loads(out.read_text()),
        json.loads((GOLDEN / "shipped_answers.json").read_text()),
    )
    assert list(got) == list(want) == ["4", "2"]
    for k in want:
        head = ("model", "version", "steps", "num_samples", "dt", "horizon")
        assert {f: got[k][f] for f in head} == {f: want[k][f] for f in head}
        for g, w in zip(got[k]["predictions"], want[k]["predictions"], strict=True):
            assert g["id"] == w["id"]
            np.testing.assert_allclose(g["samples"], w["samples"], rtol=0, atol=1e-4)
