"""Model latency on this CPU: N = 20 samples for one agent with 5 neighbours,
encoder once + K DDIM denoiser steps, for H = 256 and H = 16 at K in {128, 4, 2}.

A benchmark that reports (median and p90 over repeats), not a timed test; run
it on an otherwise idle machine. Weights do not change the cost, so freshly
initialised models of the paper's shapes are timed.

Usage: python scripts/bench_latency.py [--out results/bench_latency.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch

from cddm.eval.evaluate import autocast
from cddm.eval.machine import describe
from cddm.model.cost import example_batch
from cddm.model.trajectory import ModelConfig, TrajectoryModel


def time_once(model: TrajectoryModel, steps: int, precision: str) -> float:
    batch = example_batch(5)
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    with autocast(precision):
        model.sample(batch, num_samples=20, steps=steps, generator=gen)
    return (time.perf_counter() - t0) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default=None)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    rows = []
    for hidden, precisions in ((256, ("fp32", "bf16")), (16, ("fp32",))):
        model = TrajectoryModel(ModelConfig().with_hidden(hidden)).eval()
        for precision in precisions:
            for steps in (128, 4, 2):
                repeats = 5 if steps == 128 else 50
                for _ in range(2):
                    time_once(model, steps, precision)
                ms = sorted(time_once(model, steps, precision) for _ in range(repeats))
                row = {
                    "hidden": hidden,
                    "precision": precision,
                    "steps": steps,
                    "median_ms": statistics.median(ms),
                    "p90_ms": ms[min(len(ms) - 1, int(0.9 * len(ms)))],
                    "repeats": repeats,
                }
                rows.append(row)
                print(json.dumps(row))
    m = describe()
    out = {
        "machine": f"{m['cpu']}, {m['cores']} cores",
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "repeats": "5 (K=128) / 50",
        "rows": rows,
        "wall_s": time.perf_counter() - t_start,
        "load_average_end": os.getloadavg()[0],
    }
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
