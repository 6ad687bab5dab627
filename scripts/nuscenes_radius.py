"""The neighbour radius for vehicles (issue 14), chosen on nuScenes val.

For every official prediction sample of val in the paper's setting (8 observed,
6 future steps), and each candidate radius, this counts

- the neighbours the encoder would see at t0 (mean, 95th percentile, max: its cost
  grows with them), and
- the recall of the vehicles that matter: of the other vehicles present at t0 that
  come within ``--close`` metres (default 10) of the ego at one of its 6 future
  steps, the fraction that the radius puts in the ego's neighbour set at t0.

The chosen radius is the smallest candidate whose recall is at least ``--recall``
(default 0.95). The choice reads val only; the benchmark's window counts of every
split are recorded beside it (counts choose nothing). Writes
``results/nuscenes_radius.json`` for ``python -m tools.report``.

Usage: python scripts/nuscenes_radius.py [--data-root DIR] [--out results/nuscenes_radius.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cddm.data import nuscenes as ns
from cddm.eval.machine import describe

CANDIDATES = (10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0, 80.0)


def close_pairs(scene: ns.SceneLog, close: float) -> tuple[list[tuple[int, int]], list[set[int]]]:
    """The benchmark's samples of ``scene`` as (t0, track), and for each the tracks that
    come within ``close`` m of it at one of its future steps (both present then)."""
    ws = ns.build_scene_windows([scene], samples_only=True, radius=0.0)
    by_step: dict[int, dict[int, np.ndarray]] = {}
    for f, tr, xy in zip(scene.frames.tolist(), scene.track_ids.tolist(), scene.xy, strict=True):
        by_step.setdefault(f, {})[tr] = xy
    samples = list(zip(ws.t0.tolist(), ws.ped_id.tolist(), strict=True))
    near: list[set[int]] = []
    for t0, ego in samples:
        got: set[int] = set()
        for f in range(t0 + 1, t0 + ns.PRED_LEN + 1):
            at = by_step.get(f, {})
            for tr, xy in at.items():
                if tr != ego and np.hypot(*(xy - at[ego])) <= close:
                    got.add(tr)
        near.append(got)
    return samples, near


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data-root")
    ap.add_argument("--close", type=float, default=10.0)
    ap.add_argument("--recall", type=float, default=0.95)
    ap.add_argument("--out", default=str(ROOT / "results" / "nuscenes_radius.json"))
    args = ap.parse_args()
    t_start = time.time()
    scenes = ns.load_split(ns.resolve_data_root(args.data_root), "val")
    per_scene = [(s, *close_pairs(s, args.close)) for s in scenes]
    rows = []
    for radius in CANDIDATES:
        counts: list[int] = []
        hit = total = 0
        for scene, samples, near in per_scene:
            ws = ns.build_scene_windows([scene], samples_only=True, radius=radius)
            assert list(zip(ws.t0.tolist(), ws.ped_id.tolist(), strict=True)) == samples
            counts += ws.nbr_counts.tolist()
            # the neighbours' track ids: present at t0 within the radius
            at_t0 = {}
            for f, tr, xy in zip(
                scene.frames.tolist(), scene.track_ids.tolist(), scene.xy, strict=True
            ):
                at_t0.setdefault(f, {})[tr] = xy
            for (t0, ego), want in zip(samples, near, strict=True):
                here = at_t0[t0]
                seen = {
                    tr for tr, xy in here.items()
                    if tr != ego and np.hypot(*(xy - here[ego])) <= radius
                }  # fmt: skip
                reachable = {tr for tr in want if tr in here}  # present at t0
                hit += len(reachable & seen)
                total += len(reachable)
        c = np.asarray(counts)
        rows.append(
            {
                "radius_m": radius,
                "neighbours_mean": float(c.mean()),
                "neighbours_p95": float(np.percentile(c, 95)),
                "neighbours_max": int(c.max()),
                "close_vehicles": total,
                "recall": hit / total if total else 1.0,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    chosen = next((r["radius_m"] for r in rows if r["recall"] >= args.recall), None)
    counts = {
        split: len(
            ns.build_scene_windows(
                ns.load_split(ns.resolve_data_root(args.data_root), split), samples_only=True
            )
        )
        for split in ns.SPLITS
    }
    out = {
        "split": "val",
        "benchmark_windows": counts,
        "samples": sum(len(s) for _, s, _ in per_scene),
        "close_m": args.close,
        "recall_goal": args.recall,
        "rows": rows,
        "chosen_radius_m": chosen,
        "configured_radius_m": ns.NEIGHBOUR_RADIUS,
        "wall_s": time.time() - t_start,
        "machine": describe(),
    }
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"chosen {chosen} m (configured {ns.NEIGHBOUR_RADIUS} m); wrote {args.out}")


if __name__ == "__main__":
    main()
