"""The constant-velocity baseline on the nuScenes benchmark: a sanity floor beside the models.

Each official prediction sample's future is its last observed velocity (the last two
history points) held for the 6 future steps; ADE / FDE in metres over the samples of
each split (one deterministic future, so "best of 20" is that one). It has no
parameters, so computing it on test chooses nothing.

    CDDM_NUSCENES_ROOT=... python scripts/cv_baseline.py   # -> results/cv_baseline.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cddm.data import nuscenes
from cddm.data.windows import WindowSet

ROOT = Path(__file__).resolve().parents[1]


def constant_velocity(ws: WindowSet) -> dict[str, float]:
    """ADE and FDE (m) of holding each window's last observed velocity."""
    hist, fut = ws.hist, ws.fut
    if not ws.hist_mask[:, -2:].all():
        raise ValueError("every window needs its last two history points observed")
    step = hist[:, -1] - hist[:, -2]
    ahead = np.arange(1, fut.shape[1] + 1, dtype=np.float32)[None, :, None]
    pred = hist[:, -1][:, None] + step[:, None] * ahead
    err = np.linalg.norm(pred - fut, axis=-1)
    return {"ade": float(err.mean()), "fde": float(err[:, -1].mean()), "windows": len(ws)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--data-root", default=None, help="default $CDDM_NUSCENES_ROOT")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "cv_baseline.json")
    args = ap.parse_args(argv)
    root = nuscenes.resolve_data_root(args.data_root)
    t0 = time.perf_counter()
    out = {
        "nuscenes": {
            split: constant_velocity(nuscenes.load_windows(root, split, samples_only=True))
            for split in ("val", "test")
        }
    }
    out["seconds"] = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
