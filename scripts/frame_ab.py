"""How should vehicles be seen and what should the diffusion model? The same short
nuScenes teacher run in the ``world`` frame (randomly rotated windows, the pedestrians'
recipe) or the ``heading`` frame (each window rotated so the ego's heading is +x), with
the future velocities or their deviation from constant velocity as the target, with or
without mirrored training windows (``--mirror``: a random half reflected left to right),
scored on val only.

One variant per call, so two can run side by side (one torch thread each):

    CDDM_NUSCENES_ROOT=... python scripts/frame_ab.py --frame world --target velocity &
    CDDM_NUSCENES_ROOT=... python scripts/frame_ab.py --frame heading --target cv-residual &
    CDDM_NUSCENES_ROOT=... python scripts/frame_ab.py --frame heading --target cv-residual --mirror
    # -> results/frame_ab/<frame>-<target>.json, shown by `python -m tools.report`

Both runs: the `full` preset's H=256 teacher (seed 0, same batches drawn), a short
schedule (``--epochs`` x ``--windows-per-epoch``), the best epoch by the preset's val
subset; then minADE20 / minFDE20 at K = 8 on a larger fixed val subset, another seeded
draw than the selection subset (``--eval-windows``, the same windows for every run; the
two draws may share windows, both of val). Test is never read.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import torch

from cddm.data import nuscenes
from cddm.data.features import FRAMES
from cddm.eval.evaluate import evaluate_windows, val_subset
from cddm.eval.machine import describe
from cddm.eval.paired import save_window_errors, windows_path
from cddm.eval.progress import Partial
from cddm.store import checkpoint
from cddm.training.config import get_preset
from cddm.training.data import load_training_data
from cddm.training.pretrain import pretrain

ROOT = Path(__file__).resolve().parents[1]
EVAL_SEED = 1  # the selection subset is drawn with the training seed (0): another draw


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--frame", choices=FRAMES, required=True)
    ap.add_argument(
        "--target",
        choices=("velocity", "cv-residual"),
        default="velocity",
        help="the diffusion target: future velocities or their deviation from constant velocity",
    )
    ap.add_argument(
        "--mirror",
        action="store_true",
        help="reflect a random half of the training windows across the frame's x axis",
    )
    ap.add_argument("--data-root", default=None, help="default $CDDM_NUSCENES_ROOT")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--windows-per-epoch", type=int, default=16384)
    ap.add_argument("--eval-windows", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=8, help="DDIM steps of the final score")
    ap.add_argument("--preset", default="full")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "frame_ab")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "frame_ab")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    root = nuscenes.resolve_data_root(args.data_root)
    t0 = time.perf_counter()
    load_start = os.getloadavg()[0]  # what shared the machine: 1-minute load average
    data = load_training_data(root, "train", "nuscenes")
    residual = args.target == "cv-residual"
    model_data = {
        **data.model_data,
        "frame": args.frame,
        "cv_residual": residual,
        "standardisation": nuscenes.standardisation_from(data.train, cv_residual=residual),
    }
    cfg = replace(
        get_preset(args.preset).teacher,
        epochs=args.epochs,
        windows_per_epoch=args.windows_per_epoch,
        patience=None,
        mirror=args.mirror,
    )
    name = f"{args.frame}-{args.target}" + ("-mirror" if args.mirror else "")
    run = args.runs / name
    pretrain(
        cfg,
        role="teacher",
        train_set=data.train,
        val_set=data.val,
        out=run,
        data=data.info,
        preset=args.preset,
        progress=False,
        model_data=model_data,
    )
    train_seconds = time.perf_counter() - t0
    model, card = checkpoint.load_checkpoint(run / "best")
    if (model.config.frame, model.config.cv_residual) != (args.frame, residual):
        raise SystemExit(f"{run} holds a run of another frame or target; remove it first")
    idx = val_subset(data.val, args.eval_windows, EVAL_SEED)
    t1 = time.perf_counter()
    latest: list[Partial] = []  # the latest batch's progress: every window's errors so far

    def keep(p: Partial) -> None:
        latest[:] = [p]

    score = evaluate_windows(
        model,
        data.val,
        idx,
        num_samples=20,
        steps=args.steps,
        seed=0,
        on_batch=keep,
    )
    out = {
        "frame": args.frame,
        "target": args.target,
        "mirror": args.mirror,
        "standardisation": model.config.standardisation.to_dict(),
        "val": score,
        "eval_windows": len(idx),
        "eval_steps": args.steps,
        "best_epoch": card.epoch,
        "epochs": args.epochs,
        "windows_per_epoch": args.windows_per_epoch,
        "batch_size": cfg.batch_size,
        "preset": args.preset,
        "train_seconds": train_seconds,
        "eval_seconds": time.perf_counter() - t1,
        "threads": args.threads,
        "load_average": {"start": load_start, "end": os.getloadavg()[0]},
        "machine": describe(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    result = args.out / f"{name}.json"
    last = latest[0]
    # per-window errors, for paired differences between variants (cddm.eval.paired)
    save_window_errors(
        windows_path(result),
        idx,
        {(args.steps, 0): {"min_ade": last.min_ade, "min_fde": last.min_fde}},
    )
    result.write_text(json.dumps(out, indent=2) + "\n")
    print(
        json.dumps(
            {k: out[k] for k in ("frame", "target", "mirror", "val", "best_epoch", "train_seconds")}
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
