"""Replay a distillation chain's stop rule with a shorter patience, from its log.

``python -m tools.round_stop runs/full/nuscenes/cpd-exact/log.jsonl --patience 2,3,4``
``python -m tools.round_stop runs/full/nuscenes/sweep-paper/log.jsonl --lam 0.25``

Each round of a chain (``cddm distill``: CPD or PD) logs its val score every
``val_every`` iterations (``round_val``) and ends after ``round_patience`` scores
without a gain of ``round_min_delta`` (:class:`cddm.training.distill.RoundStop`), keeping
the EMA of its lowest score. For each round this prints where a smaller patience would
have stopped it, the score it would have kept, and the iterations it would have saved.

What it cannot say: a longer patience (the log ends where the round did), or how the
next rounds would have gone from the other weights (each round is replayed on its own
log). The kept score is the minimum of noisy scores, so the longer patience's is biased
low: the replay errs on the side of the longer rounds. A lambda sweep's log interleaves
the scores of its lambdas, each line naming its lambda (``--lam`` picks one); a sweep
log written before its lines named them is refused.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from cddm.training.distill import is_gain


@dataclass(frozen=True)
class Round:
    steps: int
    scores: list[tuple[int, float]]  # (iteration, score), in order


@dataclass(frozen=True)
class Replay:
    stop: int  # the iteration the round ends at
    kept: float  # the lowest score up to there


def rounds(log: Path, lam: float | None = None) -> list[Round]:
    """The finished rounds of a chain's log, each with its val scores (a score logged
    twice for one iteration, as after a resume from an earlier save, counts once: the
    later); of a lambda sweep's log, those of ``lam``."""
    out: list[Round] = []
    scores: dict[int, float] = {}
    last, resumed = 0, False
    for line in log.read_text().splitlines():
        if not line.strip():
            continue
        e = json.loads(line)
        if e.get("event") == "resume":
            resumed = True
        elif e.get("event") == "round_val":
            if "lam" in e and lam is None:
                raise ValueError(f"{log}: a lambda sweep's log: pick a lambda (--lam)")
            if lam is not None and e.get("lam") != lam:
                continue
            if e["iter"] <= last and not resumed:  # only a resume goes back
                raise ValueError(f"{log}: scores out of order (a lambda sweep's log?)")
            scores[e["iter"]] = e["score"]
            last, resumed = e["iter"], False
        elif e.get("event") == "round":
            out.append(Round(int(e["steps"]), sorted(scores.items())))
            scores, last = {}, 0
    return out


def replay(scores: list[tuple[int, float]], patience: int, min_delta: float) -> Replay:
    """The stop rule of :class:`cddm.training.distill.RoundStop` over logged scores."""
    anchor: float | None = None
    best, stale = float("inf"), 0
    for it, value in scores:
        best = min(best, value)
        if is_gain(value, anchor, min_delta):
            anchor, stale = value, 0
            continue
        stale += 1
        if stale >= patience:
            return Replay(it, best)
    return Replay(scores[-1][0] if scores else 0, best)


def table(log: Path, patiences: list[int], min_delta: float, lam: float | None = None) -> list[str]:
    found = rounds(log, lam)
    lines = [
        f"{log}{'' if lam is None else f' (lambda {lam:g})'}: {len(found)} rounds",
        "| K | ran | kept | " + " | ".join(f"patience {p}" for p in patiences) + " |",
        "|---|---|---|" + "---|" * len(patiences),
    ]
    ran, saved = 0, {p: 0 for p in patiences}
    worst = {p: 0.0 for p in patiences}
    for r in found:
        if not r.scores:
            continue
        last, kept = r.scores[-1][0], min(s for _, s in r.scores)
        ran += last
        cells = []
        for p in patiences:
            rep = replay(r.scores, p, min_delta)
            saved[p] += last - rep.stop
            worst[p] = max(worst[p], rep.kept / kept - 1)
            cells.append(f"stops at {rep.stop}, keeps {rep.kept:.4f} ({rep.kept / kept - 1:+.2%})")
        lines.append(f"| {r.steps} | {last} | {kept:.4f} | " + " | ".join(cells) + " |")
    for p in patiences:
        share = saved[p] / ran if ran else 0.0
        lines.append(
            f"- patience {p}: {saved[p]:,} of {ran:,} iterations saved ({share:.0%}); "
            f"kept score at most {worst[p]:+.2%} above the run's"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.round_stop", description=__doc__)
    ap.add_argument("logs", nargs="+", type=Path, help="a chain's log.jsonl")
    ap.add_argument("--patience", default="2,3,4", help="comma-separated (default 2,3,4)")
    ap.add_argument("--min-delta", type=float, default=0.0025, help="the full preset's 0.0025")
    ap.add_argument("--lam", type=float, default=None, help="a lambda sweep's log: this lambda")
    args = ap.parse_args(argv)
    patiences = [int(p) for p in args.patience.split(",") if p]
    for log in args.logs:
        try:
            print("\n".join(table(log, patiences, args.min_delta, args.lam)), end="\n\n")
        except ValueError as err:
            print(err, file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
