"""Raw sampler benchmark (issue 12): the served students through the fused native
sampler, the PyTorch ``InferencePlan`` and ``TrajectoryModel.sample``, interleaved
in one run, with the arithmetic limit beside each figure.

Cases: one target with five neighbours, and a scene of 64 agents (each with five
neighbours) predicted in one call; N = 20 samples; K = 2 and 4 (the shipped
registry's versions). Each repeat calls the three paths in a rotating order on
the same inputs, so a noisy machine moves all three alike; the report gives
medians and the ratios of medians.

The limit: FLOPs counted completely (``cddm.model.cost.count_flops``: the
encoder with its LSTMs, every denoiser step) over the machine's matrix-product
rate measured in the same run at the model's own shapes (torch matmul, one
thread, the best of those shapes): the time the arithmetic alone would take.

A benchmark that reports, not a timed test; asserts only that the paths agree.
Run it on an otherwise idle machine; the load average at the start and end is
recorded, and ``--pause PID ...`` stops those processes (SIGSTOP) for the run and
resumes them after (the paper-budget training runs that share this machine).

Usage: python scripts/bench_sampler.py [--registry registry] [--out results/bench_sampler.json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cddm.data.features import batch_from_positions
from cddm.eval.machine import describe
from cddm.model import fused
from cddm.model.cost import count_flops
from cddm.model.inference import InferencePlan
from cddm.store.registry import Registry

SAMPLES = 20
NEIGHBOURS = 5
PATHS = ("fused", "plan", "module")


def scene(agents: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    ego = torch.cumsum(torch.randn(agents, 8, 2, generator=gen) * 0.4, dim=1)
    nbr = ego[:, None] + torch.randn(agents, NEIGHBOURS, 8, 2, generator=gen)
    return batch_from_positions(
        ego,
        torch.ones(agents, 8, dtype=torch.bool),
        nbr,
        torch.ones(agents, NEIGHBOURS, 8, dtype=torch.bool),
    )


def gemm_rate(shapes: list[tuple[int, int, int]], seconds: float = 0.3) -> dict[str, float]:
    """GFLOP/s of torch matmul at each (m, k, n), best of 5 timed bursts."""
    out = {}
    for m, k, n in shapes:
        a, b = torch.randn(m, k), torch.randn(k, n)
        reps = max(1, int(seconds * 60e9 / (2 * m * k * n) / 5))
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(reps):
                torch.mm(a, b)
            best = min(best, (time.perf_counter() - t0) / reps)
        out[f"{m}x{k}x{n}"] = 2 * m * k * n / best / 1e9
    return out


def time_paths(net, plans, batch, steps: int, repeats: int) -> dict[str, list[float]]:
    agents = batch.hist.shape[0]
    times: dict[str, list[float]] = {p: [] for p in PATHS}
    with torch.inference_mode():
        for i in range(repeats + 3):  # 3 warm-up rounds
            gen = torch.Generator().manual_seed(i)
            noise = torch.randn((agents, SAMPLES, 12, 2), generator=gen)
            order = PATHS[i % 3 :] + PATHS[: i % 3]
            for path in order:
                t0 = time.perf_counter()
                if path == "module":
                    net.sample(batch, num_samples=SAMPLES, steps=steps, noise=noise)
                else:
                    plans[path].sample(batch, steps=steps, noise=noise)
                if i >= 3:
                    times[path].append((time.perf_counter() - t0) * 1e3)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--registry", default=str(ROOT / "registry"))
    ap.add_argument("--model", default="pedestrian")
    ap.add_argument("--out", default=str(ROOT / "results" / "bench_sampler.json"))
    ap.add_argument("--repeats", type=int, default=60, help="single-target repeats")
    ap.add_argument("--pause", type=int, nargs="*", default=[], help="PIDs to stop for the run")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if not fused.available():
        sys.exit("the fused sampler is not built (pip install -e . with a C++ compiler)")
    for pid in args.pause:
        os.kill(pid, signal.SIGSTOP)
    try:
        t_start, load_start = time.time(), os.getloadavg()[0]
        reg = Registry(args.registry)
        servable = reg.servable(args.model)
        rate = gemm_rate([(240, 32, 96), (15360, 32, 96), (15360, 32, 32), (64, 136, 512)])
        best_rate = max(rate.values())
        rows = []
        for steps in (2, 4):
            net, _ = reg.load(args.model, servable[steps])
            net.eval()
            plans = {"fused": fused.FusedPlan(net), "plan": InferencePlan(net)}
            flops = count_flops(net, NEIGHBOURS)
            for agents in (1, 64):
                batch = scene(agents, seed=agents)
                noise = torch.randn((agents, SAMPLES, 12, 2), generator=torch.Generator())
                with torch.inference_mode():
                    ref = plans["plan"].sample(batch, steps=steps, noise=noise)
                    got = plans["fused"].sample(batch, steps=steps, noise=noise)
                max_diff = float((got - ref).abs().max())
                assert max_diff < 1e-4, f"fused and plan differ by {max_diff} m"
                repeats = args.repeats if agents == 1 else max(5, args.repeats // 4)
                times = time_paths(net, plans, batch, steps, repeats)
                total = agents * (flops["encoder"] + SAMPLES * steps * flops["denoiser_step"])
                saved, added = fused.fold_flops(net)
                executed = total - agents * steps * (SAMPLES * saved - added)
                med = {p: statistics.median(v) for p, v in times.items()}
                rows.append(
                    {
                        "steps": steps,
                        "agents": agents,
                        "version": servable[steps],
                        "repeats": repeats,
                        "median_ms": med,
                        "p90_ms": {p: sorted(v)[int(0.9 * (len(v) - 1))] for p, v in times.items()},
                        "gflop": total / 1e9,
                        "limit_ms": total / best_rate / 1e6,
                        "fused_gflops": total / med["fused"] / 1e6,
                        "fused_executed_gflop": executed / 1e9,
                        "plan_over_fused": med["plan"] / med["fused"],
                        "module_over_fused": med["module"] / med["fused"],
                        "max_abs_diff_m": max_diff,
                    }
                )
                print(json.dumps(rows[-1]), flush=True)
        # Where agents/s peaks: the fused K=2 sampler over batch sizes (the batcher's
        # max_batch_agents should sit at or past the knee).
        net, _ = reg.load(args.model, servable[2])
        plan = fused.FusedPlan(net.eval())
        batch_sweep = []
        for agents in (1, 2, 4, 8, 16, 32, 64, 128, 256):
            batch = scene(agents, seed=agents)
            reps = max(3, 200 // agents)
            ms = []
            with torch.inference_mode():
                for i in range(reps + 2):
                    noise = torch.randn((agents, SAMPLES, 12, 2))
                    t0 = time.perf_counter()
                    plan.sample(batch, steps=2, noise=noise)
                    if i >= 2:
                        ms.append((time.perf_counter() - t0) * 1e3)
            median_ms = statistics.median(ms)
            batch_sweep.append(
                {"agents": agents, "median_ms": median_ms, "agents_per_s": agents / median_ms * 1e3}
            )
            print(json.dumps(batch_sweep[-1]), flush=True)
        result = {
            "batch_sweep": batch_sweep,
            "machine": describe(),
            "threads": 1,
            "samples": SAMPLES,
            "neighbours": NEIGHBOURS,
            "registry": Path(args.registry).name,
            "model": args.model,
            "gemm_gflops": rate,
            "gemm_best_gflops": best_rate,
            "rows": rows,
            "wall_s": time.time() - t_start,
            "load_average": {"start": load_start, "end": os.getloadavg()[0]},
            "paused_pids": len(args.pause),
        }
    finally:
        for pid in args.pause:
            os.kill(pid, signal.SIGCONT)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
