"""Service benchmark (issue 5): the shipped default model behind REST and gRPC
on this machine, one target with five neighbours, N = 20, K = 2 and 4.

Measures, in one run: latency percentiles at a low open-loop rate per protocol,
the saturation throughput (an open-loop rate sweep to the knee), and the raw
model's batched throughput in-process, so the serving overhead shows as a
ratio. Reports, asserts nothing; run it on an otherwise idle machine.

Usage: python scripts/bench_service.py [--registry registry] [--out results/bench_service.json]
       [--pause PID ...]  (processes stopped for the run: the training that shares the machine)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import httpx
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # tools/ is not installed: run from a checkout

from cddm.data.features import batch_from_positions
from cddm.eval.machine import describe
from cddm.model.inference import InferencePlan
from cddm.store.registry import Registry
from tools.loadtest import GrpcTransport, RequestSpec, RestTransport, make_scene, run_step, sweep


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def raw_model(
    registry: Path, model: str, steps: int, threads: int, idle_s: float
) -> dict[str, float]:
    """In-process sampler calls on the same version through the plan the service
    runs (``InferencePlan``), and through ``TrajectoryModel.sample`` for
    comparison: 1 target alone, and 64 targets batched."""
    torch.set_num_threads(threads)
    reg = Registry(registry)
    net, _ = reg.load(model, reg.servable(model)[steps])
    plan = InferencePlan(net.eval())
    rng = np.random.default_rng(0)
    out: dict[str, float] = {}
    for targets in (1, 64):
        scenes = [make_scene(rng, 6) for _ in range(targets)]
        ego = torch.tensor([[p for p in s[0]["history"]] for s in scenes], dtype=torch.float32)
        nbr = torch.tensor([[a["history"] for a in s[1:]] for s in scenes], dtype=torch.float32)
        batch = batch_from_positions(
            ego,
            torch.ones(ego.shape[:2], dtype=torch.bool),
            nbr,
            torch.ones(nbr.shape[:3], dtype=torch.bool),
        )
        times: dict[str, list[float]] = {"plan": [], "module": []}
        with torch.inference_mode():
            for i in range(60 if targets == 1 else 15):  # interleaved: same machine state
                noise = torch.randn(
                    (targets, 20, 12, 2), generator=torch.Generator().manual_seed(i)
                )
                t0 = time.perf_counter()
                plan.sample(batch, steps=steps, noise=noise)
                t1 = time.perf_counter()
                net.sample(batch, num_samples=20, steps=steps, noise=noise)
                times["plan"].append(t1 - t0)
                times["module"].append(time.perf_counter() - t1)
        med = statistics.median(times["plan"][5:])
        out[f"t{targets}_median_ms"] = med * 1e3
        out[f"t{targets}_agents_per_s"] = targets / med
        out[f"t{targets}_module_median_ms"] = statistics.median(times["module"][5:]) * 1e3
        if targets == 1:  # the same call after an idle gap, as at the low request rate
            idle = []
            for i in range(40):
                time.sleep(idle_s)
                noise = torch.randn((1, 20, 12, 2), generator=torch.Generator().manual_seed(i))
                t0 = time.perf_counter()
                plan.sample(batch, steps=steps, noise=noise)
                idle.append(time.perf_counter() - t0)
            out["t1_after_idle_median_ms"] = statistics.median(idle[5:]) * 1e3
            out["idle_gap_ms"] = idle_s * 1e3
    return out


async def protocol_figures(
    http: int,
    grpc: int,
    steps: int,
    low_rate: float,
    low_s: float,
    sweep_rates: list[float],
    sweep_s: float,
) -> dict[str, object]:
    spec = RequestSpec(agents=6, targets=1, num_samples=20, steps=steps)
    metrics_url = f"http://127.0.0.1:{http}"
    res: dict[str, object] = {}
    for proto in ("rest", "grpc"):
        tr = (
            RestTransport(f"http://127.0.0.1:{http}")
            if proto == "rest"
            else GrpcTransport(f"127.0.0.1:{grpc}")
        )
        try:
            low = await run_step(tr, low_rate, low_s, spec=spec, metrics_url=metrics_url)
            sw = await sweep(
                tr, sweep_rates, duration_s=sweep_s, spec=spec, metrics_url=metrics_url
            )
        finally:
            await tr.aclose()
        res[proto] = {"low": asdict(low), "sweep": asdict(sw)}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--registry", default=str(ROOT / "registry"))
    ap.add_argument("--model", default="pedestrian")
    ap.add_argument("--out", default=str(ROOT / "results" / "bench_service.json"))
    ap.add_argument("--low-rate", type=float, default=20.0)
    ap.add_argument("--low-seconds", type=float, default=8.0)
    ap.add_argument("--sweep", default="50,100,200,400,800")
    ap.add_argument("--sweep-seconds", type=float, default=4.0)
    ap.add_argument("--pause", type=int, nargs="*", default=[], help="PIDs to stop for the run")
    args = ap.parse_args()
    for pid in args.pause:  # the training runs that share the machine (SIGSTOP, then SIGCONT)
        os.kill(pid, signal.SIGSTOP)
    try:
        run(args)
    finally:
        for pid in args.pause:
            os.kill(pid, signal.SIGCONT)


def run(args: argparse.Namespace) -> None:
    http, grpc = _free_port(), _free_port()
    env = {
        **os.environ,
        "CDDM_REGISTRY": args.registry,
        "CDDM_HOST": "127.0.0.1",
        "CDDM_HTTP_PORT": str(http),
        "CDDM_GRPC_PORT": str(grpc),
        "CDDM_DEFAULT_MODEL": args.model,
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.main"],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    t_start = time.perf_counter()
    try:
        for _ in range(600):
            try:
                if httpx.get(f"http://127.0.0.1:{http}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        else:
            raise RuntimeError("service did not become ready")
        rates = [float(r) for r in args.sweep.split(",")]
        served = {}
        for steps in (2, 4):
            served[str(steps)] = asyncio.run(
                protocol_figures(
                    http, grpc, steps, args.low_rate, args.low_seconds, rates, args.sweep_seconds
                )
            )
    finally:
        proc.terminate()
        proc.wait(30)
    raw = {
        str(k): raw_model(Path(args.registry), args.model, k, threads=1, idle_s=1.0 / args.low_rate)
        for k in (2, 4)
    }
    m = describe()
    out = {
        "machine": f"{m['cpu']}, {m['cores']} cores",
        "torch": m["torch"],
        "registry": os.path.relpath(args.registry, ROOT),
        "model": args.model,
        "service_threads": 1,
        "low_rate_per_s": args.low_rate,
        "low_seconds": args.low_seconds,
        "sweep_rates": rates,
        "sweep_seconds": args.sweep_seconds,
        "served": served,
        "raw_model": raw,
        "wall_seconds": time.perf_counter() - t_start,
        "paused_pids": len(args.pause),
    }
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
