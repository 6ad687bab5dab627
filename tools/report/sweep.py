"""CPD's configuration chosen on val, by a rule fixed before any sweep result exists.

The rule: among target in {exact, paper} x lambda in {0, 0.25, 0.5, 0.75}, the
configuration with the lowest **val** minFDE20 at K = 2, averaged over the five
leave-one-out scenes (each scene's val split holds its training scenes); a tie
(to 1 mm) goes to the lower minADE20, then to the smaller lambda. Only complete
configurations (all five scenes evaluated) take part. The test split plays no
part; the chosen configuration is then evaluated on test once.

Sweep results are ``cddm evaluate --split val --manifest ... --run sweep-<target>-lam<lambda>``
entries (``scripts/run_val_sweep.sh``).
"""

from __future__ import annotations

import statistics
import sys
from dataclasses import dataclass

from cddm.data.ethucy import SCENES
from tools.report.index import ResultIndex

TARGETS = ("exact", "paper")
LAMBDAS = (0.0, 0.25, 0.5, 0.75)
CHOICE_STEPS = 2
TIE_M = 1e-3


def run_name(target: str, lam: float) -> str:
    return f"sweep-{target}-lam{lam:g}"


@dataclass(frozen=True)
class Candidate:
    target: str
    lam: float
    val_ade: float  # five-scene average, metres
    val_fde: float


def candidates(idx: ResultIndex, steps: int = CHOICE_STEPS) -> list[Candidate]:
    """Every configuration whose val result exists for all five scenes at ``steps``."""
    out = []
    for target in TARGETS:
        for lam in LAMBDAS:
            cells = [idx.metric(run_name(target, lam), s, steps, split="val") for s in SCENES]
            if any(c is None for c in cells):
                continue
            ade = statistics.fmean(c[0]["mean"] for c in cells if c is not None)
            fde = statistics.fmean(c[1]["mean"] for c in cells if c is not None)
            out.append(Candidate(target, lam, ade, fde))
    return out


def choose(cands: list[Candidate]) -> Candidate | None:
    """The rule of the module docstring."""
    if not cands:
        return None
    best_fde = min(c.val_fde for c in cands)
    tied = [c for c in cands if c.val_fde <= best_fde + TIE_M]
    return min(tied, key=lambda c: (c.val_ade, c.lam))


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.report.sweep RESULTS``: print the chosen ``TARGET<TAB>LAMBDA``
    once every configuration has its five val results (exit 1 until then), for the
    drivers that evaluate the choice on test and publish it."""
    import argparse
    from pathlib import Path

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("results", type=Path, help="a results directory with a manifest.jsonl")
    args = ap.parse_args(argv)
    cands = candidates(ResultIndex.open(args.results))
    want = len(TARGETS) * len(LAMBDAS)
    if len(cands) < want:
        print(f"{len(cands)} of {want} configurations have all five val results", file=sys.stderr)
        return 1
    best = choose(cands)
    assert best is not None
    print(f"{best.target}\t{best.lam:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
