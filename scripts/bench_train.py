"""Benchmark the training steps on this CPU, for "train at this CPU's real speed".

Reports; asserts nothing. Times, in seconds per batch at the ``cpu`` presets'
batch sizes (pretraining 256, CPD 128) on real ETH train windows:

* ``teacher``: one H=256 pretraining step (``cddm.training.pretrain._train_epoch``'s
  body: collate with random rotation, encoder + v-loss forward, ``Learner.step``);
* ``student``: one H=16 pretraining step on the teacher's frozen encoder;
* ``cpd``: one CPD iteration (``cddm.training.distill.distill_round``'s body:
  collate, frozen teacher encode, ``distillation_target`` = two H=256 forwards,
  H=16 student step, H=256 accelerated-teacher step), student steps K = 64.

for a set of variants built on the same code paths (``Learner``, ``v_loss``,
``distillation_target``; the model is never re-implemented), see ``VARIANTS``.
Variants run interleaved: R rounds, in each round every variant runs W warm
and M timed batches of each step kind in turn, so machine noise hits all of
them alike; the median is compared with ``eager-fp32`` of the same run.

Every variant sees the same windows, rotations, times and noise at batch k,
and the global RNG (dropout) is seeded per batch, so variants equivalent to
eager give the same loss; the loss of the first timed batch against eager's
at the same batch shows a broken variant. A variant whose batch takes more
than ``--slow-factor`` times eager's is measured once and then left out
("demoted"), which keeps bf16 affordable on a CPU without native bf16.
Other work on the cores is watched with a GEMM probe (``Guard``): the run
waits it out, and blocks measured while it ran are flagged and left out of
the medians where clean rounds exist.

FLOPs: one step of each kind counted by ``cddm.model.cost.flop_counter()`` with
forward AND backward under the counter (reported next to the forward count);
GFLOP/s = those model FLOPs / s per batch, against the machine's GEMM rate at
the teacher's shapes measured in the same run.

Usage: python scripts/bench_train.py [--threads 2] [--rounds 3] [--no-compile]
Writes results/bench_train.json and prints a markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import shutil
import signal
import statistics
import sys
import tempfile
import time
import types
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch._dynamo
import torch.nn.functional as F
from torch import Tensor
from torch.optim.lr_scheduler import LambdaLR

from cddm.data.ethucy import DATA_ROOT_ENV
from cddm.data.features import Batch, collate
from cddm.data.windows import WindowSet, load_windows
from cddm.diffusion import losses
from cddm.diffusion.target import distillation_target
from cddm.eval.machine import describe
from cddm.model import dropout, fused, trunk
from cddm.model.cost import flop_counter
from cddm.model.layers import EncoderLayer
from cddm.model.trajectory import TrajectoryModel
from cddm.training.config import PRESETS, TrainConfig, model_config
from cddm.training.distill import PRESETS as DISTILL_PRESETS
from cddm.training.distill import DistillConfig, make_learner, trainable_copy
from cddm.training.learner import Learner, OptimConfig, freeze, frozen_copy

REPO = Path(__file__).resolve().parents[1]
KINDS = ("teacher", "student", "cpd")
TOTAL_STEPS = 10_000  # learning-rate schedule length: ~constant lr over the benchmark
GEMM_SHAPES = ((3072, 512, 1536), (12288, 512, 1024))  # [M x K] @ [K x N]: qkv, ff at H=256
DATA_SEED = {"teacher": 10_000, "student": 20_000, "cpd": 30_000}
DROPOUT_SEED = 1_000

FwdCtx = Callable[[], AbstractContextManager[Any]]


@dataclass(frozen=True)
class Variant:
    name: str
    desc: str
    bf16: bool = False  # torch.autocast(cpu, bf16) around forward + loss
    compile: bool = False  # torch.compile of the denoisers' forward (module.compile())
    dropout: bool = True  # False: decoder and encoder dropout 0
    attn_dropout: bool = True  # False: only the attention-weight dropout off (SDPA flash path)
    batch_mult: int = 1  # batch size multiple (lr scaled linearly)
    pretensor: bool = False  # the epoch's collated tensors prepared up front
    cache_context: bool = False  # ... and the frozen encoder's context f too
    optimizer: str = "default"  # AdamW implementation: default (for-loop), foreach, fused
    flush_denormal: bool = False
    mask: str = "torch"  # dropout masks: torch's bernoulli_ or cddm.model.dropout's native
    native_context: bool = False  # the frozen encoder's f by cddm.model.fused.FrozenEncoder
    trunk: str = "torch"  # the small denoiser's layers in training: torch's or cddm.model.trunk
    student_fp32: bool = False  # CPD: bf16 for the large model's passes only, the student fp32
    kinds: tuple[str, ...] = KINDS


VARIANTS: tuple[Variant, ...] = (
    Variant("eager-fp32", "the training step before the native masks and context (torch's)"),
    Variant("native-dropout", "dropout masks from cddm.model.dropout (native)", mask="native"),
    Variant(
        "native-trunk",
        "native-dropout + the H=16 trunk forward and backward natively (cddm.model.trunk)",
        mask="native",
        trunk="native",
    ),
    Variant(
        "adopted",
        "native-trunk + the frozen encoder's f natively (fused.FrozenEncoder): training's step",
        mask="native",
        native_context=True,
        trunk="native",
    ),
    Variant("bf16-autocast", "torch.autocast cpu bf16 around forward + loss", bf16=True),
    Variant(
        "adopted-bf16",
        "adopted + torch.autocast cpu bf16 around forward + loss",
        bf16=True,
        mask="native",
        native_context=True,
        trunk="native",
    ),
    Variant(
        "adopted-large-bf16",
        "adopted + bf16 autocast for the large model's passes only (the frozen teacher's and "
        "the accelerated teacher's), the student fp32: the `full` preset's CPD iteration",
        bf16=True,
        mask="native",
        native_context=True,
        trunk="native",
        student_fp32=True,
        kinds=("cpd",),
    ),
    Variant("compile-bf16", "torch.compile(denoiser) + bf16 autocast", bf16=True, compile=True),
    Variant("compile-fp32", "torch.compile(denoiser), fp32", compile=True),
    Variant(
        "no-dropout", "decoder + encoder dropout 0 (upper bound of dropout's cost)", dropout=False
    ),
    Variant("bf16-no-dropout", "bf16 autocast, dropout 0", bf16=True, dropout=False),
    Variant(
        "no-attn-dropout",
        "attention-weight dropout 0 only (SDPA takes its flash kernel), other dropout kept",
        attn_dropout=False,
    ),
    Variant("batch-512", "2x batch (CPD: 256), lr x2; s per preset batch", batch_mult=2),
    Variant("pretensor-data", "epoch's collated tensors prepared up front", pretensor=True),
    Variant(
        "pretensor-context",
        "pretensor-data + the frozen encoder's context f precomputed",
        pretensor=True,
        cache_context=True,
        kinds=("student", "cpd"),
    ),
    Variant("adamw-foreach", "AdamW(foreach=True)", optimizer="foreach"),
    Variant("adamw-fused", "AdamW(fused=True)", optimizer="fused"),
    Variant("flush-denormal", "torch.set_flush_denormal(True)", flush_denormal=True),
    Variant(
        "combo-fp32",
        "pretensor(-context) + adamw-fused + no-attn-dropout",
        attn_dropout=False,
        pretensor=True,
        cache_context=True,
        optimizer="fused",
    ),
)


# -- data -------------------------------------------------------------------------------------


@dataclass
class Inputs:
    """Everything a step draws: the batch, times, noise (and a cached frozen context)."""

    batch: Batch
    t: Tensor
    eps: Tensor
    f: Tensor | None = None


@dataclass
class DataPlan:
    """Batch k of a step kind: the same windows, rotations, t and noise for every variant."""

    ws: WindowSet
    kind: str
    batch_size: int
    steps: int  # K of the time grid
    per_epoch: int  # windows per epoch (pretraining) or per round (CPD)
    order: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        gen = torch.Generator().manual_seed(DATA_SEED[self.kind])
        self.order = torch.randperm(len(self.ws), generator=gen).numpy()[: self.per_epoch]

    @property
    def batches_per_epoch(self) -> int:
        return max(1, self.per_epoch // self.batch_size)

    def indices(self, k: int, size: int, gen: torch.Generator) -> np.ndarray:
        if self.kind == "cpd":  # distill_round: windows drawn with replacement
            return torch.randint(0, len(self.ws), (size,), generator=gen).numpy()
        pos = np.arange(k * size, (k + 1) * size) % len(self.order)
        return self.order[pos]

    def inputs(self, k: int, mult: int = 1) -> Inputs:
        size = self.batch_size * mult
        gen = torch.Generator().manual_seed(DATA_SEED[self.kind] + 7919 * mult + k)
        idx = self.indices(k, size, gen)
        batch = collate(self.ws, idx, rotate=True, generator=gen)
        t = losses.discrete_times(size, self.steps, gen)
        eps = torch.randn(batch.fut_vel.shape, generator=gen)
        return Inputs(batch, t, eps)


def _load_conftest() -> Any:
    spec = importlib.util.spec_from_file_location("_cddm_conftest", REPO / "tests" / "conftest.py")
    if spec is None or spec.loader is None:
        raise RuntimeError("tests/conftest.py not found")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_train_windows(root: Path, tmp: Path) -> tuple[WindowSet, dict[str, Any]]:
    """ETH train windows, or the synthetic scene of tests/conftest.py when they are absent."""
    split = root / "eth" / "train"
    if split.is_dir() and any(split.glob("*.txt")):
        ws = load_windows(root, "eth", "train", full_only=False)
        return ws, {"source": "ETH-UCY eth/train (real)", "root": os.path.relpath(root, REPO)}
    synthetic = _load_conftest().write_synthetic_root(tmp / "eth_ucy")
    ws = load_windows(synthetic, "eth", "train", full_only=False)
    note = f"SYNTHETIC scene of tests/conftest.py: no ETH data under {os.path.relpath(root, REPO)}"
    return ws, {"source": note, "root": None}


# -- GEMM rate --------------------------------------------------------------------------------


def gemm_rate(m: int, k: int, n: int, dtype: torch.dtype) -> dict[str, Any]:
    """GFLOP/s of F.linear([m, k], W [n, k]) (what nn.Linear runs), ~1 s of repetitions."""
    x = torch.randn(m, k).to(dtype)
    w = torch.randn(n, k).to(dtype)
    t0 = time.perf_counter()
    F.linear(x, w)
    first = time.perf_counter() - t0
    reps = 0 if first > 1.0 else max(2, min(30, int(1.0 / max(first, 1e-4))))
    seconds = first
    if reps:
        t0 = time.perf_counter()
        for _ in range(reps):
            F.linear(x, w)
        seconds = (time.perf_counter() - t0) / reps
    gflops = 2.0 * m * k * n / seconds / 1e9
    name = str(dtype).replace("torch.", "")
    return {"shape": f"[{m}x{k}] @ [{k}x{n}]", "dtype": name, "gflops": gflops, "reps": reps}


# -- steps ------------------------------------------------------------------------------------


def _attention_without_dropout(self: EncoderLayer, x: Tensor) -> Tensor:
    """The layer's own ``_attention`` with the attention-weight dropout off (training only
    reads ``self.training`` for that dropout); the other dropouts stay on."""
    was = self.training
    self.training = False
    try:
        return EncoderLayer._attention(self, x)
    finally:
        self.training = was


def _swap_optimizer(learner: Learner[TrajectoryModel], kind: str) -> None:
    cfg = learner.cfg
    lr, wd = cfg.lr, cfg.weight_decay
    if kind == "foreach":
        learner.opt = torch.optim.AdamW(learner.params, lr=lr, weight_decay=wd, foreach=True)
    else:
        learner.opt = torch.optim.AdamW(learner.params, lr=lr, weight_decay=wd, fused=True)
    total = cfg.total_steps
    learner.schedule = LambdaLR(learner.opt, lambda step: 1.0 - step / total)


def _adapt(
    v: Variant, learners: list[Learner[TrajectoryModel]], compiled: list[TrajectoryModel]
) -> None:
    """Apply a variant to freshly built learners (after their EMA copies exist)."""
    for learner in learners:
        if not v.attn_dropout:
            for layer in learner.model.denoiser.transformer:
                vars(layer)["_attention"] = types.MethodType(_attention_without_dropout, layer)
        if v.optimizer != "default":
            _swap_optimizer(learner, v.optimizer)
    if v.compile:
        for model in compiled:
            model.denoiser.compile()


def _pretrain_cfg(kind: str, v: Variant) -> TrainConfig:
    preset = PRESETS["cpu"]
    cfg = preset.teacher if kind == "teacher" else preset.student
    if not v.dropout:
        cfg = cfg.override(decoder_dropout=0.0, encoder_dropout=0.0)
    return cfg


def _teacher_init(v: Variant) -> TrajectoryModel:
    """The H=256 model at its seeded initialisation (every variant starts from it)."""
    cfg = _pretrain_cfg("teacher", v)
    torch.manual_seed(cfg.seed)
    return TrajectoryModel(model_config(cfg))


def _student_init(v: Variant) -> TrajectoryModel:
    """The H=16 model on the teacher's frozen encoder (pretrain._build_model, in memory)."""
    cfg = _pretrain_cfg("student", v)
    torch.manual_seed(cfg.seed)
    model = TrajectoryModel(model_config(cfg))
    model.encoder.load_state_dict(_teacher_init(v).encoder.state_dict())
    freeze(model.encoder)
    return model


StepFn = Callable[[Inputs, FwdCtx], list[float]]


def build_pretrain(kind: str, v: Variant) -> StepFn:
    cfg = _pretrain_cfg(kind, v)
    frozen = kind == "student"
    model = _student_init(v) if frozen else _teacher_init(v)
    optim = OptimConfig(
        lr=cfg.lr * v.batch_mult,
        weight_decay=cfg.weight_decay,
        grad_clip=cfg.grad_clip,
        ema_decay=cfg.ema_decay,
        total_steps=TOTAL_STEPS,
    )
    learner = Learner(model, optim)
    _adapt(v, [learner], [model])
    model.train()
    if frozen:
        model.encoder.eval()
    native = fused.FrozenEncoder(model.encoder) if frozen and v.native_context else None

    def step(inp: Inputs, fwd: FwdCtx) -> list[float]:
        with fwd():
            if inp.f is not None:
                f = inp.f
            elif native is not None:
                f = native(inp.batch)
            else:
                with torch.set_grad_enabled(not frozen):
                    f = model.encode(inp.batch)
            loss = losses.v_loss(model.velocity, inp.batch.fut_vel, f, inp.t, inp.eps)
        learner.step(loss)
        return [loss.item()]

    return step


def _distill_cfg(v: Variant, preset: str = "cpu") -> DistillConfig:
    cfg = DISTILL_PRESETS[preset]
    if v.batch_mult != 1:
        cfg = replace(cfg, batch_size=cfg.batch_size * v.batch_mult, lr=cfg.lr * v.batch_mult)
    return cfg


def build_cpd(v: Variant, student_steps: int, preset: str = "cpu") -> StepFn:
    cfg = _distill_cfg(v, preset)
    big, small = _teacher_init(v), _student_init(v)
    conv = "paper" if cfg.target == "paper" else "standard"
    teacher = frozen_copy(big)
    student = trainable_copy(small, conv)
    accel = trainable_copy(big, conv)
    learn_cfg = replace(cfg, iterations=TOTAL_STEPS)
    s_learn, a_learn = make_learner(student, learn_cfg), make_learner(accel, learn_cfg)
    _adapt(v, [s_learn, a_learn], [teacher, student, accel])
    native = fused.FrozenEncoder(teacher.encoder) if v.native_context else None

    def step(inp: Inputs, fwd: FwdCtx) -> list[float]:
        # as cddm.training.distill.round_inputs: the context fp32, the frozen teacher's
        # network at the variant's precision (the `full` preset's teacher_precision), the
        # target's arithmetic fp32 from its v whatever the precision
        if inp.f is not None:
            f = inp.f
        elif native is not None:
            f = native(inp.batch)
        else:
            with torch.no_grad():
                f = teacher.encode(inp.batch)

        def teacher_v(z: Tensor, label: Tensor) -> Tensor:
            with torch.no_grad(), fwd():
                return teacher.velocity(z, label, f).float()

        tgt = distillation_target(
            teacher_v,
            y0=inp.batch.fut_vel,
            eps=inp.eps,
            t=inp.t,
            student_steps=student_steps,
            target=cfg.target,
            teacher_convention=teacher.config.sampler,
        )
        with contextlib.nullcontext() if v.student_fp32 else fwd():
            v_s = student.velocity(tgt.z_t, tgt.label, f)
            l_teacher = torch.mean((v_s - tgt.v_teacher) ** 2)
            l_true = torch.mean((v_s - tgt.v_true) ** 2)
            loss = (1.0 - cfg.lam) * l_teacher + cfg.lam * l_true
        s_learn.step(loss)
        with fwd():
            v_a = accel.velocity(tgt.z_t, tgt.label, f)
            l_a = torch.mean((v_a - tgt.v_teacher) ** 2)
        a_learn.step(l_a)
        return [loss.item(), l_a.item()]

    return step


def _fwd_ctx(v: Variant) -> FwdCtx:
    if v.bf16:
        return lambda: torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext


@contextlib.contextmanager
def _flush_denormal(on: bool) -> Iterator[None]:
    if not on:
        yield
        return
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


@contextlib.contextmanager
def _implementations(v: Variant) -> Iterator[None]:
    """The variant's dropout masks, trunk and denormal mode around its steps."""
    with (
        _flush_denormal(v.flush_denormal),
        dropout.use(v.mask),  # type: ignore[arg-type]
        trunk.use(v.trunk),  # type: ignore[arg-type]
    ):
        yield


@dataclass
class Run:
    """One (variant, step kind): its step function, its batches, its measurements."""

    variant: Variant
    kind: str
    step: StepFn | None = None
    next_k: int = 0
    times: list[list[float]] = field(default_factory=list)  # per round, s per preset batch
    contended: list[bool] = field(default_factory=list)  # per round: another process seen
    first_batch_s: float | None = None
    losses: dict[int, list[float]] = field(default_factory=dict)  # round 1, batch k -> losses
    first_timed_k: int | None = None
    status: str = "ok"
    done: bool = False  # demoted or skipped: no more batches


class Bench:
    def __init__(self, ws: WindowSet, args: argparse.Namespace, native_bf16: bool) -> None:
        self.args = args
        self.native_bf16 = native_bf16
        t_cfg, s_cfg = PRESETS["cpu"].teacher, PRESETS["cpu"].student
        d_cfg = DISTILL_PRESETS[args.distill_preset]
        self.student_steps = t_cfg.steps // 2  # the first CPD round: 128 -> 64
        self.d_iterations = d_cfg.iterations
        per_t = min(t_cfg.windows_per_epoch or len(ws), len(ws))
        per_s = min(s_cfg.windows_per_epoch or len(ws), len(ws))
        self.plans = {
            "teacher": DataPlan(ws, "teacher", t_cfg.batch_size, t_cfg.steps, per_t),
            "student": DataPlan(ws, "student", s_cfg.batch_size, s_cfg.steps, per_s),
            "cpd": DataPlan(
                ws, "cpd", d_cfg.batch_size, self.student_steps, d_cfg.iterations * d_cfg.batch_size
            ),
        }
        self.prepared: dict[str, list[Inputs]] = {}
        self.contexts: dict[str, list[Tensor]] = {}
        self.prep_info: dict[str, dict[str, Any]] = {}

    def build(self, v: Variant, kind: str) -> StepFn:
        if kind == "cpd":
            return build_cpd(v, self.student_steps, self.args.distill_preset)
        return build_pretrain(kind, v)

    # -- pretensor data: the whole epoch (CPD: round) prepared up front --------------------
    def prepare(self, kind: str, context: bool) -> None:
        plan = self.plans[kind]
        n = plan.batches_per_epoch if kind != "cpd" else self.d_iterations
        info = self.prep_info.setdefault(kind, {"batches": n, "windows": n * plan.batch_size})
        if kind not in self.prepared:
            t0 = time.perf_counter()
            self.prepared[kind] = [plan.inputs(k) for k in range(n)]
            info["per_batch_collation_s"] = time.perf_counter() - t0
            # For comparison: the same windows collated in ONE call (rotations drawn at once).
            idx = np.concatenate(
                [
                    plan.indices(k, plan.batch_size, torch.Generator().manual_seed(k))
                    for k in range(n)
                ]
            )
            t0 = time.perf_counter()
            collate(plan.ws, idx, rotate=True, generator=torch.Generator().manual_seed(0))
            info["one_call_collation_s"] = time.perf_counter() - t0
        if context and kind not in self.contexts:
            encoder = _teacher_init(VARIANTS[0]).encoder.eval()  # the frozen, shared encoder
            t0 = time.perf_counter()
            with torch.no_grad():
                self.contexts[kind] = [encoder(inp.batch) for inp in self.prepared[kind]]
            info["context_s"] = time.perf_counter() - t0

    def inputs(self, run: Run, k: int) -> Inputs:
        v = run.variant
        if not v.pretensor:
            return self.plans[run.kind].inputs(k, v.batch_mult)
        data = self.prepared[run.kind]
        inp = data[k % len(data)]
        if v.cache_context and run.kind != "teacher":
            return replace(inp, f=self.contexts[run.kind][k % len(data)])
        return inp

    def one_batch(self, run: Run) -> tuple[float, list[float]]:
        """Seconds per preset batch (the step only) and the losses of batch ``run.next_k``."""
        v = run.variant
        if run.step is None:
            if v.pretensor:
                self.prepare(run.kind, v.cache_context and run.kind != "teacher")
            run.step = self.build(v, run.kind)
        k = run.next_k
        inp = self.inputs(run, k)
        torch.manual_seed(DROPOUT_SEED + k)
        with _implementations(v):
            t0 = time.perf_counter()
            out = run.step(inp, _fwd_ctx(v))
            seconds = time.perf_counter() - t0
        run.next_k += 1
        return seconds / v.batch_mult, out


# -- FLOPs ------------------------------------------------------------------------------------


def count_flops(bench: Bench) -> dict[str, dict[str, Any]]:
    """Model FLOPs of one eager-fp32 step per kind: forward only, and forward + backward."""
    out: dict[str, dict[str, Any]] = {}
    eager = VARIANTS[0]
    for kind in KINDS:
        step = bench.build(eager, kind)
        inp = bench.plans[kind].inputs(0)
        counters: list[Any] = []

        def fwd(counters: list[Any] = counters) -> AbstractContextManager[Any]:
            counters.append(flop_counter())
            return counters[-1]  # type: ignore[no-any-return]

        torch.manual_seed(DROPOUT_SEED)
        with _implementations(eager):  # torch's ops, which the counter sees
            step(inp, fwd)
        forward = sum(int(c.get_total_flops()) for c in counters)
        torch.manual_seed(DROPOUT_SEED)
        with flop_counter() as total, _implementations(eager):
            step(inp, contextlib.nullcontext)
        counted = int(total.get_total_flops())
        out[kind] = {
            "forward": forward,
            "step_counted": counted,
            "step_over_forward": counted / max(forward, 1),
            "used": counted,
            "rule": "forward and backward both under flop_counter() (matmuls, LSTM, attention; "
            "element-wise work, optimiser and EMA not counted)",
        }
    return out


# -- profile ----------------------------------------------------------------------------------


def profile_step(bench: Bench, run: Run, top: int = 12) -> dict[str, Any]:
    from torch.profiler import ProfilerActivity, profile

    inp = bench.inputs(run, run.next_k)
    torch.manual_seed(DROPOUT_SEED)
    assert run.step is not None
    with profile(activities=[ProfilerActivity.CPU]) as prof, _implementations(run.variant):
        t0 = time.perf_counter()
        run.step(inp, _fwd_ctx(run.variant))
        wall = time.perf_counter() - t0
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total_us = sum(e.self_cpu_time_total for e in events)
    rows = [
        {
            "op": e.key,
            "self_ms": e.self_cpu_time_total / 1e3,
            "share": e.self_cpu_time_total / max(total_us, 1),
            "calls": e.count,
        }
        for e in events[:top]
    ]
    return {"wall_s_profiled": wall, "self_total_ms": total_us / 1e3, "top_ops": rows}


# -- main -------------------------------------------------------------------------------------


def wait_for_quiet(threshold: float, max_wait: float) -> dict[str, Any]:
    t0 = time.perf_counter()
    load = os.getloadavg()
    while load[0] >= threshold and time.perf_counter() - t0 < max_wait:
        print(f"waiting for a quiet machine: load {load[0]:.2f} >= {threshold}", flush=True)
        time.sleep(15)
        load = os.getloadavg()
    waited = time.perf_counter() - t0
    return {"threshold": threshold, "waited_s": waited, "quiet": load[0] < threshold}


class Guard:
    """Notices another process on the cores: a fixed fp32 GEMM timed against its quiet time.

    Two busy threads elsewhere slow 2-thread OpenMP work several-fold, so a batch
    measured then says nothing about the variant. Before every block of batches
    the guard waits (up to a total cap) until the probe is back near its quiet
    time; blocks with a slow probe before or after are flagged and left out of
    the medians where clean blocks exist; a slow batch only demotes a variant
    when the probe right after it is quiet.
    """

    def __init__(self, tolerance: float, max_wait_s: float) -> None:
        self.tolerance, self.max_wait_s = tolerance, max_wait_s
        self.x, self.w = torch.randn(3072, 512), torch.randn(1536, 512)
        F.linear(self.x, self.w)
        self.baseline = min(self._probe() for _ in range(5))
        self.waited_s = 0.0
        self.events: list[dict[str, Any]] = []

    def _probe(self) -> float:
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            F.linear(self.x, self.w)
            best = min(best, time.perf_counter() - t0)
        return best

    def ratio(self) -> float:
        return self._probe() / self.baseline

    def quiet(self) -> bool:
        return self.ratio() <= self.tolerance

    def wait(self, where: str) -> bool:
        """Wait for a quiet probe; True if quiet (False: the wait cap was reached)."""
        ratio = self.ratio()
        t0 = time.perf_counter()
        while ratio > self.tolerance and self.waited_s + time.perf_counter() - t0 < self.max_wait_s:
            time.sleep(5)
            ratio = self.ratio()
        waited = time.perf_counter() - t0
        self.waited_s += waited
        if ratio > self.tolerance or waited > 1.0:  # it had to wait, or gave up
            self.events.append(
                {"where": where, "waited_s": waited, "probe_ratio": ratio, "load": os.getloadavg()}
            )
        return ratio <= self.tolerance


def _median(xs: list[float]) -> float | None:
    return statistics.median(xs) if xs else None


def _clean(run: Run) -> tuple[list[float], int]:
    """The batches of the rounds without contention (all rounds if none is clean)."""
    clean = [t for t, c in zip(run.times, run.contended, strict=True) if not c and t]
    rounds = clean or [t for t in run.times if t]
    return [x for t in rounds for x in t], len(rounds)


def _rel(a: list[float], b: list[float]) -> float:
    return max(abs(x - y) / max(abs(y), 1e-12) for x, y in zip(a, b, strict=True))


def cpu_flags() -> dict[str, bool]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            break
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "avx_vnni")
    return {f: f in flags for f in wanted}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--warm", type=int, default=1, help="warm batches per variant per round")
    p.add_argument("--timed", type=int, default=3, help="timed batches per variant per round")
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile variants")
    p.add_argument(
        "--keep-compile-cache",
        action="store_true",
        help="reuse torch.compile's on-disk cache (default: a fresh one, so compile time is cold)",
    )
    p.add_argument("--no-profile", action="store_true", help="skip the per-op profiles")
    p.add_argument("--variants", default="", help="comma-separated subset (eager-fp32 is kept)")
    p.add_argument("--kinds", default=",".join(KINDS), help="comma-separated step kinds")
    p.add_argument(
        "--distill-preset",
        default="cpu",
        choices=sorted(DISTILL_PRESETS),
        help="the CPD iteration's batch size and settings (default cpu: 128 windows)",
    )
    p.add_argument(
        "--slow-factor",
        type=float,
        default=4.0,
        help="a batch this many times slower than eager's: measure it once, then leave it out",
    )
    p.add_argument("--budget-s", type=float, default=840.0, help="skip later rounds past this")
    p.add_argument("--wait-load", type=float, default=0.6, help="wait until load1 < this")
    p.add_argument("--wait-max-s", type=float, default=1200.0)
    p.add_argument(
        "--probe-tolerance",
        type=float,
        default=1.35,
        help="a GEMM probe this much slower than quiet means another process is running",
    )
    p.add_argument("--contention-wait-s", type=float, default=300.0, help="total cap")
    p.add_argument("--data-root", default=None, help=f"default ${DATA_ROOT_ENV}, else ../shared")
    p.add_argument("--out", default=str(REPO / "results" / "bench_train.json"))
    p.add_argument(
        "--pause",
        type=int,
        nargs="*",
        default=[],
        help="PIDs to stop (SIGSTOP) for the run and resume after (background training)",
    )
    return p.parse_args(argv)


@dataclass
class Start:
    """The set-up before any measurement: threads, compile cache, the quiet wait."""

    t_script: float  # when main began
    compile_cache: str  # which torch.compile cache, in words
    fresh_cache: str | None  # the temporary cache directory, removed at the end
    wait: dict[str, Any]  # wait_for_quiet's record
    load_start: list[float]
    t_start: float  # when the quiet wait ended: the budget counts from here


def set_up(args: argparse.Namespace) -> Start:
    """Threads, a fresh torch.compile cache (unless kept), then wait for a quiet machine."""
    t_script = time.perf_counter()
    torch.set_num_threads(args.threads)
    compile_cache = "default on-disk cache (may be warm)"
    fresh_cache = None if args.keep_compile_cache else tempfile.mkdtemp(prefix="bench_train_")
    if fresh_cache is not None:  # read when inductor first compiles: cold compile times
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = fresh_cache
        compile_cache = "fresh empty temporary directory (cold compile)"
    for name in ("recompile_limit", "cache_size_limit"):  # one compiled entry per module
        if hasattr(torch._dynamo.config, name):
            setattr(torch._dynamo.config, name, 64)
    wait = wait_for_quiet(args.wait_load, args.wait_max_s)
    load_start = list(os.getloadavg())
    t_start = time.perf_counter()
    print(f"load at start {load_start}, waited {wait['waited_s']:.0f} s", flush=True)
    return Start(t_script, compile_cache, fresh_cache, wait, load_start, t_start)


def load_data(args: argparse.Namespace) -> tuple[WindowSet, dict[str, Any]]:
    """The ETH train windows and a record of where they came from."""
    default_root = REPO.parent / "shared" / "data" / "eth_ucy"
    root = Path(args.data_root or os.environ.get(DATA_ROOT_ENV) or default_root)
    with tempfile.TemporaryDirectory() as tmp:
        ws, data = load_train_windows(root, Path(tmp))
    data["windows"] = len(ws)
    data["summary"] = ws.summary()
    print(f"data: {data['source']}, {len(ws)} windows", flush=True)
    return ws, data


@dataclass
class GemmRates:
    """The machine's GEMM rates at the teacher's shapes."""

    rates: list[dict[str, Any]]  # one per shape and dtype
    peak: dict[str, float]  # dtype name -> best GFLOP/s
    native_bf16: bool  # bf16 GEMMs beat fp32 ones


def measure_gemm() -> GemmRates:
    gemm = [
        gemm_rate(m, k, n, dt) for m, k, n in GEMM_SHAPES for dt in (torch.float32, torch.bfloat16)
    ]
    peak = {
        dt: max(g["gflops"] for g in gemm if g["dtype"] == dt) for dt in ("float32", "bfloat16")
    }
    native_bf16 = peak["bfloat16"] > peak["float32"]
    for g in gemm:
        print(f"GEMM {g['shape']} {g['dtype']}: {g['gflops']:.1f} GFLOP/s", flush=True)
    return GemmRates(gemm, peak, native_bf16)


def select(args: argparse.Namespace) -> tuple[list[Variant], list[str]]:
    """The variants (eager-fp32 always first) and step kinds asked for."""
    kinds = [k for k in args.kinds.split(",") if k]
    chosen = {s for s in args.variants.split(",") if s}
    variants = [v for v in VARIANTS if not chosen or v.name in chosen or v is VARIANTS[0]]
    return variants, kinds


def build_runs(
    variants: list[Variant], kinds: list[str], args: argparse.Namespace, native_bf16: bool
) -> dict[tuple[str, str], Run]:
    """One Run per (variant, kind); those that will not run are marked done with why."""
    runs: dict[tuple[str, str], Run] = {}
    for v in variants:
        for kind in kinds:
            run = Run(v, kind)
            if kind not in v.kinds:
                run.status, run.done = "n/a (same as pretensor-data: the encoder trains)", True
            elif v.compile and args.no_compile:
                run.status, run.done = "skipped: --no-compile", True
            elif v.compile and v.bf16 and not native_bf16 and kind != "teacher":
                run.status, run.done = "skipped: no native bf16 (teacher step only)", True
            runs[(v.name, kind)] = run
    return runs


@dataclass
class Rounds:
    """What the interleaved rounds leave besides the runs' own measurements."""

    load_per_round: list[list[float]]
    done: int
    load_end: list[float]


def time_rounds(
    bench: Bench,
    guard: Guard,
    runs: dict[tuple[str, str], Run],
    variants: list[Variant],
    kinds: list[str],
    args: argparse.Namespace,
    t_start: float,
) -> Rounds:
    """The interleaved rounds: each round, every step kind, every variant still running."""
    load_rounds: list[list[float]] = []
    rounds_done = 0
    for r in range(args.rounds):
        if r and time.perf_counter() - t_start > args.budget_s:
            print(f"budget of {args.budget_s:.0f} s spent: stopping after {r} rounds", flush=True)
            break
        load_rounds.append(list(os.getloadavg()))
        for kind in kinds:
            ref = runs[(VARIANTS[0].name, kind)]
            for v in variants:
                run = runs[(v.name, kind)]
                if not run.done:
                    time_block(bench, guard, run, ref, r, args)
        rounds_done = r + 1
    return Rounds(load_rounds, rounds_done, list(os.getloadavg()))


def time_block(
    bench: Bench, guard: Guard, run: Run, ref: Run, r: int, args: argparse.Namespace
) -> None:
    """Round r's warm and timed batches of one run, demoting it if it is too slow."""
    v, kind = run.variant, run.kind
    eager_ref = _median(ref.times[0]) if ref.times else None
    times: list[float] = []
    contended = not guard.wait(f"round {r + 1} {kind} {v.name}")
    for b in range(args.warm + args.timed):
        warm = b < args.warm
        k = run.next_k
        seconds, out = bench.one_batch(run)
        if r == 0:
            run.losses[k] = out
            if b == 0:
                run.first_batch_s = seconds
        if not warm:
            times.append(seconds)
            if r == 0 and run.first_timed_k is None:
                run.first_timed_k = k
        compiling = v.compile and r == 0 and b == 0
        slow = eager_ref is not None and seconds > args.slow_factor * eager_ref
        if slow and not compiling and not guard.quiet():
            contended = True  # another process, not the variant: keep going
            guard.wait(f"round {r + 1} {kind} {v.name} batch {k}")
        elif slow and not compiling:
            if not times:  # a warm batch: it is the single (cold) measurement
                times.append(seconds)
                run.first_timed_k = k
            ratio = seconds / eager_ref if eager_ref else math.nan
            run.status = f"demoted: {ratio:.0f}x eager-fp32, measured on {len(times)} batch(es)"
            run.done = True
            break
    contended = contended or not guard.quiet()
    run.times.append(times)
    run.contended.append(contended)
    med = _median(times)
    flag = ", CONTENDED" if contended else ""
    print(
        f"round {r + 1} {kind:7s} {v.name:18s} {med:.4f} s/batch  ({run.status}{flag})",
        flush=True,
    )


PROFILED = (
    ("eager-fp32", "teacher"),
    ("no-dropout", "teacher"),
    ("compile-fp32", "teacher"),
    ("adopted-bf16", "teacher"),  # where the time goes once the products are bf16
    ("eager-fp32", "student"),
    ("adopted", "student"),  # where the adopted student step's time goes now
    ("eager-fp32", "cpd"),
)


def profile_runs(
    bench: Bench, runs: dict[tuple[str, str], Run], args: argparse.Namespace
) -> dict[str, Any]:
    """Per-op profiles of the PROFILED runs that ran to the end (none with --no-profile)."""
    profiles: dict[str, Any] = {}
    if not args.no_profile:
        for name, kind in PROFILED:
            run_p = runs.get((name, kind))
            if run_p is not None and run_p.step is not None and not run_p.done:
                profiles[f"{name}/{kind}"] = profile_step(bench, run_p)
    return profiles


def _settings(
    args: argparse.Namespace, start: Start, bench: Bench, rounds: Rounds
) -> dict[str, Any]:
    return {
        "rounds_requested": args.rounds,
        "rounds_done": rounds.done,
        "kinds": [k for k in args.kinds.split(",") if k],
        "warm": args.warm,
        "timed": args.timed,
        "slow_factor": args.slow_factor,
        "batch_sizes": {k: p.batch_size for k, p in bench.plans.items()},
        "compile_cache": start.compile_cache,
        "compile_s": "first batch (compiles) minus the median batch",
        "cpd_student_steps": bench.student_steps,
        "distill_preset": args.distill_preset,
        "ratio": "speedup = eager-fp32 median / variant median (> 1: faster)",
        "loss_rel_diff": "first timed batch vs eager-fp32 at the same batch, max over the "
        "step's losses (CPD: student, accelerated teacher)",
    }


def assemble_report(
    *,
    args: argparse.Namespace,
    argv: list[str] | None,
    start: Start,
    data: dict[str, Any],
    gemm: GemmRates,
    bench: Bench,
    flops: dict[str, dict[str, Any]],
    guard: Guard,
    rounds: Rounds,
    result: dict[str, Any],
    profiles: dict[str, Any],
) -> dict[str, Any]:
    """The JSON report: the machine, the load, the settings and every measurement."""
    wall = time.perf_counter() - start.t_script
    return {
        "script": "scripts/bench_train.py",
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "argv": sys.argv[1:] if argv is None else argv,
        "machine": describe(),
        "cpu_flags": cpu_flags(),
        "mkldnn_bf16_supported": bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()),
        "native_bf16_by_gemm": gemm.native_bf16,
        "threads": torch.get_num_threads(),
        "paused_pids": len(args.pause),
        "load": {
            "wait": start.wait,
            "start": start.load_start,
            "per_round": rounds.load_per_round,
            "end": rounds.load_end,
        },
        "contention": {
            "probe": "F.linear [3072x512] x [1536x512]^T fp32, min of 3",
            "quiet_probe_s": guard.baseline,
            "tolerance": guard.tolerance,
            "waited_s": guard.waited_s,
            "events": guard.events,
        },
        "data": data,
        "settings": _settings(args, start, bench, rounds),
        "gemm": gemm.rates,
        "gemm_peak_gflops": gemm.peak,
        "flops": flops,
        "pretensor_prep": bench.prep_info,
        "variants": result,
        "profiles": profiles,
        "wall_s": wall,
        "timed_part_s": time.perf_counter() - start.t_start,
    }


def write_report(
    report: dict[str, Any], out: str, variants: list[Variant], kinds: list[str]
) -> None:
    """Write the JSON and print the markdown table and a closing summary."""
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(report, indent=2) + "\n")
    print()
    print(markdown(report, variants, kinds))
    load = report["load"]
    print(f"\nwall time {report['wall_s']:.0f} s; load start {load['start']}, end {load['end']}")
    print(f"wrote {os.path.relpath(out_path, Path.cwd())}")


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    for pid in args.pause:
        os.kill(pid, signal.SIGSTOP)
    try:
        _main(args, argv)
    finally:
        for pid in args.pause:
            os.kill(pid, signal.SIGCONT)


def _main(args: argparse.Namespace, argv: list[str] | None) -> None:
    start = set_up(args)
    ws, data = load_data(args)
    gemm = measure_gemm()

    bench = Bench(ws, args, gemm.native_bf16)
    variants, kinds = select(args)
    t0 = time.perf_counter()
    flops = count_flops(bench)
    print(f"FLOPs counted in {time.perf_counter() - t0:.1f} s: {json.dumps(flops)}", flush=True)

    guard = Guard(args.probe_tolerance, args.contention_wait_s)
    runs = build_runs(variants, kinds, args, gemm.native_bf16)
    rounds = time_rounds(bench, guard, runs, variants, kinds, args, start.t_start)
    profiles = profile_runs(bench, runs, args)

    report = assemble_report(
        args=args,
        argv=argv,
        start=start,
        data=data,
        gemm=gemm,
        bench=bench,
        flops=flops,
        guard=guard,
        rounds=rounds,
        result=summarise(runs, variants, kinds, flops, gemm.peak),
        profiles=profiles,
    )
    write_report(report, args.out, variants, kinds)
    if start.fresh_cache is not None:
        shutil.rmtree(start.fresh_cache, ignore_errors=True)


def summarise(
    runs: dict[tuple[str, str], Run],
    variants: list[Variant],
    kinds: list[str],
    flops: dict[str, dict[str, Any]],
    peak: dict[str, float],
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for v in variants:
        steps: dict[str, Any] = {}
        for kind in kinds:
            run, ref = runs[(v.name, kind)], runs[(VARIANTS[0].name, kind)]
            flat, n_clean = _clean(run)
            ref_flat, _ = _clean(ref)
            med, ref_med = _median(flat), _median(ref_flat)
            rec: dict[str, Any] = {
                "status": run.status,
                "times_per_round": run.times,
                "contended_per_round": run.contended,
                "median_over": f"{len(flat)} batches from {n_clean} rounds",
            }
            if med is not None and ref_med is not None:
                gflops = flops[kind]["used"] / med / 1e9
                dtype = "bfloat16" if v.bf16 else "float32"
                rec.update(
                    median_s=med,
                    speedup=ref_med / med,
                    gflops=gflops,
                    frac_gemm_own_dtype=gflops / peak[dtype],
                    frac_gemm_fp32=gflops / peak["float32"],
                    first_batch_s=run.first_batch_s,
                )
                if v.compile and run.first_batch_s is not None:
                    rec["compile_s"] = run.first_batch_s - med
            k = run.first_timed_k
            if k is not None and k in run.losses:
                rec["loss"] = run.losses[k]
                rec["loss_batch"] = k
                if k in ref.losses:
                    rec["loss_eager"] = ref.losses[k]
                    rec["loss_rel_diff"] = _rel(run.losses[k], ref.losses[k])
                if v.batch_mult != 1:
                    rec["loss_note"] = "a 2x batch: not the same windows as eager's batch"
            steps[kind] = rec
        out[v.name] = {"desc": v.desc, "steps": steps}
    return out


def markdown(report: dict[str, Any], variants: list[Variant], kinds: list[str]) -> str:
    head = ["variant"]
    for kind in kinds:
        head += [f"{kind} s/batch", "speedup", "GFLOP/s (% GEMM)", "loss diff"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in variants:
        cells = [v.name]
        for kind in kinds:
            rec = report["variants"][v.name]["steps"][kind]
            if "median_s" not in rec:
                cells += [rec["status"], "", "", ""]
                continue
            mark = "*" if rec["status"] != "ok" else ""
            pct = 100 * rec["frac_gemm_own_dtype"]
            diff = rec.get("loss_rel_diff")
            cells += [
                f"{rec['median_s']:.4f}{mark}",
                f"{rec['speedup']:.2f}x",
                f"{rec['gflops']:.1f} ({pct:.0f}%)",
                "" if diff is None else f"{diff:.1e}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    notes = [
        "",
        "* demoted: too slow, measured on one batch and left out of later rounds.",
        "pretensor-* times leave out the up-front preparation; its per-epoch cost is below.",
        "GEMM peak (GFLOP/s): "
        + ", ".join(f"{k} {v:.1f}" for k, v in report["gemm_peak_gflops"].items()),
    ]
    for v in variants:
        for kind in kinds:
            rec = report["variants"][v.name]["steps"][kind]
            if "compile_s" in rec:
                notes.append(f"compile time {v.name}/{kind}: {rec['compile_s']:.1f} s")
    for kind, info in report["pretensor_prep"].items():
        notes.append(f"pretensor prep {kind}: {json.dumps(info)}")
    return "\n".join(lines + notes)


if __name__ == "__main__":
    main()
