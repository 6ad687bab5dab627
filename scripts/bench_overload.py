"""Overload and fairness of ``cddm serve`` (issue 13), with the shipped students.

* unloaded: one target with five neighbours, K = 2, 10 req/s (``hey``): p50 / p99;
* heavy request: a maximal request (64 agents x 20 samples x 128 steps, the default
  ``CDDM_MAX_REQUEST_COST``) and, right after it, small requests one at a time while it
  computes: their p99 against twice the unloaded p99;
* 3x saturation: 64-agent K = 2 scenes (the planner's call) offered for ``--seconds``
  at three times the rate the server sustains (measured here first, closed loop):
  crashes, answers by status, admitted p99, then the small request's latency second
  by second afterwards (recovery to the unloaded p50).

A benchmark that reports, not a timed test. ``--pause PID ...`` stops those processes
(SIGSTOP) for the run (the training runs that share this machine).

Usage: python scripts/bench_overload.py [--out results/bench_overload.json] [--pause PID ...]
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_served import Server, _agent, _percentiles, requests


def _post(url: str, body: bytes, timeout: float = 60.0) -> tuple[int, float]:
    req = urllib.request.Request(url, body, {"content-type": "application/json"})
    t0 = time.perf_counter()
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            r.read()
            status = r.status
    except urllib.error.HTTPError as exc:
        exc.read()
        status = exc.code
    return status, (time.perf_counter() - t0) * 1e3


def hey_rows(url: str, body: Path, *, seconds: float, rate: float, workers: int) -> list[dict]:
    per = max(rate / workers, 0.01)
    out = subprocess.run(
        ["hey", "-z", f"{seconds}s", "-q", f"{per:g}", "-c", str(workers), "-m", "POST",
         "-T", "application/json", "-D", str(body), "-o", "csv", url],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return list(csv.DictReader(io.StringIO(out.stdout)))


def maximal() -> dict[str, Any]:
    rng = np.random.default_rng(1)
    agents = [_agent(rng, i, rng.uniform(-8, 8), rng.uniform(-8, 8)) for i in range(64)]
    return {"agents": agents, "num_samples": 20, "steps": 128}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "results" / "bench_overload.json"))
    ap.add_argument("--pause", type=int, nargs="*", default=[])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the 3x overload")
    args = ap.parse_args()
    from cddm.eval.machine import describe

    tmp = Path(tempfile.mkdtemp(prefix="bench_overload_"))
    bodies = {k: tmp / f"{k}.json" for k in ("one", "scene", "max")}
    reqs = {**requests(), "max": maximal()}
    for k, p in bodies.items():
        p.write_text(json.dumps(reqs[k]))
    one = bodies["one"].read_bytes()
    for pid in args.pause:
        os.kill(pid, signal.SIGSTOP)
    t_start = time.time()
    srv = Server("fused", tmp / "server.log")
    try:
        url = srv.url()
        hey_rows(url, bodies["one"], seconds=2, rate=20, workers=1)  # warm
        base = [1e3 * float(r["response-time"]) for r in
                hey_rows(url, bodies["one"], seconds=6, rate=10, workers=1)]  # fmt: skip
        unloaded = _percentiles(base)

        # heavy request: small ones, one at a time, while a maximal one computes
        big: dict[str, Any] = {}

        def send_big() -> None:
            big["status"], big["ms"] = _post(url, bodies["max"].read_bytes(), timeout=120)

        th = threading.Thread(target=send_big)
        th.start()
        time.sleep(0.05)
        small: list[float] = []
        while th.is_alive() and len(small) < 200:
            status, ms = _post(url, one)
            if status == 200:
                small.append(ms)
            time.sleep(0.02)
        th.join()
        heavy = {
            "big": big,
            "small_during": _percentiles(small) if small else {"n": 0},
            "goal_p99_ms": 2 * unloaded["p99"],
        }

        # saturation of scenes, closed loop (one connection: one scene at a time)
        t0, n = time.perf_counter(), 0
        while time.perf_counter() - t0 < 5:
            status, _ = _post(url, bodies["scene"].read_bytes())
            n += status == 200
        sat = n / (time.perf_counter() - t0)
        offered = 3 * sat
        # enough connections that hey keeps the offered rate while answers take ~1 s
        workers = max(32, int(2 * offered))
        rows = hey_rows(url, bodies["scene"], seconds=args.seconds, rate=offered, workers=workers)
        alive_after = srv.proc.poll() is None
        codes: dict[str, int] = {}
        for r in rows:
            codes[r["status-code"]] = codes.get(r["status-code"], 0) + 1
        ok_ms = [1e3 * float(r["response-time"]) for r in rows if r["status-code"] == "200"]
        shed_ms = [1e3 * float(r["response-time"]) for r in rows if r["status-code"] == "429"]
        # recovery: the small request second by second after the overload stops
        rec: list[dict[str, float]] = []
        t1 = time.perf_counter()
        while time.perf_counter() - t1 < 4:
            status, ms = _post(url, one)
            rec.append({"t_s": time.perf_counter() - t1, "status": status, "ms": ms})
            time.sleep(0.05)
        near = [r for r in rec if r["status"] == 200 and r["ms"] <= 1.5 * unloaded["p50"]]
        overload = {
            "scene_saturation_per_s": sat,
            "offered_per_s": offered,
            "seconds": args.seconds,
            "server_alive": alive_after,
            "answers": codes,
            "admitted": _percentiles(ok_ms) if ok_ms else {"n": 0},
            "shed": _percentiles(shed_ms) if shed_ms else {"n": 0},
            "recovery": rec,
            "recovered_after_s": near[0]["t_s"] if near else None,
        }
    finally:
        srv.stop()
        for pid in args.pause:
            os.kill(pid, signal.SIGCONT)
    result = {
        "machine": describe(),
        "unloaded": unloaded,
        "heavy": heavy,
        "overload": overload,
        "wall_s": time.time() - t_start,
        "paused_pids": len(args.pause),
    }
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "overload"}, indent=1))
    print(json.dumps({k: v for k, v in overload.items() if k != "recovery"}, indent=1))


if __name__ == "__main__":
    main()
