"""Sample spread against best-of-N error of the distilled students at K=4 and 2.

Tests the hypothesis that the data-regularisation term (its minimiser is the
posterior mean) shrinks the spread of the few-step student's samples, which
min-of-20 errors punish. One seed, a fixed subset of windows, the same for every
model; rendered by `python -m tools.report`.

    # the `cpu` preset's ETH runs (runs/cpu, runs/distill), on test:
    CDDM_DATA_ROOT=... python scripts/sample_spread.py [--scene eth] [--max-windows 128]
    # a `full` preset scene (runs/full/<scene>: its PD chain, CPD chain and lambda
    # sweeps), on val by default (a diagnostic beside the val choice, test unread):
    CDDM_NUSCENES_ROOT=... python scripts/sample_spread.py --layout full --scene nuscenes

Writes results/cpu/<scene>/distill/spread.json or results/full/<scene>/spread-<split>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tools/: run from a checkout

from cddm.data.features import collate
from cddm.eval.evaluate import autocast, load_eval_windows, window_subset
from cddm.eval.machine import describe
from cddm.eval.metrics import best_of_n, displacement, endpoint_spread
from cddm.model.trajectory import feature_args
from cddm.store import checkpoint
from tools.rounds import RoundError, round_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def _round(run: Path, k: int, role: str) -> Path | None:
    """The run's finished round whose card says K steps (never a directory name)."""
    try:
        return round_checkpoint(run, role, k)
    except RoundError:
        return None


Candidate = tuple[str, int, Path | None, str]
SWEEP_LAMS = (0.0, 0.25, 0.5, 0.75)  # scripts/run_val_sweep.sh's


def candidates(root: Path, scene: str) -> list[Candidate]:
    """(label, K, checkpoint, precision) of every model compared: the `cpu` layout
    (``root/cpu/<scene>`` pretrained, ``root/distill/<scene>`` distilled)."""
    pre, runs = root / "cpu" / scene, root / "distill" / scene
    out: list[tuple[str, int, Path | None, str]] = [
        ("Baseline H=256", 128, pre / "teacher/best", "bf16"),
        ("DDIM H=16", 128, pre / "student/best", "fp32"),
    ]
    for k in (4, 2):
        out += [
            ("Baseline H=256", k, _round(runs / "cpd-exact", k, "teacher"), "bf16"),
            ("DDIM H=16", k, pre / "student/best", "fp32"),
            ("PD H=16", k, _round(runs / "pd-exact", k, "student"), "fp32"),
            ("CDDM lambda=0", k, _round(runs / "abl-no-data-reg", k, "student"), "fp32"),
            ("CDDM lambda=0.25", k, _round(runs / "cpd-exact-lam0.25", k, "student"), "fp32"),
            ("CDDM lambda=0.5", k, _round(runs / "cpd-exact", k, "student"), "fp32"),
            ("CDDM lambda=0.75", k, _round(runs / "cpd-exact-lam0.75", k, "student"), "fp32"),
            ("CDDM paper target", k, _round(runs / "cpd-paper", k, "student"), "fp32"),
        ]
    return out


def full_candidates(run: Path) -> list[Candidate]:
    """The `full` layout (``runs/full/<scene>``): the pretrained pair, the PD chain, the
    co-distilled CPD chain and every lambda of both targets' sweeps on its teachers."""
    out: list[Candidate] = [
        ("Baseline H=256", 128, run / "teacher/best", "auto"),
        ("DDIM H=16", 128, run / "student/best", "fp32"),
    ]
    for k in (4, 2):
        out += [
            ("Baseline H=256", k, _round(run / "cpd-exact", k, "teacher"), "auto"),
            ("DDIM H=16", k, run / "student/best", "fp32"),
            ("PD H=16", k, _round(run / "pd-exact", k, "student"), "fp32"),
            ("CDDM chain lambda=0.5", k, _round(run / "cpd-exact", k, "student"), "fp32"),
        ]
        for target, prefix in (("exact", "CDDM"), ("paper", "CDDM paper target")):
            for lam in SWEEP_LAMS:
                sweep = run / f"sweep-{target}" / f"lam{lam:g}"
                out.append((f"{prefix} lambda={lam:g}", k, _round(sweep, k, "student"), "fp32"))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--layout", choices=("cpu", "full"), default="cpu")
    ap.add_argument("--scene", default="eth", help="an ETH-UCY scene, or nuscenes (full)")
    ap.add_argument("--split", default=None, help="test (cpu) or val (full) by default")
    ap.add_argument("--max-windows", type=int, default=128)
    ap.add_argument("--num-samples", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", type=Path, default=ROOT / "runs", help="where the runs are")
    ap.add_argument("--results", type=Path, default=ROOT / "results")
    args = ap.parse_args(argv)
    split = args.split or ("test" if args.layout == "cpu" else "val")
    dataset = "nuscenes" if args.scene == "nuscenes" else "eth_ucy"
    env = "CDDM_NUSCENES_ROOT" if dataset == "nuscenes" else "CDDM_DATA_ROOT"
    if not os.environ.get(env):
        ap.error(f"set {env} to the {dataset} data root")
    ws = load_eval_windows(Path(os.environ[env]), dataset, args.scene, split)
    idx = window_subset(ws, args.max_windows)
    if args.layout == "cpu":
        models = candidates(args.runs, args.scene)
        out = args.results / "cpu" / args.scene / "distill" / "spread.json"
    else:
        models = full_candidates(args.runs / "full" / args.scene)
        out = args.results / "full" / args.scene / f"spread-{split}.json"
    rows = []
    for label, k, ck, precision in models:
        if ck is None or not ck.is_dir():
            print(f"skip {label} K={k}: no checkpoint")
            continue
        t0 = time.perf_counter()
        model, _ = checkpoint.load_checkpoint(ck)
        model.eval()
        batch = collate(ws, idx, rotate=False, generator=None, **feature_args(model.config))
        gen = torch.Generator().manual_seed(args.seed)
        with torch.no_grad(), autocast(precision):
            pred = model.sample(batch, num_samples=args.num_samples, steps=k, generator=gen)
        pred = pred.float()
        res = best_of_n(pred, batch.fut_pos)
        row = {
            "label": label,
            "steps": k,
            "checkpoint": _shown(ck),
            "precision": precision,
            "min_ade": float(res.min_ade.mean()),
            "min_fde": float(res.min_fde.mean()),
            "mean_ade": float(displacement(pred, batch.fut_pos).mean()),
            "endpoint_spread": float(endpoint_spread(pred).mean()),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "scene": args.scene,
                "layout": args.layout,
                "split": split,
                "windows_evaluated": len(idx),
                "windows_total": len(ws),
                "num_samples": args.num_samples,
                "seed": args.seed,
                "machine": describe(),
                "rows": rows,
            },
            indent=1,
        )
    )
    print(f"wrote {_shown(out)}")
    return 0


def _shown(path: Path) -> str:
    """A path relative to the checkout where it is inside it (never a machine's root)."""
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return path.name


if __name__ == "__main__":
    sys.exit(main())
