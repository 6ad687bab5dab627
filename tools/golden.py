"""Record a registry model's seeded answers, which tests/service/test_golden.py pins.

``python -m tools.golden --registry registry --model pedestrian --out FILE``
serves ``--registry`` (``python -m service.main`` on free local ports, the PyTorch
sampler), posts ``--request`` (default ``tests/service/golden/request.json``: three
agents, one with a short history, N = 5, seed 7) at each of ``--steps`` (default
4 and 2) to ``/v1/predict`` and writes ``{"<K>": answer}`` with what identifies
the answer (model, version, K, N, dt, horizon) and its samples. Re-record only
when the registry itself is rebuilt: the point of the pinned answers is that code
changes leave them alone.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import httpx

from tools.serving import served

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_REQUEST = ROOT / "tests" / "service" / "golden" / "request.json"
KEPT = ("model", "version", "steps", "num_samples", "dt", "horizon", "predictions")


def record(registry: Path, model: str, request: dict[str, Any], steps: list[int]) -> dict[str, Any]:
    """The answers of ``model`` in ``registry`` to ``request`` at each K in ``steps``."""
    with served(registry, {"CDDM_DEFAULT_MODEL": model, "CDDM_SAMPLER": "torch"}) as srv:
        out = {}
        for k in steps:
            r = httpx.post(
                f"{srv.url}/v1/predict", json={**request, "model": model, "steps": k}, timeout=60
            )
            if r.status_code != 200:
                raise RuntimeError(f"{model} at K={k}: HTTP {r.status_code}: {r.text}")
            answer = r.json()
            out[str(k)] = {key: answer[key] for key in KEPT}
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--registry", type=Path, required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--request", type=Path, default=DEFAULT_REQUEST)
    ap.add_argument("--steps", default="4,2", help="comma-separated K")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    request = json.loads(args.request.read_text())
    steps = [int(k) for k in args.steps.split(",")]
    answers = record(args.registry, args.model, request, steps)
    args.out.write_text(json.dumps(answers) + "\n")
    print(f"wrote {args.out}: {args.model} at K = {', '.join(map(str, steps))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
