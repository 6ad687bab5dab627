"""Does a distillation round still improve after its first few hundred iterations?

The `full` preset ended a round after 5 val scores (every 100 iterations, on the round's
256-window selection subset) without a 0.25% gain (3 since this script's results). Those
scores move by about 0.5-1% from check to check with no trend once a round has run ~200
iterations (the nuScenes CPD chain's first rounds), so a round may run on because one
score dipped by chance.
This runs one round (the teacher's K -> K/2): progressive distillation (the student
started from the teacher: the round recipe CPD shares, at a fraction of its cost) or,
with ``--method cpd --student``, a CPD round with its co-distilled teacher, for
``--iterations`` with no stop, keeps the EMA student at every check, and scores each
twice: on the selection subset (what the stop rule sees) and on ``--windows`` other val
windows with ``--seeds`` sampling seeds (an estimate of the student's real quality).
If the second stays flat after some iteration, the iterations after it buy nothing.

The rule, fixed before the CPD round's result: the `full` preset's round patience goes
from 5 to 3 for the chains not started yet if, in every round run here (the last and a
middle PD round of the pedestrians' chain, the second CPD round of the nuScenes chain),
the estimate of the student that patience 3 keeps is no more than 0.5% (or one seed
spread, if larger) above the one patience 5 keeps; otherwise it stays at 5.
val only; the test split is never read. One torch thread:

    CDDM_DATA_ROOT=... OMP_NUM_THREADS=1 python scripts/round_length.py \\
        --teacher runs/round_schedule/cap4000/round05-k4/student \\
        --out results/full/round_length/pd-k2.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from cddm.eval.evaluate import evaluate_windows, val_subset
from cddm.eval.machine import describe
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.training.data import load_training_data
from cddm.training.distill import PRESETS, distill_round, frozen_copy, trainable_copy


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--teacher", type=Path, required=True, help="a checkpoint (K steps)")
    ap.add_argument("--method", choices=("pd", "cpd"), default="pd")
    ap.add_argument(
        "--student", type=Path, help="cpd: the small model (PD starts from the teacher)"
    )
    ap.add_argument("--lam", type=float, default=None, help="cpd: lambda (default 0.5)")
    ap.add_argument("--dataset", default="eth_ucy")
    ap.add_argument("--scene", default="all")
    ap.add_argument("--preset", default="full")
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--every", type=int, help="iterations between checks (the preset's)")
    ap.add_argument("--windows", type=int, default=1024, help="val windows of the estimate")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    env = "CDDM_NUSCENES_ROOT" if args.dataset == "nuscenes" else "CDDM_DATA_ROOT"
    data = load_training_data(Path(os.environ[env]), args.scene, args.dataset)
    teacher, card = checkpoint.load_checkpoint(args.teacher)
    k = card.steps // 2
    base = PRESETS[args.preset]
    every = args.every or base.val_every or 100
    if args.iterations % every or args.iterations < 2 * every:
        ap.error("--iterations must be a multiple of the checks' spacing, two of them at least")
    # no stop before --iterations: no score after the first is a gain (min_delta 0.999),
    # and the patience runs out exactly there; the rate decays over the preset's cap, as
    # in a chain
    if (args.method == "cpd") != (args.student is not None):
        ap.error("--student goes with --method cpd (and cpd needs it)")
    student = checkpoint.load_checkpoint(args.student)[0] if args.student else teacher
    lam = 0.0 if args.method == "pd" else (0.5 if args.lam is None else args.lam)
    cfg = replace(
        base,
        method=args.method,
        lam=lam,
        target="exact",
        val_every=every,
        iterations=max(base.iterations, args.iterations),
        round_patience=args.iterations // every - 1,
        round_min_delta=0.999,
    )
    torch.manual_seed(cfg.seed)
    val = data.val
    select = val_subset(val, cfg.val_windows, cfg.seed + 1)  # the chain's selection subset
    rest = np.setdiff1d(np.arange(len(val)), select)
    other = np.sort(
        np.random.default_rng(12345).choice(rest, min(args.windows, len(rest)), replace=False)
    )
    kept: list[tuple[int, dict[str, torch.Tensor], float]] = []

    def score(model: TrajectoryModel) -> float:
        res = evaluate_windows(
            model,
            val,
            select,
            num_samples=cfg.val_samples,
            steps=k,
            seed=cfg.seed,
            precision="fp32",
        )
        value = res["min_ade"] + res["min_fde"]
        state = {n: t.detach().clone() for n, t in model.state_dict().items()}
        kept.append(((len(kept) + 1) * every, state, value))
        print(f"iteration {(len(kept)) * every}: selection score {value:.4f}", flush=True)
        return value

    t0 = time.perf_counter()
    distill_round(
        cfg,
        teacher=frozen_copy(teacher),
        student=trainable_copy(student, "standard"),
        # cpd: the teacher's copy co-distilled beside the student, as in a chain's round
        accelerate=trainable_copy(teacher, "standard") if args.method == "cpd" else None,
        student_steps=k,
        train_set=data.train,
        gen=torch.Generator().manual_seed(cfg.seed),
        score=score,
    )
    train_s = time.perf_counter() - t0
    model = trainable_copy(student, "standard").eval()  # the EMA student's form
    rows = []
    for it, state, sel in kept:
        model.load_state_dict(state)
        runs = [
            evaluate_windows(
                model, val, other, num_samples=cfg.val_samples, steps=k, seed=s, precision="fp32"
            )
            for s in range(args.seeds)
        ]
        per_seed = [r["min_ade"] + r["min_fde"] for r in runs]
        rows.append(
            {
                "iteration": it,
                "selection_score": sel,
                "estimate_score": float(np.mean(per_seed)),
                "estimate_sd": float(np.std(per_seed)),
                "min_ade": float(np.mean([r["min_ade"] for r in runs])),
                "min_fde": float(np.mean([r["min_fde"] for r in runs])),
            }
        )
        print(f"iteration {it}: estimate {rows[-1]['estimate_score']:.4f}", flush=True)
    result = {
        "teacher": str(args.teacher),
        "student": str(args.student or args.teacher),
        "method": args.method,
        "lam": lam,
        "dataset": args.dataset,
        "scene": args.scene,
        "steps": k,
        "preset": args.preset,
        "iterations": args.iterations,
        "every": every,
        # the preset's stop rule, which the report replays beside shorter patiences
        "stop_rule": {
            "round_patience": base.round_patience,
            "round_min_delta": base.round_min_delta,
        },
        "selection_windows": len(select),
        "estimate_windows": len(other),
        "seeds": args.seeds,
        "train_seconds": train_s,
        "wall_seconds": time.perf_counter() - t0,
        "threads": torch.get_num_threads(),
        "machine": describe(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
