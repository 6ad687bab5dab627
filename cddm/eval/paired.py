"""Per-window errors of an evaluation, and paired differences between two of them.

Best-of-N errors have heavy tails (on the nuScenes test samples the per-window
minFDE20 of the H=256 teacher has a standard deviation of about 1.2 m), so the mean
over a few thousand windows moves by several centimetres with the windows drawn.
Two models evaluated on the same windows with the same sampling seeds differ far
less from draw to draw than either mean does: the difference of their per-window
errors, averaged over seeds, has its own, smaller, standard error. ``cddm evaluate
--out X.json`` keeps the per-window errors in ``X.windows.safetensors``;
:func:`paired_difference` compares two such files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cddm.eval.progress import read_tensors, write_tensors

PAIRED_METRICS = ("min_ade", "min_fde")
_SUFFIX = ".windows.safetensors"


def windows_path(result: Path) -> Path:
    """Where the per-window errors of the result file ``result`` (``X.json``) lie."""
    return result.with_name(result.stem + _SUFFIX)


def _key(k: int, seed: int, metric: str) -> str:
    return f"k{k}/seed{seed}/{metric}"


def save_window_errors(
    path: Path, idx: np.ndarray, errors: dict[tuple[int, int], dict[str, torch.Tensor]]
) -> None:
    """Write the window indices ``idx`` and, per (K, seed), each paired metric's
    per-window errors (in the order of ``idx``)."""
    tensors = {"windows": torch.from_numpy(np.ascontiguousarray(idx, np.int64))}
    for (k, seed), per_metric in errors.items():
        for m in PAIRED_METRICS:
            # a copy: safetensors refuses tensors that share storage (two metrics that are
            # views of one array, or the same tensor twice)
            e = per_metric[m].detach().to(torch.float32, copy=True).contiguous()
            if e.numel() != len(idx):
                raise ValueError(f"K={k} seed {seed}: {e.numel()} errors for {len(idx)} windows")
            tensors[_key(k, seed, m)] = e
    write_tensors(path, tensors, {"k_seed": [list(p) for p in sorted(errors)]})


@dataclass(frozen=True)
class WindowErrors:
    windows: np.ndarray  # the evaluated windows' indices into the split's window set
    errors: dict[tuple[int, int, str], torch.Tensor]  # (K, seed, metric) -> per window

    def seeds(self, k: int) -> list[int]:
        return sorted({s for kk, s, _ in self.errors if kk == k})


def load_window_errors(path: Path) -> WindowErrors:
    tensors, meta = read_tensors(path)
    pairs = [(k, seed, m) for k, seed in meta["k_seed"] for m in PAIRED_METRICS]
    errors = {(k, seed, m): tensors[_key(k, seed, m)] for k, seed, m in pairs}
    return WindowErrors(tensors["windows"].numpy(), errors)


@dataclass(frozen=True)
class Paired:
    """Mean over windows of (A - B), each window's difference averaged over the shared
    seeds, and the standard error of that mean over the windows (metres)."""

    difference: float
    se: float
    windows: int
    seeds: int


def paired_difference(a: WindowErrors, k_a: int, b: WindowErrors, k_b: int, metric: str) -> Paired:
    """A at ``k_a`` minus B at ``k_b`` on ``metric``, over the same windows and seeds;
    a ValueError if they were not evaluated on the same windows or share no seed."""
    if metric not in PAIRED_METRICS:
        raise ValueError(f"metric must be one of {PAIRED_METRICS}, got {metric!r}")
    if not np.array_equal(a.windows, b.windows):
        raise ValueError("the two evaluations were not made on the same windows")
    seeds = sorted(set(a.seeds(k_a)) & set(b.seeds(k_b)))
    if not seeds:
        raise ValueError(f"no sampling seed is shared by K={k_a} and K={k_b}")
    diff = torch.stack(
        [a.errors[(k_a, s, metric)] - b.errors[(k_b, s, metric)] for s in seeds]
    ).mean(0)
    n = diff.numel()
    se = float(diff.std() / n**0.5) if n > 1 else float("nan")
    return Paired(float(diff.mean()), se, n, len(seeds))


def mean_of_independent(parts: list[Paired]) -> Paired:
    """The mean of paired differences over independent sets of windows (the scenes of a
    benchmark): its standard error is the root of the sum of theirs squared over their
    count; windows summed, seeds the fewest any part shares."""
    if not parts:
        raise ValueError("no paired differences to average")
    return Paired(
        sum(p.difference for p in parts) / len(parts),
        sum(p.se**2 for p in parts) ** 0.5 / len(parts),
        sum(p.windows for p in parts),
        min(p.seeds for p in parts),
    )
