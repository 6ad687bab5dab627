"""Sample spread against best-of-N error for the ETH distillation runs at K=4 and 2.

Tests the hypothesis that the data-regularisation term (its minimiser is the
posterior mean) shrinks the spread of the few-step student's samples, which
min-of-20 errors punish. One seed, a fixed subset of test windows; writes
results/cpu/<scene>/distill/spread.json, rendered by `python -m tools.report`.

    CDDM_DATA_ROOT=... python scripts/sample_spread.py [--scene eth] [--max-windows 128]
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
from cddm.data.windows import load_windows
from cddm.eval.evaluate import autocast, window_subset
from cddm.eval.metrics import best_of_n, displacement, endpoint_spread
from cddm.store import checkpoint
from tools.rounds import RoundError, round_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def _round(run: Path, k: int, role: str) -> Path | None:
    """The run's finished round whose card says K steps (never a directory name)."""
    try:
        return round_checkpoint(run, role, k)
    except RoundError:
        return None


def candidates(scene: str) -> list[tuple[str, int, Path | None, str]]:
    """(label, K, checkpoint, precision) of every model compared."""
    pre, runs = ROOT / "runs/cpu" / scene, ROOT / "runs/distill" / scene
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="eth")
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-windows", type=int, default=128)
    ap.add_argument("--num-samples", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    data_root = Path(os.environ.get("CDDM_DATA_ROOT", "data/eth_ucy"))
    ws = load_windows(data_root, args.scene, args.split, full_only=True)
    idx = window_subset(ws, args.max_windows)
    batch = collate(ws, idx, rotate=False, generator=None)
    rows = []
    for label, k, ck, precision in candidates(args.scene):
        if ck is None or not ck.is_dir():
            print(f"skip {label} K={k}: no checkpoint")
            continue
        t0 = time.perf_counter()
        model, _ = checkpoint.load_checkpoint(ck)
        model.eval()
        gen = torch.Generator().manual_seed(args.seed)
        with torch.no_grad(), autocast(precision):
            pred = model.sample(batch, num_samples=args.num_samples, steps=k, generator=gen)
        pred = pred.float()
        res = best_of_n(pred, batch.fut_pos)
        row = {
            "label": label,
            "steps": k,
            "checkpoint": str(ck.relative_to(ROOT)),
            "precision": precision,
            "min_ade": float(res.min_ade.mean()),
            "min_fde": float(res.min_fde.mean()),
            "mean_ade": float(displacement(pred, batch.fut_pos).mean()),
            "endpoint_spread": float(endpoint_spread(pred).mean()),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = ROOT / "results/cpu" / args.scene / "distill" / "spread.json"
    out.write_text(
        json.dumps(
            {
                "scene": args.scene,
                "split": args.split,
                "windows_evaluated": len(idx),
                "windows_total": len(ws),
                "num_samples": args.num_samples,
                "seed": args.seed,
                "rows": rows,
            },
            indent=1,
        )
    )
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
