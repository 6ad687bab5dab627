"""Collaborative Progressive Distillation (paper Algorithm 1), PD, and the
Table V ablations (``cddm distill``).

Round n halves the student's steps K. In every iteration (Algorithm 1):
the frozen teacher takes two DDIM half-steps to build the target
(``distill_target.distillation_target``); the student (H=16) regresses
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
the command is run again (resume at round granularity).
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from cddm.data.features import collate
from cddm.data.windows import WindowSet
from cddm.diffusion import losses
from cddm.diffusion.target import TARGETS, Target, distillation_target
from cddm.eval.evaluate import evaluate_windows, val_subset
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.registry import Registry
from cddm.training.pretrain import ema_update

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
    eval_precision: str = "fp32"  # for the large model's val metrics

    def __post_init__(self) -> None:
        if self.method not in ("cpd", "pd"):
            raise ValueError(f"DistillConfig.method must be cpd or pd, got {self.method!r}")
        if self.target not in TARGETS:
            raise ValueError(f"DistillConfig.target must be one of {TARGETS}, got {self.target!r}")
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"DistillConfig.lam must be in [0, 1], got {self.lam}")
        for name in ("final_steps", "iterations", "batch_size", "val_windows", "val_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"DistillConfig.{name} must be >= 1, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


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


def _frozen(model: TrajectoryModel) -> TrajectoryModel:
    m = copy.deepcopy(model).eval()
    for p in m.parameters():
        p.requires_grad_(False)
    return m


def _trainable(model: TrajectoryModel, convention: str) -> TrajectoryModel:
    """A copy whose denoiser trains and whose encoder stays frozen (eval)."""
    m = copy.deepcopy(model)
    m.config = replace(m.config, sampler=convention)
    m.train()
    m.encoder.eval()
    for p in m.encoder.parameters():
        p.requires_grad_(False)
    for p in m.denoiser.parameters():
        p.requires_grad_(True)
    return m


def _reinit(model: TrajectoryModel, seed: int) -> None:
    torch.manual_seed(seed)
    for mod in model.denoiser.modules():
        if isinstance(mod, nn.Linear | nn.LayerNorm):
            mod.reset_parameters()


class _Learner:
    """A trained denoiser with its optimiser, EMA and linear lr decay."""

    def __init__(self, model: TrajectoryModel, cfg: DistillConfig, total: int) -> None:
        self.model, self.cfg, self.total = model, cfg, total
        self.params = [p for p in model.denoiser.parameters()]
        self.opt = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.ema = _frozen(model)

    def step(self, loss: torch.Tensor, it: int) -> None:
        for g in self.opt.param_groups:
            g["lr"] = self.cfg.lr * (1.0 - it / self.total)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip)
        self.opt.step()
        ema_update(self.ema, self.model, self.cfg.ema_decay, it)


def _velocity(
    model: TrajectoryModel, z: torch.Tensor, label: torch.Tensor, *, f: torch.Tensor
) -> torch.Tensor:
    return model.velocity(z, label, f)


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
    log: Any = None,
) -> tuple[TrajectoryModel, TrajectoryModel | None, dict[str, float]]:
    """One round; returns the EMA student, the EMA accelerated teacher and mean losses."""
    s_learn = _Learner(student, cfg, cfg.iterations)
    a_learn = _Learner(accelerate, cfg, cfg.iterations) if accelerate is not None else None
    conv = teacher.config.sampler
    sums = {"student": 0.0, "student_teacher": 0.0, "student_true": 0.0, "accelerate": 0.0}
    n = len(train_set)
    bar = tqdm(range(cfg.iterations), desc=f"K={student_steps}", disable=not progress, leave=False)
    for it in bar:
        idx = torch.randint(0, n, (cfg.batch_size,), generator=gen).numpy()
        batch = collate(train_set, idx, rotate=True, generator=gen)
        with torch.no_grad():
            f = teacher.encode(batch)
        t = losses.discrete_times(len(idx), student_steps, gen)
        eps = torch.randn(batch.fut_vel.shape, generator=gen)
        tgt = distillation_target(
            partial(_velocity, teacher, f=f),
            y0=batch.fut_vel,
            eps=eps,
            t=t,
            student_steps=student_steps,
            target=cfg.target,
            teacher_convention=conv,
        )
        v_s = student.velocity(tgt.z_t, tgt.label, f)
        l_teacher = torch.mean((v_s - tgt.v_teacher) ** 2)
        l_true = torch.mean((v_s - tgt.v_true) ** 2)
        loss = (1.0 - cfg.lam) * l_teacher + cfg.lam * l_true
        s_learn.step(loss, it)
        sums["student"] += loss.item()
        sums["student_teacher"] += l_teacher.item()
        sums["student_true"] += l_true.item()
        if a_learn is not None and accelerate is not None:
            v_a = accelerate.velocity(tgt.z_t, tgt.label, f)
            l_a = torch.mean((v_a - tgt.v_teacher) ** 2)
            a_learn.step(l_a, it)
            sums["accelerate"] += l_a.item()
        bar.set_postfix(loss=f"{loss.item():.4f}")
        if log is not None and it % 25 == 0:
            log.write(
                json.dumps(
                    {
                        "event": "iter",
                        "steps": student_steps,
                        "iter": it,
                        "loss": loss.item(),
                        "l_teacher": l_teacher.item(),
                        "l_true": l_true.item(),
                    }
                )
                + "\n"
            )
    means = {k: v / cfg.iterations for k, v in sums.items()}
    return s_learn.ema, (a_learn.ema if a_learn is not None else None), means


def _val(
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


def _publish_round(
    registry: Registry, model_name: str, rdir: Path, versions: dict[str, str]
) -> None:
    """Publish a finished round's checkpoints (those not in the registry yet)."""
    have = set(registry.versions(model_name)) if model_name in registry.models() else set()
    for role, version in versions.items():
        if version not in have:
            model, card = checkpoint.load_checkpoint(rdir / role)
            keep = {
                k: v
                for k, v in card.items()
                if k not in ("config", "hidden", "parameters", "package_version", "weights_sha256")
            }
            registry.publish(model_name, version, model, keep)


def distill(
    cfg: DistillConfig,
    *,
    teacher: TrajectoryModel,
    teacher_card: dict[str, Any],
    student: TrajectoryModel | None,
    train_set: WindowSet,
    val_set: WindowSet,
    out: Path,
    card: dict[str, Any],
    registry: Registry | None = None,
    model_name: str | None = None,
    progress: bool = True,
    teachers_from: Path | None = None,
) -> list[dict[str, Any]]:
    """Run every round from the teacher's steps / 2 down to ``cfg.final_steps``.

    ``teachers_from``: an earlier CPD run directory whose accelerated teachers
    supervise the rounds instead of co-distilling new ones (same chain, only
    the student trains; for lambda sweeps and target variants on a budget).
    """
    out.mkdir(parents=True, exist_ok=True)
    teacher_steps = int(teacher_card["steps"])
    schedule_k = round_schedule(teacher_steps, cfg.final_steps)
    conv = "paper" if cfg.target == "paper" else "standard"
    if cfg.method == "pd":
        student = teacher
    if student is None:
        raise ValueError("method cpd needs a student (the pretrained small model)")
    if cfg.method == "cpd":
        for (name, a), b in zip(
            teacher.encoder.state_dict().items(), student.encoder.state_dict().values(), strict=True
        ):
            if not torch.equal(a, b):
                raise ValueError(
                    f"student and teacher encoders differ ({name}): the student "
                    "must be pretrained with the teacher's frozen encoder"
                )
    record = out / "config.json"
    wanted = {
        "distill_config": cfg.to_dict(),
        "teacher": teacher_card.get("weights_sha256"),
        "teachers_from": str(teachers_from) if teachers_from else None,
    }
    if record.is_file():
        had = json.loads(record.read_text())
        if had != wanted:
            raise ValueError(
                f"{out} holds a run with another configuration ({record}); "
                "use a new --out directory"
            )
    else:
        record.write_text(json.dumps(wanted, indent=2) + "\n")
    if registry is not None and model_name is not None and model_name in registry.models():
        have = set(registry.versions(model_name))
        clash = [
            f"r{n:02d}-{role}-k{k}"
            for n, k in enumerate(schedule_k, start=1)
            for role in ("student", "teacher")
            if not (out / f"round{n:02d}-k{k}" / "report.json").is_file()
            and f"r{n:02d}-{role}-k{k}" in have
        ]
        if clash:
            raise ValueError(
                f"registry model {model_name!r} already has {clash}; choose another --model-name"
            )
    teacher = _frozen(teacher)
    initial_student = student
    student = _trainable(student, conv)
    if not cfg.init_student:
        _reinit(student, cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    val_idx = val_subset(val_set, cfg.val_windows, cfg.seed)
    parent = {"student": card.get("student_parent"), "teacher": teacher_card.get("weights_sha256")}
    reports: list[dict[str, Any]] = []
    full_chain = cfg.method == "cpd" and cfg.accelerate and cfg.init_student
    if registry is not None and model_name is not None and full_chain and teachers_from is None:
        # Round 0: the pretrained small model serves the teacher's step count.
        v0 = f"r00-student-k{teacher_steps}"
        if v0 not in (registry.versions(model_name) if model_name in registry.models() else []):
            registry.publish(
                model_name,
                v0,
                initial_student,
                {
                    **card,
                    "method": "pretrain",
                    "role": "student",
                    "round": 0,
                    "steps": teacher_steps,
                    "parent": None,
                    "lambda": None,
                },
            )
    log = (out / "log.jsonl").open("a")
    for n, k in enumerate(schedule_k, start=1):
        rdir = out / f"round{n:02d}-k{k}"
        if (rdir / "report.json").is_file():  # finished earlier: resume after it
            done = json.loads((rdir / "report.json").read_text())
            parent = done["parents_after"]
            student_m, _ = checkpoint.load_checkpoint(rdir / "student")
            student = _trainable(student_m, conv)
            if (rdir / "teacher").is_dir():
                teacher = _frozen(checkpoint.load_checkpoint(rdir / "teacher")[0])
            elif cfg.method == "pd":
                teacher = _frozen(student_m)
            elif teachers_from is not None:
                teacher = _frozen(
                    checkpoint.load_checkpoint(teachers_from / rdir.name / "teacher")[0]
                )
            gen.set_state(checkpoint.load_tensors(rdir / "rng.safetensors")["rng"])
            if registry is not None and model_name is not None:  # a crash after the report
                _publish_round(registry, model_name, rdir, done["versions"])
            reports.append(done)
            continue
        t0 = time.perf_counter()
        co_distil = cfg.method == "cpd" and cfg.accelerate and teachers_from is None
        accel = _trainable(teacher, conv) if co_distil else None
        s_ema, a_ema, means = distill_round(
            cfg,
            teacher=teacher,
            student=student,
            accelerate=accel,
            student_steps=k,
            train_set=train_set,
            gen=gen,
            progress=progress,
            log=log,
        )
        seconds = time.perf_counter() - t0
        s_val = _val(s_ema, val_set, val_idx, k, cfg, "fp32")
        rep: dict[str, Any] = {
            "round": n,
            "steps": k,
            "seconds": seconds,
            "losses": means,
            "student_val": s_val,
        }
        common = {
            **card,
            "method": cfg.method,
            "round": n,
            "steps": k,
            "lambda": cfg.lam,
            "target": cfg.target,
            "distill_config": cfg.to_dict(),
            "ema_warmup": True,
        }
        s_card = {
            **common,
            "role": "student",
            "parent": parent["student"],
            "metrics": {f"val_{m}@{k}": v for m, v in s_val.items()},
        }
        s_full = checkpoint.save_checkpoint(rdir / "student", s_ema, s_card)
        versions = {"student": f"r{n:02d}-student-k{k}"}
        if a_ema is not None:
            a_val = _val(a_ema, val_set, val_idx, k, cfg, cfg.eval_precision)
            rep["teacher_val"] = a_val
            a_card = {
                **common,
                "role": "teacher",
                "parent": parent["teacher"],
                "metrics": {f"val_{m}@{k}": v for m, v in a_val.items()},
            }
            a_full = checkpoint.save_checkpoint(rdir / "teacher", a_ema, a_card)
            versions["teacher"] = f"r{n:02d}-teacher-k{k}"
            parent["teacher"] = a_full["weights_sha256"]
        parent["student"] = s_full["weights_sha256"]
        checkpoint.save_tensors(rdir / "rng.safetensors", {"rng": gen.get_state()})
        rep["versions"] = versions
        rep["parents_after"] = dict(parent)
        (rdir / "report.json").write_text(json.dumps(rep, indent=2) + "\n")
        if registry is not None and model_name is not None:
            _publish_round(registry, model_name, rdir, versions)
        log.write(json.dumps({"event": "round", **rep}) + "\n")
        log.flush()
        if progress:
            tqdm.write(
                json.dumps(
                    {"round": n, "steps": k, "seconds": round(seconds, 1), "student_val": s_val}
                )
            )
        reports.append(rep)
        # Hand over to the next round.
        if a_ema is not None:
            teacher = _frozen(a_ema)
        elif cfg.method == "pd":
            teacher = _frozen(s_ema)
        elif teachers_from is not None:
            teacher = _frozen(checkpoint.load_checkpoint(teachers_from / rdir.name / "teacher")[0])
        student = _trainable(s_ema, conv)
    log.close()
    return reports


PRESETS: dict[str, DistillConfig] = {
    "smoke": DistillConfig(iterations=3, batch_size=16, val_windows=8, val_samples=4),
    # ~0.8 s per CPD iteration here (two H=256 teacher passes, one H=256 and one
    # H=16 training pass at batch 128): ~2 min per round, ~12 min for 128 -> 2.
    "cpu": DistillConfig(iterations=120, batch_size=128, val_windows=128, eval_precision="bf16"),
    "paper": DistillConfig(iterations=4000),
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
