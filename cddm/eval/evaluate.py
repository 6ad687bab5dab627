"""Best-of-N evaluation of a checkpoint (``cddm evaluate``).

For each step count K and each sampling seed, every window is sampled N times
with K-step DDIM; minADE_N / minFDE_N (community convention: minimum over
samples taken separately) and the joint FDE (FDE of the min-ADE sample) are
averaged over windows, then mean and spread are reported over seeds, beside
``window_se``: the standard error of a seed's mean over the windows evaluated (its
mean over seeds), which more seeds do not shrink. No dataset-specific rescaling;
the model is in eval mode (dropout off).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from cddm.data import nuscenes
from cddm.data.features import collate
from cddm.data.windows import WindowSet, load_windows
from cddm.eval.machine import describe
from cddm.eval.metrics import best_of_n
from cddm.eval.paired import PAIRED_METRICS, save_window_errors
from cddm.eval.progress import Partial, Progress, card_digest, fingerprint, windows_digest
from cddm.model import fused
from cddm.model.trajectory import TrajectoryModel, feature_args
from cddm.store import checkpoint

METRICS = ("min_ade", "min_fde", "joint_fde")


def val_subset(val: WindowSet, count: int, seed: int) -> np.ndarray:
    """A fixed, seeded subset of the val windows used for checkpoint selection."""
    rng = np.random.default_rng(seed + 7919)  # independent of the training stream
    n = len(val)
    return np.sort(rng.choice(n, size=min(count, n), replace=False))


PRECISIONS: Final = ("fp32", "bf16", "auto")


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` multiplies bf16 matrices in hardware (a CPU with AMX or
    AVX512-BF16, or a CUDA GPU). Elsewhere torch emulates bf16, which was 10-50x
    slower than fp32 on an AVX2-only CPU here."""
    kind = torch.device(device).type
    if kind == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if kind != "cpu":
        return False
    # torch has no public query for the CPU's bf16 units; these two are its own checks.
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """``"auto"`` -> bf16 where it is native on ``device``, else fp32; others unchanged."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


def autocast(precision: str, device: torch.device | str = "cpu") -> torch.autocast:
    """fp32 (exact) or bf16 autocast on ``device`` (``"auto"``: see :func:`resolve_precision`).

    On a CPU with AMX, bf16 runs the H=256 matmuls ~3x faster; its effect on
    the metrics is measured in docs/results.md. Noise, dynamics and metrics
    stay fp32."""
    resolved = resolve_precision(precision, device)
    kind = torch.device(device).type
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=resolved == "bf16")


EVAL_SAMPLERS: Final = ("auto", "fused", "torch")
# the widest denoiser the fused sampler takes on any thread count under "auto": at H = 64
# one thread of it beat one of torch 2.4x (scripts/bench_eval.py), more than a second
# thread gives torch
FUSED_MAX_HIDDEN: Final = 64


def eval_sampler(model: TrajectoryModel, precision: str = "fp32", sampler: str = "auto") -> str:
    """The sampler an evaluation of ``model`` runs: ``"fused"`` (the native K-step loop
    of :class:`cddm.model.fused.FusedPlan`, the served path) or ``"torch"``
    (``TrajectoryModel.sample``). ``"auto"``: fused on the CPU in fp32 where the native
    module supports the model, and for a denoiser wider than H = ``FUSED_MAX_HIDDEN``
    only on one torch thread (the native loop runs on one; torch's products use them
    all, and at H = 256 fused was only 1.5x one thread of torch), else torch. Both
    compute the same samples from the same noise, to ~1e-6 m in positions
    (``tests/test_eval_sampler.py``); one thread each, fused was 2.4-4.9x faster at the
    students' val checks (``scripts/bench_eval.py``, docs/results.md "Val checks
    through the fused sampler"). ``"fused"`` where it cannot run is refused naming
    why."""
    if sampler not in EVAL_SAMPLERS:
        raise ValueError(f"sampler must be one of {EVAL_SAMPLERS}, got {sampler!r}")
    if sampler == "torch":
        return "torch"
    device = next(model.parameters()).device
    why = fused.unsupported(model)
    if why is None and device.type != "cpu":
        why = f"the model is on {device}"
    if why is None and resolve_precision(precision, device) != "fp32":
        why = f"precision {precision} is not fp32 on {device}"
    if why is not None:
        if sampler == "fused":
            raise ValueError(f"sampler fused: {why}")
        return "torch"
    wide = model.denoiser.config.hidden > FUSED_MAX_HIDDEN
    if sampler == "auto" and wide and torch.get_num_threads() > 1:
        return "torch"
    return "fused"


@torch.no_grad()
def evaluate_windows(
    model: TrajectoryModel,
    ws: WindowSet,
    idx: np.ndarray,
    *,
    num_samples: int,
    steps: int,
    seed: int,
    batch_size: int = 256,
    precision: str = "fp32",
    resume: Partial | None = None,
    on_batch: Callable[[Partial], None] | None = None,
    sampler: str = "auto",
) -> dict[str, float]:
    """Mean best-of-N errors (metres) of ``model`` on windows ``idx`` (no rotation),
    on the device the model is on (noise drawn on the CPU: the same on every device),
    sampled by :func:`eval_sampler`'s choice (the same numbers either way).

    ``resume`` continues from the batches a stopped evaluation did (the same numbers
    as an uninterrupted one); ``on_batch`` gets the progress after every batch."""
    model.eval()
    device = next(model.parameters()).device
    plan = fused.FusedPlan(model) if eval_sampler(model, precision, sampler) == "fused" else None
    gen = torch.Generator().manual_seed(seed)
    ade, fde, joint = [], [], []
    first, seconds = 0, 0.0
    if resume is not None:
        first, seconds = resume.windows, resume.seconds
        if first != len(idx) and first % batch_size:
            raise ValueError(f"progress of {first} windows is not whole batches of {batch_size}")
        gen.set_state(resume.generator)
        ade, fde, joint = [resume.min_ade], [resume.min_fde], [resume.joint_fde]
    for start in range(first, len(idx), batch_size):
        t0 = time.perf_counter()
        batch = collate(
            ws,
            idx[start : start + batch_size],
            rotate=False,
            generator=None,
            **feature_args(model.config),
        )
        batch = batch.to(device)
        if plan is not None:  # the noise model.sample draws, in the same order
            shape = (batch.hist.shape[0], num_samples, model.config.horizon, 2)
            pred = plan.sample(batch, steps=steps, noise=torch.randn(shape, generator=gen))
        else:
            with autocast(precision, device):
                pred = model.sample(batch, num_samples=num_samples, steps=steps, generator=gen)
        res = best_of_n(pred, batch.fut_pos)
        ade.append(res.min_ade.cpu())
        fde.append(res.min_fde.cpu())
        joint.append(res.joint_fde.cpu())
        seconds += time.perf_counter() - t0
        if on_batch is not None:
            done = (torch.cat(ade), torch.cat(fde), torch.cat(joint))
            on_batch(Partial(*done, generator=gen.get_state(), seconds=seconds))
    return {
        "min_ade": float(torch.cat(ade).mean()),
        "min_fde": float(torch.cat(fde).mean()),
        "joint_fde": float(torch.cat(joint).mean()),
    }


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


def load_eval_windows(root: Path, dataset: str, scene: str, split: str) -> WindowSet:
    """The windows a model is evaluated on: ETH-UCY's full windows of ``scene``, or
    the official nuScenes prediction samples of ``split`` (the benchmark's ``test``)
    with all 8 observed and 6 future steps (``scene`` is then ignored)."""
    if dataset == "nuscenes":
        return nuscenes.load_windows(root, split, samples_only=True)
    if dataset != "eth_ucy":
        raise ValueError(f"unknown dataset {dataset!r} (eth_ucy or nuscenes)")
    return load_windows(root, scene, split, full_only=True)


class _Saver:
    """Saves each batch's progress of one (K, seed) and keeps its sampling time."""

    def __init__(self, progress: Progress | None, k: int, seed: int, start: Partial | None) -> None:
        self.progress, self.k, self.seed = progress, k, seed
        self.last = start  # after the last batch: every window's errors
        self.seconds = 0.0 if start is None else start.seconds

    def __call__(self, part: Partial) -> None:
        self.last, self.seconds = part, part.seconds
        if self.progress is not None:
            self.progress.save(self.k, self.seed, part)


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
    device: str = "cpu",
    sampler: str = "auto",
    progress_dir: Path | None = None,
    windows_out: Path | None = None,
) -> dict[str, Any]:
    """Evaluate one checkpoint; returns a JSON-ready dict.

    With ``progress_dir``, every batch's progress is saved there and a rerun continues
    from it (see :mod:`cddm.eval.progress`); the caller removes it once done. With
    ``windows_out``, the per-window errors are written there for paired comparisons
    (:mod:`cddm.eval.paired`)."""
    model, card = checkpoint.load_checkpoint(ckpt)
    model.to(device)
    chosen = eval_sampler(model, precision, sampler)  # refused before any work
    dataset = str((card.data or {}).get("dataset", "eth_ucy"))
    ws = load_eval_windows(data_root, dataset, scene, split)
    idx = window_subset(ws, max_windows)
    progress = None
    if progress_dir is not None:
        data = [ws.hist[idx], ws.hist_mask[idx], ws.fut[idx]]
        for w in idx:  # each window's neighbours, in order
            lo, hi = int(ws.nbr_offsets[w]), int(ws.nbr_offsets[w + 1])
            data.extend((ws.nbr_hist[lo:hi], ws.nbr_mask[lo:hi]))
        settings = fingerprint(
            weights_sha256=card.weights_sha256,
            card_sha256=card_digest(card.to_dict()),
            data_sha256=windows_digest(data),
            dataset=dataset,
            scene=scene,
            split=split,
            idx=idx,
            num_samples=num_samples,
            batch_size=batch_size,
            precision=resolve_precision(precision, device),
            device=device,
        )
        progress = Progress(progress_dir, settings)
        progress.check(steps, seeds)  # all of it now, not when its (K, seed) comes up
    results: dict[str, Any] = {}
    resumed: list[dict[str, int]] = []
    per_window: dict[tuple[int, int], dict[str, torch.Tensor]] = {}
    t0 = time.perf_counter()
    for k in steps:
        per_seed: dict[str, list[float]] = {m: [] for m in METRICS}
        window_se: dict[str, list[float]] = {m: [] for m in METRICS}
        seconds = 0.0
        for seed in seeds:
            start = None if progress is None else progress.load(k, seed)
            saver = _Saver(progress, k, seed, start)
            if start is not None:
                resumed.append({"k": k, "seed": seed, "windows": start.windows})
            res = evaluate_windows(
                model,
                ws,
                idx,
                num_samples=num_samples,
                steps=k,
                seed=seed,
                batch_size=batch_size,
                precision=precision,
                resume=start,
                on_batch=saver,
                sampler=sampler,
            )
            seconds += saver.seconds
            if saver.last is not None:
                per_window[(k, seed)] = {m: getattr(saver.last, m) for m in PAIRED_METRICS}
            for m in METRICS:
                per_seed[m].append(res[m])
                if saver.last is not None and saver.last.windows > 1:
                    errors = getattr(saver.last, m)
                    window_se[m].append(float(errors.std() / errors.numel() ** 0.5))
        results[str(k)] = {m: summarise(v) for m, v in per_seed.items()}
        for m, se in window_se.items():  # which windows were drawn: more seeds do not shrink it
            if se:
                results[str(k)][m]["window_se"] = statistics.fmean(se)
        results[str(k)]["seconds"] = seconds  # sampling time, summed over restarts
    if windows_out is not None:
        save_window_errors(windows_out, idx, per_window)
    return {
        "checkpoint": {
            "path": str(ckpt),
            "hidden": card.hidden,
            "role": card.role,
            "train_steps": card.steps,
            "epoch": card.epoch,
            "parameters": card.parameters,
            "weights_sha256": card.weights_sha256,
            "data": card.data,
        },
        "dataset": dataset,
        "scene": scene,
        "split": split,
        "num_samples": num_samples,
        "seeds": seeds,
        "precision": resolve_precision(precision, device),  # what ran ("auto" resolved)
        "sampler": chosen,
        "windows_total": len(ws),
        "windows_evaluated": len(idx),
        "subset": "all" if len(idx) == len(ws) else f"first {len(idx)} of a seed-0 permutation",
        "results": results,
        "seconds": time.perf_counter() - t0,  # this process's wall time
        "resumed": resumed,  # the (K, seed) continued from saved progress, and from where
        # where this process ran (a resumed evaluation's earlier parts may have run elsewhere)
        "machine": describe(),
    }
