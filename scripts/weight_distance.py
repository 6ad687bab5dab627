"""How far apart checkpoints' denoisers are: the relative L2 distance of every pair's
denoiser weights, ||a - b|| / ||a|| (``a`` the pair's first), as JSON.

    python scripts/weight_distance.py --name base=runs/x/student --name s0=runs/y/student ...

A check of training code that should not move the weights (a precision, an implementation)
puts the distance between its two variants beside the distance between two seeds of one,
and both beside how far training moved them from where they started.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from cddm.store.checkpoint import load_checkpoint


def flat(directory: Path) -> torch.Tensor:
    model, _ = load_checkpoint(directory)
    return torch.cat([p.detach().double().flatten() for p in model.denoiser.parameters()])


def distances(named: dict[str, Path]) -> list[dict[str, object]]:
    weights = {n: flat(p) for n, p in named.items()}
    shapes = {n: w.numel() for n, w in weights.items()}
    if len(set(shapes.values())) > 1:
        raise SystemExit(f"the denoisers differ in size: {shapes}")
    return [
        {
            "a": a,
            "b": b,
            "relative_l2": ((weights[a] - weights[b]).norm() / weights[a].norm()).item(),
        }
        for a, b in itertools.combinations(named, 2)
    ]


def _named(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"give NAME=CHECKPOINT_DIR, got {text!r}")
    return name, Path(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--name", type=_named, action="append", required=True, help="NAME=DIR")
    ap.add_argument("--out", type=Path, default=None, help="write the JSON here (else stdout)")
    args = ap.parse_args(argv)
    named = dict(args.name)
    if len(named) < 2:
        ap.error("give at least two distinct --name")
    result = {"checkpoints": {n: str(p) for n, p in named.items()}, "pairs": distances(named)}
    text = json.dumps(result, indent=2) + "\n"
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
