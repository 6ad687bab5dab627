"""Collaborative Progressive Distillation (paper Algorithm 1), PD, and the
Table V ablations (``cddm distill``).

Round n halves the student's steps K. In every iteration (Algorithm 1):
the frozen teacher takes two DDIM half-steps to build the target
(``cddm.diffusion.target.distillation_target``); the student (H=16) regresses
(1 - lambda) ||v_s - v_teacher||^2 + lambda ||v_s - v_true||^2; in the same
iteration a copy of the teacher (the "accelerated" teacher) regresses
||v_a - v_teacher||^2 and becomes the next round's teacher (CPD). The encoder
is shared and frozen. AdamW with the learning rate decaying linearly to 0 in
each round, EMA of both trained models; the EMA weights end the round.

* ``method="cpd"``: teacher = the large model, student = the small pretrained one.
* ``method="pd"``: Salimans & Ho on the small model alone: the teacher is the
  previous round's student, the student starts as its copy (lambda = 0 for the
  plain baseline; lambda > 0 gives the "without collaborative acceleration"
  ablation).
* ``accelerate=False``: the teacher is not co-distilled (for one-round runs).
* ``init_student=False``: the student starts from random weights
  ("without weight initialisation").
* The round schedule starts at the teacher card's ``steps`` / 2 (never from a
  file name), so "without collaborative compression" is a one-round run from
  an 8-step accelerated teacher to K = 4.

Every round's student and accelerated teacher are saved under ``out/`` and
published to the registry as they finish; finished rounds are skipped when
the command is run again, and a round interrupted midway continues from its
last save (every val score, or every 100 iterations; ``round<n>-k<K>/state/``).
"""

from __future__ import annotations

import contextlib
import copy
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from cddm.data.features import Batch, collate
from cddm.data.windows import WindowSet
from cddm.diffusion import losses
from cddm.diffusion.target import TARGETS, DistillTarget, Target, distillation_targets
from cddm.eval.evaluate import (
    PRECISIONS,
    autocast,
    eval_sampler,
    evaluate_windows,
    resolve_precision,
    val_subset,
)
from cddm.model import dropout, fused, trunk
from cddm.model.trajectory import TrajectoryModel, feature_args
from cddm.store import checkpoint
from cddm.store.card import Card, version_name
from cddm.store.registry import Registry
from cddm.training.learner import Learner, OptimConfig, freeze, frozen_copy
from cddm.training.state import STATE_DIR, exclusive, latest_state, load_state, save_state

Method = Literal["cpd", "pd"]


@dataclass(frozen=True)
class DistillConfig:
    method: Method = "cpd"
    target: Target = "exact"
    lam: float = 0.5
    final_steps: int = 2
    iterations: int = 200  # per round
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.01
    ema_decay: float = 0.99
    grad_clip: float = 1.0
    seed: int = 0
    accelerate: bool = True
    init_student: bool = True
    val_windows: int = 256
    val_samples: int = 20
    eval_precision: str = "fp32"  # for the large model's val metrics (fp32, bf16 or auto)
    precision: str = "fp32"  # training: fp32, bf16 autocast, or auto (bf16 where native)
    # The large model's side of an iteration: the frozen teacher's two half-steps (its
    # network only: the targets' arithmetic, a small difference of large terms, stays
    # fp32) and the accelerated teacher's training step. fp32, bf16 or auto; a resumed
    # run takes the value it is given (TAKEN_ON_RESUME), each round reports what it ran.
    teacher_precision: str = "fp32"
    # Round length by val: every ``val_every`` iterations the EMA student is scored
    # (val minADE + minFDE at the round's K, on ``val_windows`` windows); the round
    # ends after ``round_patience`` scores without improvement (``iterations`` is then
    # the most a round may run) and keeps the EMA weights of its best score. A score
    # improves when it is below (1 - ``round_min_delta``) times the score of the last
    # improvement (0: any decrease); the weights kept are the lowest score's either way.
    val_every: int | None = None
    round_patience: int = 3
    round_min_delta: float = 0.0

    def __post_init__(self) -> None:
        if self.method not in ("cpd", "pd"):
            raise ValueError(f"DistillConfig.method must be cpd or pd, got {self.method!r}")
        if self.target not in TARGETS:
            raise ValueError(f"DistillConfig.target must be one of {TARGETS}, got {self.target!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"DistillConfig.precision must be one of {PRECISIONS}, got {self.precision!r}"
            )
        if self.teacher_precision not in PRECISIONS:
            raise ValueError(
                f"DistillConfig.teacher_precision must be one of {PRECISIONS}, "
                f"got {self.teacher_precision!r}"
            )
        if self.method == "pd" and self.teacher_precision != "fp32":
            # PD has no large model: its teacher is the small model itself (fp32), so a
            # preset's setting for CPD's large model does not apply (and is not recorded)
            object.__setattr__(self, "teacher_precision", "fp32")
        if self.eval_precision not in PRECISIONS:
            raise ValueError(
                f"DistillConfig.eval_precision must be one of {PRECISIONS}, "
                f"got {self.eval_precision!r}"
            )
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"DistillConfig.lam must be in [0, 1], got {self.lam}")
        if self.val_every is not None and self.val_every < 1:
            raise ValueError(f"DistillConfig.val_every must be >= 1, got {self.val_every}")
        if not 0.0 <= self.round_min_delta < 1.0:
            raise ValueError(
                f"DistillConfig.round_min_delta must be in [0, 1), got {self.round_min_delta}"
            )
        for name in (
            "final_steps",
            "iterations",
            "batch_size",
            "val_windows",
            "val_samples",
            "round_patience",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"DistillConfig.{name} must be >= 1, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def teacher_passes(self) -> str:
        """The precision the frozen teacher's half-steps run at: ``teacher_precision``
        for CPD (the large model); fp32 for PD, whose teacher is the small model itself
        (bf16 is slower at H = 16, and its native trunk is fp32)."""
        return self.teacher_precision if self.method == "cpd" else "fp32"


def round_schedule(teacher_steps: int, final_steps: int) -> list[int]:
    """Student step counts of the rounds: teacher_steps / 2, / 4, ... down to final_steps."""
    if teacher_steps & (teacher_steps - 1) or final_steps & (final_steps - 1):
        raise ValueError(f"steps must be powers of two, got {teacher_steps} and {final_steps}")
    if final_steps >= teacher_steps:
        raise ValueError(f"final_steps={final_steps} must be below the teacher's {teacher_steps}")
    out, k = [], teacher_steps // 2
    while k >= final_steps:
        out.append(k)
        k //= 2
    return out


def trainable_copy(model: TrajectoryModel, convention: str) -> TrajectoryModel:
    """A copy whose denoiser trains and whose encoder stays frozen (eval)."""
    m = copy.deepcopy(model)
    m.config = replace(m.config, sampler=convention)
    m.train()
    freeze(m.encoder)
    for p in m.denoiser.parameters():
        p.requires_grad_(True)
    return m


def _reinit(model: TrajectoryModel, seed: int) -> None:
    torch.manual_seed(seed)
    for mod in model.denoiser.modules():
        if isinstance(mod, nn.Linear | nn.LayerNorm):
            mod.reset_parameters()


def make_learner(model: TrajectoryModel, cfg: DistillConfig) -> Learner[TrajectoryModel]:
    """The round's optimiser: the learning rate decays to 0 within the round."""
    optim = OptimConfig(
        lr=cfg.lr,
        weight_decay=cfg.weight_decay,
        grad_clip=cfg.grad_clip,
        ema_decay=cfg.ema_decay,
        total_steps=cfg.iterations,
    )
    return Learner(model, optim)


PASSES_KEY = "teacher_passes"  # a round state's count of iterations per teacher precision


def passes_so_far(extra: dict[str, Any] | None, done: int) -> dict[str, int]:
    """Iterations a round ran so far at each precision of the teacher's passes (a state
    saved before they were counted ran them all in fp32)."""
    if extra is None or not done:
        return {}
    return {str(k): int(v) for k, v in extra.get(PASSES_KEY, {"fp32": done}).items()}


def _velocity(
    model: TrajectoryModel,
    z: torch.Tensor,
    label: torch.Tensor,
    *,
    f: torch.Tensor,
    precision: str = "fp32",
) -> torch.Tensor:
    """The frozen teacher's v at ``precision``, returned in fp32 (what the targets take)."""
    with autocast(precision, z.device):
        return model.velocity(z, label, f).float()


@torch.no_grad()
def round_inputs(
    cfg: DistillConfig,
    teacher: TrajectoryModel,
    train_set: WindowSet,
    gen: torch.Generator,
    student_steps: int,
    convention: str,
    device: torch.device,
    encode: Callable[[Batch], torch.Tensor] | None = None,
    targets: tuple[Target, ...] | None = None,
) -> tuple[torch.Tensor, dict[Target, DistillTarget]]:
    """Steps 1-2 of an iteration: a batch's shared context f and the teacher's targets.

    1. A batch (drawn with replacement, randomly rotated) and the noisy input at a
       student grid time. 2. The frozen teacher's two DDIM half-steps give the target.
       Its network runs at ``cfg.teacher_passes`` (CPD's ``teacher_precision``); the
       half-steps and the target are fp32 from its v whatever the precision: a 2-step
       target is a small difference of large terms. bf16 moves the targets by ~0.1% of
       the student's own error (scripts/target_precision.py, docs/results.md).
       ``encode``: the frozen encoder's context natively (:func:`frozen_encode`), else
       the teacher's encoder computes it. ``targets``:
       the targets wanted (``cfg.target``'s by default), all from the same batch, draws
       and teacher half-steps (what a sweep over targets shares).
    """
    idx = torch.randint(0, len(train_set), (cfg.batch_size,), generator=gen).numpy()
    batch = collate(train_set, idx, rotate=True, generator=gen, **feature_args(teacher.config)).to(
        device
    )
    t = losses.discrete_times(len(idx), student_steps, gen).to(device)
    eps = torch.randn(batch.fut_vel.shape, generator=gen).to(device)
    f = teacher.encode(batch) if encode is None else encode(batch)
    tgts = distillation_targets(
        partial(_velocity, teacher, f=f, precision=cfg.teacher_passes),
        y0=batch.fut_vel,
        eps=eps,
        t=t,
        student_steps=student_steps,
        targets=targets or (cfg.target,),
        teacher_convention=convention,
    )
    return f, tgts


def frozen_encode(teacher: TrajectoryModel) -> Callable[[Batch], torch.Tensor] | None:
    """The chain's frozen encoder (every teacher, student and accelerated copy shares its
    weights) natively for :func:`round_inputs`, where it can run (CPU; f is fp32)."""
    device = next(teacher.parameters()).device
    return fused.frozen_context(teacher.encoder, device, "fp32")


def distill_round(
    cfg: DistillConfig,
    *,
    teacher: TrajectoryModel,
    student: TrajectoryModel,
    accelerate: TrajectoryModel | None,
    student_steps: int,
    train_set: WindowSet,
    gen: torch.Generator,
    progress: bool = False,
    log: IO[str] | None = None,
    score: Callable[[TrajectoryModel], float] | None = None,
    state_dir: Path | None = None,
) -> tuple[TrajectoryModel, TrajectoryModel | None, dict[str, float]]:
    """One round (Algorithm 1, lines 11-27); returns the EMA student, the EMA
    accelerated teacher and the mean losses (and ``iterations`` run, and per precision of
    the teacher's passes its iterations, ``teacher_passes:<precision>``).

    With ``score`` (lower is better) and ``cfg.val_every``, the round ends once
    ``cfg.round_patience`` scores of the EMA student in a row have not improved,
    and both EMAs are returned as they were at the best score.

    With ``state_dir``, the round's progress is saved there every
    :func:`save_every` iterations and a round interrupted earlier continues
    from its last save, bit for bit as if it had not stopped."""
    s_learn = make_learner(student, cfg)
    a_learn = make_learner(accelerate, cfg) if accelerate is not None else None
    stop = RoundStop(cfg, score, s_learn, a_learn)
    learners = {"s": s_learn} | ({"a": a_learn} if a_learn is not None else {})
    conv = teacher.config.sampler
    device = next(teacher.parameters()).device
    encode = frozen_encode(teacher)
    sums = {"student": 0.0, "student_teacher": 0.0, "student_true": 0.0, "accelerate": 0.0}
    done, before, t0 = 0, 0.0, time.perf_counter()
    carried: dict[str, Any] = {}  # what a later save must keep saying about this round
    passes = resolve_precision(cfg.teacher_passes, device)
    ran: dict[str, int] = {}  # iterations per precision of the teacher's passes
    carried[PASSES_KEY] = ran
    if state_dir is not None:
        resumed = load_round_state(state_dir, learners=learners, stops={"s": stop}, gen=gen)
        if resumed is not None:
            done, sums, before = resumed[0], resumed[1]["sums"], resumed[1]["seconds"]
            ran.update(passes_so_far(resumed[1], done))
            if log is not None:
                event = {"event": "resume", "steps": student_steps, "iter": done}
                if "compacted_at" in resumed[1]:  # fp16, no AdamW moments (parked)
                    carried["compacted_at"] = event["compacted_at"] = resumed[1]["compacted_at"]
                log.write(json.dumps(event) + "\n")
    bar = tqdm(
        range(done, cfg.iterations), desc=f"K={student_steps}", disable=not progress, leave=False
    )
    for it in bar:
        f, tgts = round_inputs(cfg, teacher, train_set, gen, student_steps, conv, device, encode)
        tgt = tgts[cfg.target]
        # 3. the student regresses the teacher's v and the data's v
        with autocast(cfg.precision, device):
            v_s = student.velocity(tgt.z_t, tgt.label, f)
        l_teacher = torch.mean((v_s.float() - tgt.v_teacher) ** 2)
        l_true = torch.mean((v_s.float() - tgt.v_true) ** 2)
        loss = (1.0 - cfg.lam) * l_teacher + cfg.lam * l_true
        s_learn.step(loss)
        sums["student"] += loss.item()
        sums["student_teacher"] += l_teacher.item()
        sums["student_true"] += l_true.item()
        # 4. collaborative acceleration: a copy of the teacher regresses the same target
        if a_learn is not None and accelerate is not None:
            with autocast(cfg.teacher_precision, device):
                v_a = accelerate.velocity(tgt.z_t, tgt.label, f)
            l_a = torch.mean((v_a.float() - tgt.v_teacher) ** 2)
            a_learn.step(l_a)
            sums["accelerate"] += l_a.item()
        ran[passes] = ran.get(passes, 0) + 1
        bar.set_postfix(loss=f"{loss.item():.4f}")
        if log is not None and it % 25 == 0:
            rec = {"event": "iter", "steps": student_steps, "iter": it, "loss": loss.item()}
            log.write(json.dumps({**rec, "l_teacher": l_teacher.item(), "l_true": l_true.item()}))
            log.write("\n")
        done = it + 1
        if stop.check(done, log):
            break
        if state_dir is not None and done % save_every(cfg) == 0 and done < cfg.iterations:
            save_round_state(
                state_dir,
                done=done,
                learners=learners,
                stops={"s": stop},
                extra={"sums": sums, "seconds": before + time.perf_counter() - t0, **carried},
                gen=gen,
            )
            if log is not None:  # the log on disk reaches as far as the state a resume takes
                log.flush()
    means = {k: v / max(done, 1) for k, v in sums.items()}
    means["seconds"] = before + time.perf_counter() - t0
    stop.restore_best()
    means["iterations"] = float(done)
    means |= {f"{PASSES_KEY}:{p}": float(n) for p, n in ran.items()}
    return s_learn.ema, (a_learn.ema if a_learn is not None else None), means


def is_gain(value: float, anchor: float | None, min_delta: float) -> bool:
    """Whether a round's val score counts as a gain: below (1 - ``min_delta``) times
    ``anchor``, the score of the last gain (None: the round's first score)."""
    return anchor is None or value < anchor * (1.0 - min_delta)


class RoundStop:
    """Scores the EMA student every ``cfg.val_every`` iterations and keeps the best EMAs."""

    def __init__(
        self,
        cfg: DistillConfig,
        score: Callable[[TrajectoryModel], float] | None,
        *learners: Learner[TrajectoryModel] | None,
        tag: dict[str, Any] | None = None,
    ) -> None:
        self.cfg, self.score = cfg, score
        self.tag = tag or {}  # written into each score's log line (a sweep's lambda)
        self.learners = [lr for lr in learners if lr is not None]
        self.best: float | None = None  # the lowest score: its EMA weights are kept
        self.anchor: float | None = None  # the score of the last improvement by min_delta
        self.best_states: list[dict[str, torch.Tensor]] = []
        self.stale = 0

    def check(self, done: int, log: IO[str] | None) -> bool:
        """After ``done`` iterations: score if due; True when the round should end."""
        every = self.cfg.val_every
        if self.score is None or every is None or done % every:
            return False
        value = self.score(self.learners[0].ema)
        if log is not None:
            event = {"event": "round_val", "iter": done, "score": value, **self.tag}
            log.write(json.dumps(event) + "\n")
        if self.best is None or value < self.best:
            self.best = value
            self.best_states = [
                {k: v.clone() for k, v in lr.ema.state_dict().items()} for lr in self.learners
            ]
        if is_gain(value, self.anchor, self.cfg.round_min_delta):
            self.anchor, self.stale = value, 0
            return False
        self.stale += 1
        return self.stale >= self.cfg.round_patience

    def restore_best(self) -> None:
        for learner, state in zip(self.learners, self.best_states, strict=False):
            learner.ema.load_state_dict(state)

    def state(self, prefix: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """The best score, the stale count and the best EMA weights (for a mid-round save)."""
        tensors = {
            f"{prefix}best{i}.{k}": v
            for i, st in enumerate(self.best_states)
            for k, v in st.items()
        }
        meta = {"best": self.best, "anchor": self.anchor, "stale": self.stale}
        return tensors, {**meta, "kept": len(self.best_states)}

    def load_state(
        self, prefix: str, tensors: dict[str, torch.Tensor], meta: dict[str, Any]
    ) -> None:
        self.best, self.stale = meta["best"], meta["stale"]
        self.anchor = meta.get("anchor", self.best)  # saved before min_delta: the best
        self.best_states = []
        for i in range(meta["kept"]):
            head = f"{prefix}best{i}."
            self.best_states.append(
                {k[len(head) :]: v for k, v in tensors.items() if k.startswith(head)}
            )


def save_every(cfg: DistillConfig) -> int:
    """Iterations between mid-round saves: at every val score, else every 100."""
    return cfg.val_every or 100


def save_round_state(
    where: Path,
    *,
    done: int,
    learners: dict[str, Learner[TrajectoryModel]],
    stops: dict[str, RoundStop],
    extra: dict[str, Any],
    gen: torch.Generator,
) -> None:
    """A round's progress after ``done`` iterations, crash-safe (``where/state/``):
    every learner (weights, EMA, AdamW moments, schedule), every stop rule (best
    EMA weights so far), the batch generator and torch's global generator (dropout)."""
    tensors: dict[str, torch.Tensor] = {"rng": gen.get_state(), "global_rng": torch.get_rng_state()}
    meta: dict[str, Any] = {"done": done, "extra": extra, "learners": {}, "stops": {}}
    for name, learner in learners.items():
        t, m = learner.state()
        tensors.update({f"{name}.{k}": v for k, v in t.items()})
        meta["learners"][name] = m
    for name, stop in stops.items():
        t, m = stop.state(f"{name}.")
        tensors.update(t)
        meta["stops"][name] = m
    save_state(where, tensors, meta)


def load_round_state(
    where: Path,
    *,
    learners: dict[str, Learner[TrajectoryModel]],
    stops: dict[str, RoundStop],
    gen: torch.Generator,
) -> tuple[int, dict[str, Any]] | None:
    """Restore what :func:`save_round_state` wrote; None when there is no saved state.
    Returns the iterations done and the ``extra`` record."""
    found = latest_state(where)
    if found is None:
        return None
    tensors, meta = load_state(found)
    if set(meta["learners"]) != set(learners) or set(meta["stops"]) != set(stops):
        raise ValueError(f"{found} holds the state of another round (learners {meta['learners']})")
    for name, learner in learners.items():
        head = f"{name}."
        mine = {k[len(head) :]: v for k, v in tensors.items() if k.startswith(head)}
        learner.load_state(
            {k: v for k, v in mine.items() if not k.startswith("best")}, meta["learners"][name]
        )
    for name, stop in stops.items():
        stop.load_state(f"{name}.", tensors, meta["stops"][name])
    gen.set_state(tensors["rng"])
    torch.set_rng_state(tensors["global_rng"])
    return int(meta["done"]), meta["extra"]


def clear_round_state(where: Path) -> None:
    """Drop a finished round's mid-round state (its checkpoints hold the result)."""
    for name in (STATE_DIR, STATE_DIR + ".old", STATE_DIR + ".tmp"):
        shutil.rmtree(where / name, ignore_errors=True)


def val_metrics(
    model: TrajectoryModel,
    val_set: WindowSet,
    idx: np.ndarray,
    steps: int,
    cfg: DistillConfig,
    precision: str,
) -> dict[str, float]:
    return evaluate_windows(
        model,
        val_set,
        idx,
        num_samples=cfg.val_samples,
        steps=steps,
        seed=cfg.seed,
        precision=precision,
    )


@dataclass(frozen=True)
class Provenance:
    """Where a distillation run's models come from, recorded in every card it writes."""

    data: dict[str, Any] = field(default_factory=dict)
    preset: str | None = None
    ablation: str | None = None
    student_parent: str | None = None  # weights sha256 of the pretrained small model
    teacher_source: str | None = None  # weights sha256 of the large teacher


@dataclass
class _Chain:
    """The state handed from round to round."""

    cfg: DistillConfig
    conv: str  # the sampler convention the students are trained for
    template: Card  # the fields every card of the run shares
    teacher: TrajectoryModel
    student: TrajectoryModel
    gen: torch.Generator
    parent: dict[str, str | None]  # role -> weights sha256 the next round starts from
    teachers_from: Path | None
    device: torch.device

    def load(self, path: Path) -> TrajectoryModel:
        """A checkpoint of this run (or of ``teachers_from``), on the run's device."""
        return checkpoint.load_checkpoint(path)[0].to(self.device)


def card_template(
    cfg: DistillConfig,
    origin: Provenance,
    teacher_steps: int,
    device: str,
    teacher: TrajectoryModel | None = None,
) -> Card:
    """The fields every card of the run shares; each round sets its role, steps and round
    (``teacher``: how the frozen encoder's context was computed is recorded)."""
    native = False  # the caller's teacher is read where it is, not moved
    if teacher is not None:
        native = fused.frozen_context(teacher.encoder, device, "fp32") is not None
    return Card(
        role="student",
        steps=teacher_steps,
        method=cfg.method,
        data=origin.data,
        preset=origin.preset,
        ablation=origin.ablation,
        student_parent=origin.student_parent,
        teacher_source=origin.teacher_source,
        lam=cfg.lam,
        target=cfg.target,
        distill_config=cfg.to_dict(),
        ema_warmup=True,
        precision={
            "train": resolve_precision(cfg.precision, device),
            # the frozen teacher's passes and the accelerated teacher's step
            "teacher": resolve_precision(cfg.teacher_passes, device),
            "val_student": "fp32",
            "val_teacher": resolve_precision(cfg.eval_precision, device),
            "compile": "eager",
            "dropout": dropout.impl_for(device, resolve_precision(cfg.precision, device)),
            # where the masks are native, the attention weights are dropped by them too
            "attention_dropout": dropout.impl_for(device, resolve_precision(cfg.precision, device)),
            "frozen_encoder": "native" if native else "torch",
        },
    )


def trained_card(
    card: Card, model: TrajectoryModel, cfg: DistillConfig, device: str | torch.device
) -> Card:
    """``card`` with how ``model``'s denoiser trunk ran in training (``precision["trunk"]``:
    cddm.model.trunk's native layers for the small model, torch's for the large). An
    accelerated teacher's card (role teacher) says it trained at ``cfg.teacher_precision``."""
    how = dict(card.precision or {})
    train = resolve_precision(cfg.precision, device)
    if card.role == "teacher":
        train = resolve_precision(cfg.teacher_precision, device)
        impl = dropout.impl_for(device, train)
        how |= {"train": train, "dropout": impl, "attention_dropout": impl}
    how["trunk"] = trunk.impl_for(model.denoiser, device, train)
    return card.with_(precision=how)


def _round0(template: Card) -> Card:
    """The pretrained small model, published as round 0 at the teacher's step count."""
    return template.with_(
        method="pretrain",
        round=0,
        lam=None,
        target=None,
        distill_config=None,
        ema_warmup=None,
        precision=None,
    )


def round_dir(out: Path, n: int, k: int) -> Path:
    return out / f"round{n:02d}-k{k}"


def _check_inputs(
    cfg: DistillConfig, teacher: TrajectoryModel, student: TrajectoryModel | None
) -> TrajectoryModel:
    """The small model to distil; CPD needs one pretrained on the teacher's frozen encoder."""
    if cfg.method == "pd":
        return teacher
    if student is None:
        raise ValueError("method cpd needs a student (the pretrained small model)")
    for (name, a), b in zip(
        teacher.encoder.state_dict().items(), student.encoder.state_dict().values(), strict=True
    ):
        if not same_frozen_weights(a, b):
            raise ValueError(
                f"student and teacher encoders differ ({name}): the student "
                "must be pretrained with the teacher's frozen encoder"
            )
    return student


def same_frozen_weights(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether two copies of the frozen encoder's tensor are the same weights: equal, or
    equal once both are rounded to fp16, as a run restored from a parked fp16 snapshot
    holds them (``cddm.training.snapshot``; ETH's CPD chain from its round 3 on). Another
    encoder differs far beyond that rounding."""
    if torch.equal(a, b):
        return True
    return a.is_floating_point() and torch.equal(a.half(), b.half())


def refuse_another_record(out: Path, wanted: dict[str, Any]) -> dict[str, Any] | None:
    """The record ``out`` holds (None: none yet), refused where it is of another run than
    ``wanted`` (its stop rule aside). Reads only."""
    record = out / "config.json"
    if not record.is_file():
        return None
    had: dict[str, Any] = json.loads(record.read_text())
    # a record written before a setting existed has that setting's default
    with contextlib.suppress(TypeError, ValueError, KeyError):
        had["distill_config"] = DistillConfig(**had["distill_config"]).to_dict()
    if without_stop_rule(had) != without_stop_rule(wanted):
        raise ValueError(
            f"{out} holds a run with another configuration ({record}); use a new --out directory"
        )
    return had


@dataclass(frozen=True)
class RecordPlan:
    """What :func:`check_record` would do to a run directory's record: the stop rule the
    run goes on with, the events to log and the record to write (None: none)."""

    out: Path
    rule: dict[str, Any]
    events: list[dict[str, Any]]
    write: dict[str, Any] | None

    def apply(self) -> dict[str, Any]:
        """Log the events and write the record; returns the stop rule."""
        if self.events:
            with (self.out / "log.jsonl").open("a") as log:
                for ev in self.events:
                    log.write(json.dumps(ev) + "\n")
        if self.write is not None:
            (self.out / "config.json").write_text(json.dumps(self.write, indent=2) + "\n")
        return self.rule


def plan_record(out: Path, wanted: dict[str, Any], *, keep_stop_rule: bool = True) -> RecordPlan:
    """:func:`check_record` without touching ``out`` (reads only): a caller that checks
    several directories together applies the plans once every one has passed."""
    given = {k: wanted["distill_config"][k] for k in STOP_RULE}
    had = refuse_another_record(out, wanted)
    if had is None:
        return RecordPlan(out, given, [], wanted)
    kept = {k: had["distill_config"][k] for k in STOP_RULE}
    rule = kept if keep_stop_rule else given
    events = []
    if kept != given:
        event = "stop_rule_kept" if keep_stop_rule else "stop_rule_changed"
        events.append({"event": event, "from_to": {k: [kept[k], given[k]] for k in STOP_RULE}})
    taken = {
        k: [had["distill_config"][k], wanted["distill_config"][k]]
        for k in TAKEN_ON_RESUME
        if had["distill_config"][k] != wanted["distill_config"][k]
    }
    if taken:
        events.append({"event": "resume_changed", "from_to": taken})
    # the record keeps what the run started with for TAKEN_ON_RESUME (each round's report
    # says what it ran), and the stop rule it goes on with
    started = {k: had["distill_config"][k] for k in TAKEN_ON_RESUME}
    now = {**wanted, "distill_config": {**wanted["distill_config"], **rule, **started}}
    return RecordPlan(out, rule, events, now if now != had else None)


def check_record(
    out: Path, wanted: dict[str, Any], *, keep_stop_rule: bool = True
) -> dict[str, Any]:
    """Refuse to continue a run directory that holds another configuration.

    Returns the stop rule (``STOP_RULE``'s settings) the run goes on with. A resumed
    run keeps the rule it started with (``keep_stop_rule``): a preset whose rule
    changed between sessions does not change a chain mid-way, and its rounds stay
    comparable. With ``keep_stop_rule=False`` (an explicit ``--round-patience`` or
    ``--round-min-delta``) the new rule is taken. ``TAKEN_ON_RESUME``'s settings are
    taken as given, and the record keeps those the run started with: each round's
    report says what it ran (``teacher_precision``, ``teacher_passes``). Every
    difference is logged.
    """
    return plan_record(out, wanted, keep_stop_rule=keep_stop_rule).apply()


# The settings that only decide when a round ends: a resumed run keeps those it started
# with unless told otherwise (:func:`check_record`); the rounds trained are what they are.
STOP_RULE = ("round_patience", "round_min_delta")
# Settings a resumed run takes as given: how fast the machine it landed on runs the large
# model (bf16 where native) is not a property of the run; each round reports its own.
TAKEN_ON_RESUME = ("teacher_precision",)


def without_stop_rule(record: dict[str, Any]) -> dict[str, Any]:
    """``record`` without the settings a resumed run may differ in (its stop rule and
    ``TAKEN_ON_RESUME``)."""
    free = STOP_RULE + TAKEN_ON_RESUME
    cfg = {k: v for k, v in record.get("distill_config", {}).items() if k not in free}
    return {**record, "distill_config": cfg}


def _check_clash(
    out: Path, schedule_k: list[int], registry: Registry | None, model_name: str | None
) -> None:
    """Refuse, before training, rounds whose versions the registry model already has."""
    if registry is None or model_name is None or model_name not in registry.models():
        return
    have = set(registry.versions(model_name))
    clash = [
        version_name(n, role, k)
        for n, k in enumerate(schedule_k, start=1)
        for role in ("student", "teacher")
        if not (round_dir(out, n, k) / "report.json").is_file() and version_name(n, role, k) in have
    ]
    if clash:
        raise ValueError(
            f"registry model {model_name!r} already has {clash}; choose another --model-name"
        )


def _publish(registry: Registry, model_name: str, model: TrajectoryModel, card: Card) -> None:
    """Publish ``card.version_name()`` unless the registry has it already (a resumed run)."""
    have = registry.versions(model_name) if model_name in registry.models() else []
    if card.version_name() not in have:
        registry.publish(model_name, card.version_name(), model, card)


def _publish_round(registry: Registry, model_name: str, rdir: Path, roles: list[str]) -> None:
    """Publish a finished round's checkpoints (those not in the registry yet)."""
    for role in roles:
        model, card = checkpoint.load_checkpoint(rdir / role)
        _publish(registry, model_name, model, card)


def _resume_round(chain: _Chain, rdir: Path) -> dict[str, Any]:
    """Load a round finished earlier and hand over from it as if it had just run."""
    done: dict[str, Any] = json.loads((rdir / "report.json").read_text())
    chain.parent = done["parents_after"]
    student_m = chain.load(rdir / "student")
    chain.student = trainable_copy(student_m, chain.conv)
    if (rdir / "teacher").is_dir():
        chain.teacher = frozen_copy(chain.load(rdir / "teacher"))
    elif chain.cfg.method == "pd":
        chain.teacher = frozen_copy(student_m)
    elif chain.teachers_from is not None:
        chain.teacher = frozen_copy(chain.load(chain.teachers_from / rdir.name / "teacher"))
    rng = checkpoint.load_tensors(rdir / "rng.safetensors")
    chain.gen.set_state(rng["rng"])
    if "global_rng" in rng:  # dropout's generator, as the round left it
        torch.set_rng_state(rng["global_rng"])
    clear_round_state(rdir)  # a stop between the report and its clearing left it behind
    return done


def _hand_over(
    chain: _Chain, s_ema: TrajectoryModel, a_ema: TrajectoryModel | None, rdir: Path
) -> None:
    """The next round's teacher and student."""
    if a_ema is not None:
        chain.teacher = frozen_copy(a_ema)
    elif chain.cfg.method == "pd":
        chain.teacher = frozen_copy(s_ema)
    elif chain.teachers_from is not None:
        chain.teacher = frozen_copy(chain.load(chain.teachers_from / rdir.name / "teacher"))
    chain.student = trainable_copy(s_ema, chain.conv)


def _run_round(
    chain: _Chain,
    n: int,
    k: int,
    rdir: Path,
    sets: tuple[WindowSet, WindowSet, np.ndarray],
    log: IO[str],
    progress: bool,
) -> dict[str, Any]:
    """Train round ``n`` (student steps ``k``), save its checkpoints and report, hand over."""
    cfg = chain.cfg
    train_set, val_set, val_idx = sets
    co_distil = cfg.method == "cpd" and cfg.accelerate and chain.teachers_from is None
    accel = trainable_copy(chain.teacher, chain.conv) if co_distil else None

    # The round's length is chosen on its own val subset, not on the one reported.
    select_idx = val_subset(val_set, cfg.val_windows, cfg.seed + 1)

    def score(model: TrajectoryModel) -> float:
        res = val_metrics(model, val_set, select_idx, k, cfg, "fp32")
        return res["min_ade"] + res["min_fde"]

    s_ema, a_ema, means = distill_round(
        cfg,
        teacher=chain.teacher,
        student=chain.student,
        accelerate=accel,
        student_steps=k,
        train_set=train_set,
        gen=chain.gen,
        progress=progress,
        log=log,
        score=score if cfg.val_every is not None else None,
        state_dir=rdir,
    )
    seconds = means.pop("seconds")  # the round's training time, across restarts
    iterations = int(means.pop("iterations"))
    ran = {k.split(":", 1)[1]: int(means.pop(k)) for k in list(means) if k.startswith(PASSES_KEY)}
    s_val = val_metrics(s_ema, val_set, val_idx, k, cfg, "fp32")
    rep: dict[str, Any] = {
        "round": n,
        "steps": k,
        "seconds": seconds,
        "iterations": iterations,
        "losses": means,
        "student_val": s_val,
        "samplers": {"student_val": eval_sampler(s_ema)},  # cddm.eval.evaluate.eval_sampler
        # the teacher's passes as this round ended, and its iterations at each precision
        # (a round resumed on another machine may have run its earlier part at another)
        "teacher_precision": resolve_precision(cfg.teacher_passes, chain.device),
        PASSES_KEY: ran,
        "student_precision": resolve_precision(cfg.precision, chain.device),  # its training
    }
    common = chain.template.with_(round=n, steps=k)
    s_card = common.with_(
        role="student",
        parent=chain.parent["student"],
        metrics={f"val_{m}@{k}": v for m, v in s_val.items()},
    )
    s_card = trained_card(s_card, s_ema, cfg, chain.device)
    s_full = checkpoint.save_checkpoint(rdir / "student", s_ema, s_card)
    versions = {"student": s_full.version_name()}
    if a_ema is not None:
        a_val = val_metrics(a_ema, val_set, val_idx, k, cfg, cfg.eval_precision)
        rep["teacher_val"] = a_val
        rep["samplers"]["teacher_val"] = eval_sampler(a_ema, cfg.eval_precision)
        a_card = common.with_(
            role="teacher",
            parent=chain.parent["teacher"],
            metrics={f"val_{m}@{k}": v for m, v in a_val.items()},
        )
        a_card = trained_card(a_card, a_ema, cfg, chain.device)
        a_full = checkpoint.save_checkpoint(rdir / "teacher", a_ema, a_card)
        versions["teacher"] = a_full.version_name()
        chain.parent["teacher"] = a_full.weights_sha256
    chain.parent["student"] = s_full.weights_sha256
    checkpoint.save_tensors(
        rdir / "rng.safetensors",
        {"rng": chain.gen.get_state(), "global_rng": torch.get_rng_state()},
    )
    rep["versions"] = versions
    rep["parents_after"] = dict(chain.parent)
    (rdir / "report.json").write_text(json.dumps(rep, indent=2) + "\n")
    clear_round_state(rdir)
    _hand_over(chain, s_ema, a_ema, rdir)
    return rep


def distill(
    cfg: DistillConfig,
    *,
    teacher: TrajectoryModel,
    teacher_card: Card,
    student: TrajectoryModel | None,
    train_set: WindowSet,
    val_set: WindowSet,
    out: Path,
    provenance: Provenance | None = None,
    registry: Registry | None = None,
    model_name: str | None = None,
    progress: bool = True,
    teachers_from: Path | None = None,
    device: str = "cpu",
    keep_stop_rule: bool = True,
) -> list[dict[str, Any]]:
    """Run every round from the teacher's steps / 2 down to ``cfg.final_steps``.

    ``teachers_from``: an earlier CPD run directory whose accelerated teachers
    supervise the rounds instead of co-distilling new ones (same chain, only
    the student trains; for lambda sweeps and target variants on a budget).
    ``device``: where the models train ("cpu", "cuda"); checkpoints are saved from the CPU.
    ``keep_stop_rule``: a resumed run keeps the stop rule it started with (:func:`check_record`).
    """
    out.mkdir(parents=True, exist_ok=True)
    with exclusive(out):  # before anything is written: a refused run changes nothing
        # Dropout draws from torch's global generator, which is seeded at random per
        # process: seed it, or two runs of one configuration differ.
        torch.manual_seed(cfg.seed)
        origin = provenance or Provenance()
        teacher_steps = teacher_card.steps  # the schedule starts from the card, never a file name
        schedule_k = round_schedule(teacher_steps, cfg.final_steps)
        student = _check_inputs(cfg, teacher, student)
        _check_clash(out, schedule_k, registry, model_name)  # first: a refused run writes nothing
        record = {
            "distill_config": cfg.to_dict(),
            "teacher": teacher_card.weights_sha256,
            "teachers_from": str(teachers_from) if teachers_from else None,
        }
        cfg = replace(cfg, **check_record(out, record, keep_stop_rule=keep_stop_rule))
        template = card_template(cfg, origin, teacher_steps, device, teacher)
        conv = "paper" if cfg.target == "paper" else "standard"
        chain = _Chain(
            cfg=cfg,
            conv=conv,
            template=template,
            teacher=frozen_copy(teacher).to(device),
            student=trainable_copy(student, conv).to(device),
            gen=torch.Generator().manual_seed(cfg.seed),
            parent={"student": origin.student_parent, "teacher": teacher_card.weights_sha256},
            teachers_from=teachers_from,
            device=torch.device(device),
        )
        if not cfg.init_student:
            _reinit(chain.student, cfg.seed)
        full_chain = cfg.method == "cpd" and cfg.accelerate and cfg.init_student
        if registry is not None and model_name is not None and full_chain and teachers_from is None:
            # Round 0: the pretrained small model serves the teacher's step count.
            _publish(registry, model_name, student, _round0(template))
        val_idx = val_subset(val_set, cfg.val_windows, cfg.seed)
        reports: list[dict[str, Any]] = []
        with (out / "log.jsonl").open("a") as log:
            for n, k in enumerate(schedule_k, start=1):
                rdir = round_dir(out, n, k)
                if (rdir / "report.json").is_file():  # finished earlier: resume after it
                    rep = _resume_round(chain, rdir)
                else:
                    rep = _run_round(
                        chain, n, k, rdir, (train_set, val_set, val_idx), log, progress
                    )
                    log.write(json.dumps({"event": "round", **rep}) + "\n")
                    log.flush()
                    if progress:
                        brief = {"round": n, "steps": k, "seconds": round(rep["seconds"], 1)}
                        tqdm.write(json.dumps({**brief, "student_val": rep["student_val"]}))
                if registry is not None and model_name is not None:  # also after a crash
                    _publish_round(registry, model_name, rdir, list(rep["versions"]))
                reports.append(rep)
        return reports


PRESETS: dict[str, DistillConfig] = {
    "smoke": DistillConfig(iterations=3, batch_size=16, val_windows=8, val_samples=4),
    # ~0.8 s per CPD iteration here (two H=256 teacher passes, one H=256 and one
    # H=16 training pass at batch 128): ~2 min per round, ~12 min for 128 -> 2.
    "cpu": DistillConfig(iterations=120, batch_size=128, val_windows=128, eval_precision="auto"),
    "paper": DistillConfig(iterations=4000),
    # Rounds as long as val keeps improving (scored every 100 iterations, up to 4,000).
    # The learning rate still decays linearly over the 4,000: a round that stops after
    # 400-1,400 iterations (400 at the fewest, patience 3 below) trains at ~65-100% of the
    # peak rate, its EMA (and the pick of its best score) doing the averaging that a full
    # decay would; a decay over the rounds' real length did no better on val
    # (scripts/round_schedule_ab.sh, docs/results.md "Round learning-rate schedule").
    # A score counts as better when it is 0.25% below the last better one: without that,
    # eth's first CPD round went on past 1,100 iterations (~5 s each here) on gains of
    # 0.01-0.02% a check, where the rounds were planned at ~600 (above).
    # Patience 3 (it was 5): in rounds run 1,200 iterations past any stop
    # (scripts/round_length.py, docs/results.md "Round length"), patience 3 kept the
    # student patience 5 kept in all three (PD 4 -> 2 and 16 -> 8, CPD 64 -> 32 on
    # nuScenes), by the rule stated before the CPD result; it saves 2 of a round's 6
    # checks. Runs started under patience 5 keep it when resumed (check_record).
    # The large model's passes in bf16 where native (teacher_precision): on an
    # AVX512-BF16 CPU (Zen 5, one thread) a CPD iteration ran 3.4x faster and the K = 2
    # student's val did not move (KIND=teacher-precision scripts/check_impl.sh,
    # docs/results.md).
    "full": DistillConfig(
        iterations=4000,
        val_every=100,
        round_patience=3,
        round_min_delta=0.0025,
        val_windows=256,
        eval_precision="auto",
        teacher_precision="auto",
    ),
    "gpu": DistillConfig(
        iterations=4000,
        val_every=100,
        round_patience=3,  # as "full"
        round_min_delta=0.0025,
        val_windows=512,
        precision="auto",
        eval_precision="auto",
        teacher_precision="auto",
    ),
}

ABLATIONS = ("none", "no-collab-accel", "no-collab-compress", "no-data-reg", "no-init")


def apply_ablation(cfg: DistillConfig, ablation: str, teacher_steps: int) -> DistillConfig:
    """The Table V ablations as settings (see the module docstring).

    ``no-collab-compress`` and ``no-init`` distil the small model directly at
    the last round, so they take the accelerated teacher of the step count
    just above ``final_steps`` (e.g. the 8-step one for K = 4).
    """
    if ablation not in ABLATIONS:
        raise ValueError(f"ablation must be one of {ABLATIONS}, got {ablation!r}")
    if ablation == "no-collab-accel":
        return replace(cfg, method="pd")
    if ablation == "no-data-reg":
        return replace(cfg, lam=0.0)
    if ablation in ("no-collab-compress", "no-init"):
        if teacher_steps != 2 * cfg.final_steps:
            raise ValueError(
                f"ablation {ablation} distils in one round: give a teacher with "
                f"{2 * cfg.final_steps} steps (got {teacher_steps})"
            )
        return replace(cfg, accelerate=False, init_student=ablation != "no-init")
    return cfg
