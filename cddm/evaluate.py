"""Best-of-N evaluation of a checkpoint (``cddm evaluate``).

For each step count K and each sampling seed, every window is sampled N times
with K-step DDIM; minADE_N / minFDE_N (community convention: minimum over
samples taken separately) and the joint FDE (FDE of the min-ADE sample) are
averaged over windows, then mean and spread are reported over seeds. No
dataset-specific rescaling; the model is in eval mode (dropout off).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from cddm import checkpoint
from cddm.data.windows import WindowSet, load_windows
from cddm.train import evaluate_windows

METRICS = ("min_ade", "min_fde", "joint_fde")


def window_subset(ws: WindowSet, max_windows: int | None, seed: int = 0) -> np.ndarray:
    """All windows, or the first ``max_windows`` of a fixed seeded permutation (sorted).

    Prefixes of one permutation nest: the 128-window subset used for the H=256
    model lies inside the 512-window subset used for H=16.
    """
    n = len(ws)
    if max_windows is None or max_windows >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).permutation(n)[:max_windows])


def summarise(values: list[float]) -> dict[str, Any]:
    return {
        "mean": statistics.fmean(values),
        "std": statistics.stdev(values) if len(values) > 1 else 0.0,
        "per_seed": values,
    }


def evaluate_checkpoint(
    ckpt: Path,
    *,
    data_root: Path,
    scene: str,
    split: str = "test",
    steps: list[int],
    seeds: list[int],
    num_samples: int = 20,
    max_windows: int | None = None,
    precision: str = "fp32",
    batch_size: int = 256,
) -> dict[str, Any]:
    """Evaluate one checkpoint; returns a JSON-ready dict."""
    model, card = checkpoint.load_checkpoint(ckpt)
    ws = load_windows(data_root, scene, split, full_only=True)
    idx = window_subset(ws, max_windows)
    results: dict[str, Any] = {}
    t0 = time.perf_counter()
    for k in steps:
        per_seed: dict[str, list[float]] = {m: [] for m in METRICS}
        tk = time.perf_counter()
        for seed in seeds:
            res = evaluate_windows(
                model,
                ws,
                idx,
                num_samples=num_samples,
                steps=k,
                seed=seed,
                batch_size=batch_size,
                precision=precision,
            )
            for m in METRICS:
                per_seed[m].append(res[m])
        results[str(k)] = {m: summarise(v) for m, v in per_seed.items()}
        results[str(k)]["seconds"] = time.perf_counter() - tk
    return {
        "checkpoint": {
            "path": str(ckpt),
            "hidden": card.get("hidden"),
            "role": card.get("role"),
            "train_steps": card.get("steps"),
            "epoch": card.get("epoch"),
            "parameters": card.get("parameters"),
            "weights_sha256": card.get("weights_sha256"),
            "data": card.get("data"),
        },
        "scene": scene,
        "split": split,
        "num_samples": num_samples,
        "seeds": seeds,
        "precision": precision,
        "windows_total": len(ws),
        "windows_evaluated": len(idx),
        "subset": "all" if len(idx) == len(ws) else f"first {len(idx)} of a seed-0 permutation",
        "results": results,
        "seconds": time.perf_counter() - t0,
    }
