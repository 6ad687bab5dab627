"""Served latency and throughput (issue 12), measured with light clients so the load
generator is not the bottleneck: ``hey`` (Go, Debian) for REST, and for gRPC a
client on the generated stubs in its own process (one persistent channel, the
request message built once, paced open loop).

Measures, for the shipped students behind ``cddm serve`` on this machine:

* latency at a low rate (10 req/s, one target with five neighbours, N = 20, K = 2)
  for REST and gRPC, with the fused sampler and with the PyTorch plan, in
  alternating blocks (the two servers run side by side, so both see the same
  machine);
* the 64-agent scene (5 req/s, K = 2) on both protocols, fused;
* throughput: single-target REST requests from ``wrk`` (C, Debian; closed loop, a
  few microseconds of client CPU per request where ``hey`` takes a good part of a
  core at these rates) at rising connection counts, to the highest rate sustained
  with p99 <= 50 ms (agent-predictions/s), against the raw batched rate of the
  fused sampler (``results/bench_sampler.json``).

The gRPC client is ``tools/grpc_client/client.cc`` (built here on demand where
libgrpc++ and protoc are installed; Debian: libgrpc++-dev protobuf-compiler-grpc),
else the Python client below.

A benchmark that reports, not a timed test. ``--pause PID ...`` stops those
processes (SIGSTOP) for the run (the training runs that share this machine).

Usage: python scripts/bench_served.py [--out results/bench_served.json] [--pause PID ...]
       python scripts/bench_served.py grpc-client --port P --request F --rate R --seconds S
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _agent(rng: np.random.Generator, i: int, x0: float, y0: float) -> dict[str, Any]:
    v = rng.normal(0, 0.5, 2) + np.array([1.0, 0.2])
    return {
        "id": f"a{i}",
        "history": [[float(x0 + v[0] * 0.4 * t), float(y0 + v[1] * 0.4 * t)] for t in range(8)],
    }


def requests() -> dict[str, dict[str, Any]]:
    """One target with five neighbours, and a 64-agent scene (all predicted); K = 2."""
    rng = np.random.default_rng(0)
    one = [_agent(rng, 0, 0.0, 0.0)] + [
        _agent(rng, i, rng.uniform(-2, 2), rng.uniform(-2, 2)) for i in range(1, 6)
    ]
    scene = [_agent(rng, i, rng.uniform(-8, 8), rng.uniform(-8, 8)) for i in range(64)]
    return {
        "one": {"num_samples": 20, "steps": 2, "agents": one, "targets": ["a0"]},
        "scene": {"num_samples": 20, "steps": 2, "agents": scene},
    }


class Server:
    def __init__(self, sampler: str, log: Path) -> None:
        self.http, self.grpc = _free_port(), _free_port()
        env = {
            **os.environ,
            "CDDM_HOST": "127.0.0.1",
            "CDDM_HTTP_PORT": str(self.http),
            "CDDM_GRPC_PORT": str(self.grpc),
            "CDDM_SAMPLER": sampler,
            "OMP_NUM_THREADS": "1",
        }
        cddm = str(Path(sys.executable).parent / "cddm")
        self.proc = subprocess.Popen(
            [cddm, "serve"], env=env, stdout=log.open("w"), stderr=subprocess.STDOUT
        )
        for _ in range(300):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.http}/readyz", timeout=1):
                    return
            except OSError:
                time.sleep(0.1)
        raise RuntimeError(f"server ({sampler}) did not become ready; see {log}")

    def url(self) -> str:
        return f"http://127.0.0.1:{self.http}/v1/predict"

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=30)


def _percentiles(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "n": len(ms),
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def hey(url: str, body: Path, *, seconds: float, rate: float, workers: int = 1) -> dict[str, Any]:
    """Open-loop-ish REST load: ``workers`` connections at ``rate / workers`` req/s each."""
    per = max(rate / workers, 0.01)
    out = subprocess.run(
        [
            "hey", "-z", f"{seconds}s", "-q", f"{per:g}", "-c", str(workers), "-m", "POST",
            "-T", "application/json", "-D", str(body), "-o", "csv", url,
        ],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    rows = list(csv.DictReader(io.StringIO(out.stdout)))
    ok = [1e3 * float(r["response-time"]) for r in rows if r["status-code"] == "200"]
    span = max((float(r["offset"]) for r in rows), default=seconds) or seconds
    res = _percentiles(ok) if ok else {"n": 0}
    res.update(sent=len(rows), ok=len(ok), achieved_rps=len(ok) / span, offered_rps=rate)
    return res


def build_grpc_client(into: Path) -> Path | None:
    """The compiled client (tools/grpc_client/client.cc on the generated C++ stubs), built
    once into ``into``; None where protoc, grpc_cpp_plugin or libgrpc++ are missing."""
    exe = into / "client"
    if exe.is_file():
        return exe
    plugin = shutil.which("grpc_cpp_plugin")
    if not (shutil.which("protoc") and plugin and shutil.which("pkg-config")):
        return None
    flags = subprocess.run(
        ["pkg-config", "--cflags", "--libs", "grpc++", "protobuf"], capture_output=True, text=True
    )
    if flags.returncode != 0:
        return None
    into.mkdir(parents=True, exist_ok=True)
    proto = "cddm/v1/predictor.proto"
    subprocess.run(
        ["protoc", "-I", str(ROOT / "protos"), f"--cpp_out={into}", f"--grpc_out={into}",
         f"--plugin=protoc-gen-grpc={plugin}", proto],
        check=True,
    )  # fmt: skip
    gen = [str(into / "cddm/v1/predictor.pb.cc"), str(into / "cddm/v1/predictor.grpc.pb.cc")]
    subprocess.run(
        ["g++", "-O2", "-std=c++17", f"-I{into}", str(ROOT / "tools/grpc_client/client.cc"),
         *gen, "-o", str(exe), *flags.stdout.split()],
        check=True, capture_output=True,
    )  # fmt: skip
    return exe


def serialized_request(body: Path, out: Path) -> Path:
    """``body`` (the REST JSON) as a serialized cddm.v1.PredictRequest."""
    out.write_bytes(grpc_message(body).SerializeToString())
    return out


def grpc_message(body: Path) -> Any:
    """The cddm.v1.PredictRequest of a REST JSON request file."""
    from service.proto import load

    pb2, _ = load()
    req = json.loads(body.read_text())
    return pb2.PredictRequest(
        agents=[
            pb2.Agent(id=a["id"], history=[v for p in a["history"] for v in p])
            for a in req["agents"]
        ],
        steps=req["steps"],
        num_samples=req["num_samples"],
        targets=req.get("targets", []),
    )


CLIENT: Path | None = None  # the compiled gRPC client, when it could be built

WRK_SCRIPT = """
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
local f = assert(io.open(os.getenv("CDDM_BENCH_BODY"), "r"))
wrk.body = f:read("*a")
f:close()
done = function(summary, latency, requests)
  local e = summary.errors
  io.write(string.format(
    '{"requests": %d, "duration_us": %d, "errors": %d, "non2xx": %d, '
    .. '"p50": %.3f, "p90": %.3f, "p99": %.3f, "max": %.3f}\\n',
    summary.requests, summary.duration, e.connect + e.read + e.write + e.timeout, e.status,
    latency:percentile(50) / 1e3, latency:percentile(90) / 1e3,
    latency:percentile(99) / 1e3, latency.max / 1e3))
end
"""


def wrk(url: str, body: Path, *, seconds: float, connections: int) -> dict[str, Any]:
    """Closed-loop REST load: ``connections`` connections, each sending its next request
    as soon as the last is answered (one wrk thread); latency percentiles in ms."""
    script = body.with_suffix(".lua")
    script.write_text(WRK_SCRIPT)
    env = {**os.environ, "CDDM_BENCH_BODY": str(body)}
    out = subprocess.run(
        ["wrk", "-t1", f"-c{connections}", f"-d{seconds:g}s", "-s", str(script), url],
        capture_output=True, text=True, check=True, env=env,
    )  # fmt: skip
    got = json.loads(out.stdout.strip().splitlines()[-1])
    ok = got["requests"] - got["non2xx"]
    return {
        **{k: got[k] for k in ("p50", "p90", "p99", "max", "errors", "non2xx")},
        "connections": connections,
        "ok": ok,
        "achieved_rps": ok / (got["duration_us"] / 1e6),
    }


def grpc(port: int, body: Path, *, seconds: float, rate: float) -> dict[str, Any]:
    if CLIENT is not None:
        req = body.with_suffix(".pb")
        if not req.is_file():
            serialized_request(body, req)
        out = subprocess.run(
            [str(CLIENT), f"127.0.0.1:{port}", str(req), str(rate), str(seconds)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        got = json.loads(out.stdout)
        return {**_percentiles(got["ms"]), "failed": got["failed"], "offered_rps": rate}
    out = subprocess.run(
        [
            sys.executable, __file__, "grpc-client", "--port", str(port), "--request", str(body),
            "--rate", str(rate), "--seconds", str(seconds),
        ],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return json.loads(out.stdout)


def grpc_client(args: argparse.Namespace) -> None:
    """Paced open loop on the generated stubs: one channel, the message built once."""
    import grpc as grpc_lib

    from service.proto import load

    _, pb2_grpc = load()
    msg = grpc_message(Path(args.request))
    with grpc_lib.insecure_channel(f"127.0.0.1:{args.port}") as ch:
        stub = pb2_grpc.TrajectoryPredictorStub(ch)
        for _ in range(5):
            stub.Predict(msg, timeout=30)
        ms: list[float] = []
        gap = 1.0 / args.rate
        start = time.perf_counter()
        i = 0
        while time.perf_counter() - start < args.seconds:
            due = start + i * gap
            now = time.perf_counter()
            if due > now:
                time.sleep(due - now)
            stub.Predict(msg, timeout=30)
            ms.append((time.perf_counter() - due) * 1e3)  # from the intended send time
            i += 1
    print(json.dumps({**_percentiles(ms), "offered_rps": args.rate}))


def _merge(blocks: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over the alternating blocks of one variant."""
    keys = ("p50", "p90", "p99")
    return {
        **{k: statistics.median(b[k] for b in blocks) for k in keys},
        "blocks": len(blocks),
        "n": sum(b["n"] for b in blocks),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", nargs="?", default="bench", choices=["bench", "grpc-client"])
    ap.add_argument("--out", default=str(ROOT / "results" / "bench_served.json"))
    ap.add_argument("--pause", type=int, nargs="*", default=[])
    ap.add_argument("--block-s", type=float, default=6.0, help="seconds per alternating block")
    ap.add_argument("--blocks", type=int, default=3, help="blocks per variant")
    ap.add_argument("--port", type=int)
    ap.add_argument("--request")
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    if args.mode == "grpc-client":
        grpc_client(args)
        return
    for tool in ("hey", "wrk"):
        if shutil.which(tool) is None:
            sys.exit(f"{tool} is not installed (Debian: apt-get install {tool})")
    from cddm.eval.machine import describe

    global CLIENT
    tmp = Path(tempfile.mkdtemp(prefix="bench_served_"))
    CLIENT = build_grpc_client(ROOT / "runs" / "grpc_client")
    bodies = {}
    for name, req in requests().items():
        bodies[name] = tmp / f"{name}.json"
        bodies[name].write_text(json.dumps(req))
    for pid in args.pause:
        os.kill(pid, signal.SIGSTOP)
    t0, load0 = time.time(), os.getloadavg()[0]
    servers: dict[str, Server] = {}
    try:
        servers = {s: Server(s, tmp / f"server-{s}.log") for s in ("fused", "torch")}
        for s in servers.values():  # warm: first requests allocate
            hey(s.url(), bodies["one"], seconds=1, rate=20)
            grpc(s.grpc, bodies["one"], seconds=1, rate=20)
        low: dict[str, list[dict[str, Any]]] = {}
        for _ in range(args.blocks):  # alternate sampler x protocol in blocks
            for sampler, srv in servers.items():
                low.setdefault(f"rest/{sampler}", []).append(
                    hey(srv.url(), bodies["one"], seconds=args.block_s, rate=10)
                )
                low.setdefault(f"grpc/{sampler}", []).append(
                    grpc(srv.grpc, bodies["one"], seconds=args.block_s, rate=10)
                )
        fused = servers["fused"]
        scene = {
            "rest": hey(fused.url(), bodies["scene"], seconds=2 * args.block_s, rate=5),
            "grpc": grpc(fused.grpc, bodies["scene"], seconds=2 * args.block_s, rate=5),
        }
        sweep = []
        for connections in (4, 8, 16, 32, 48, 64, 96):
            step = wrk(fused.url(), bodies["one"], seconds=5, connections=connections)
            sweep.append(step)
            if step["ok"] == 0 or step["p99"] > 50 or step["errors"] or step["non2xx"]:
                break
        result = {
            "machine": describe(),
            "low_rate": {k: _merge(v) for k, v in low.items()},
            "low_rate_blocks": low,
            "scene": scene,
            "sweep": sweep,
            "wall_s": time.time() - t0,
            "load_average": {"start": load0, "end": os.getloadavg()[0]},
            "paused_pids": len(args.pause),
            "block_s": args.block_s,
            "grpc_client": "c++ (generated stubs)" if CLIENT else "python (generated stubs)",
        }
    finally:
        for srv in servers.values():
            srv.stop()
        for pid in args.pause:
            os.kill(pid, signal.SIGCONT)
    raw = ROOT / "results" / "bench_sampler.json"
    if raw.is_file():
        rows = json.loads(raw.read_text())["rows"]
        r64 = next((r for r in rows if r["steps"] == 2 and r["agents"] == 64), None)
        if r64 is not None:
            result["raw_agents_per_s"] = 64 / (r64["median_ms"]["fused"] / 1e3)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "low_rate_blocks"}, indent=1))


if __name__ == "__main__":
    main()
