"""Evaluation sampler benchmark: a val check's sampling through the fused native sampler
(``cddm.model.fused.FusedPlan``, what ``cddm.eval.evaluate.eval_sampler`` picks on a
CPU in fp32) against ``TrajectoryModel.sample``, interleaved in one run.

The shapes of the val checks (N = 20 samples): a distillation round's (``DistillConfig``:
256 val windows at the round's K) for the students' widths, H = 16 and 64 (Table IV's
other student), and a teacher's pretraining check (``full`` preset: 128 windows, K = 8)
at H = 256. Weights are random (the time does not depend on them);
each window has five neighbours. Each repeat calls both paths in a rotating order on
the same noise, so a noisy machine moves both alike; the report gives medians, their
ratio, and the largest difference between the two paths' positions.

A benchmark that reports, not a timed test. The load average at the start and end is
recorded: what else ran on the machine (training runs) moves both paths.

Usage: python scripts/bench_eval.py [--threads 1] [--repeats 3] [--out results/bench_eval.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_sampler import NEIGHBOURS, scene  # its windows: five neighbours each

from cddm.eval.machine import describe
from cddm.model import fused
from cddm.model.trajectory import ModelConfig, TrajectoryModel

PATHS = ("torch", "fused")
# (H, K, windows)
CASES = (
    *((16, k, 256) for k in (2, 8, 32)),
    *((64, k, 256) for k in (2, 8)),
    (256, 8, 128),
)


def bench(hidden: int, steps: int, count: int, samples: int, repeats: int) -> dict:
    torch.manual_seed(hidden)
    model = TrajectoryModel(ModelConfig().with_hidden(hidden)).eval()
    batch = scene(count, seed=steps)
    noise = torch.randn(count, samples, model.config.horizon, 2)
    times: dict[str, list[float]] = {p: [] for p in PATHS}
    out: dict[str, torch.Tensor] = {}
    for r in range(repeats):
        for path in PATHS[r % 2 :] + PATHS[: r % 2]:
            t0 = time.perf_counter()
            if path == "fused":  # built per val check in training: timed with it
                out[path] = fused.FusedPlan(model).sample(batch, steps=steps, noise=noise)
            else:
                with torch.inference_mode():
                    out[path] = model.sample(batch, num_samples=samples, steps=steps, noise=noise)
            times[path].append(time.perf_counter() - t0)
    med = {p: statistics.median(v) for p, v in times.items()}
    return {
        "hidden": hidden,
        "steps": steps,
        "windows": count,
        "samples": samples,
        "seconds": med,
        "all_seconds": times,
        "torch_over_fused": med["torch"] / med["fused"],
        "max_abs_diff_m": float((out["torch"] - out["fused"]).abs().max()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the queue's: 1)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--scale", type=float, default=1.0, help="windows x this (a quick look)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_eval.json")
    args = ap.parse_args(argv)
    if not fused.available():
        print("the native module cddm.model._fused is not built", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    t0, load0 = time.perf_counter(), os.getloadavg()
    rows = []
    for h, k, count in CASES:
        row = bench(h, k, max(1, round(count * args.scale)), args.samples, args.repeats)
        rows.append(row)
        sec = row["seconds"]
        print(
            f"H={h:3d} K={k:2d} {row['windows']} windows: torch {sec['torch']:.3f} s, fused "
            f"{sec['fused']:.3f} s, x{row['torch_over_fused']:.2f}, max |diff| "
            f"{row['max_abs_diff_m']:.1e} m",
            flush=True,
        )
    report = {
        "machine": describe(),
        "threads": args.threads,
        "repeats": args.repeats,
        "neighbours": NEIGHBOURS,
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
        "load_average": {"start": list(load0), "end": list(os.getloadavg())},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
