"""A distillation run's finished rounds and their K, for scripts.

``python -m tools.rounds RUN_DIR --role student`` prints ``K<TAB>CHECKPOINT``
for every finished round (a round directory with a ``report.json``) that has a
checkpoint of that role, in round order; ``--steps K`` prints only the
checkpoint of the round whose card says K steps (an error unless exactly one
does). K is the checkpoint card's ``steps`` (checked against the round's
report), never a directory name.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cddm.store.checkpoint import CheckpointError, read_card


class RoundError(ValueError):
    pass


def finished_rounds(run_dir: Path, role: str) -> list[tuple[int, Path]]:
    """(K, checkpoint dir) of every finished round of ``run_dir`` with a ``role`` checkpoint."""
    if not run_dir.is_dir():
        raise RoundError(f"{run_dir}: no such run directory")
    rounds: list[tuple[int, int, Path]] = []
    for rdir in sorted(p for p in run_dir.iterdir() if (p / "report.json").is_file()):
        report = json.loads((rdir / "report.json").read_text())
        ckpt = rdir / role
        if not (ckpt / "card.json").is_file():
            continue  # e.g. no accelerated teacher in a PD run
        steps = read_card(ckpt).steps
        if report.get("steps") != steps:
            raise RoundError(
                f"{ckpt}: its card says {steps} steps, the round's report {report.get('steps')}"
            )
        rounds.append((int(report["round"]), steps, ckpt))
    return [(k, ckpt) for _, k, ckpt in sorted(rounds)]


def round_checkpoint(run_dir: Path, role: str, steps: int) -> Path:
    """The ``role`` checkpoint of the round of ``run_dir`` whose card says ``steps``."""
    found = [ckpt for k, ckpt in finished_rounds(run_dir, role) if k == steps]
    if len(found) != 1:
        what = "no finished round" if not found else f"{len(found)} rounds"
        raise RoundError(f"{run_dir}: {what} with a {role} checkpoint at K={steps}")
    return found[0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.rounds", description=__doc__)
    p.add_argument("run_dir", help="a `cddm distill --out` directory")
    p.add_argument("--role", choices=("student", "teacher"), default="student")
    p.add_argument("--steps", type=int, default=None, help="only the round at this K")
    args = p.parse_args(argv)
    run_dir = Path(args.run_dir)
    try:
        if args.steps is not None:
            print(round_checkpoint(run_dir, args.role, args.steps))
        else:
            for k, ckpt in finished_rounds(run_dir, args.role):
                print(f"{k}\t{ckpt}")
    except (RoundError, CheckpointError, KeyError, json.JSONDecodeError) as exc:
        print(f"tools.rounds: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
