"""The distillation target of Algorithm 1, in one function.

For a student that samples in K steps, at a training time t = i / K:

1. t' = t - 0.5 / K, t'' = t - 1 / K.
2. Two DDIM steps of the frozen teacher: z_t -> z_t' -> z_t'' (each in the
   teacher's own sampler convention), with x0 estimates x1 (at t) and x2 (at t').
3. The student target, by ``target``:

   * ``"exact"`` (Salimans & Ho): the v that makes ONE standard student DDIM
     step from t land exactly on the teacher's z_t''. The student is called at
     its start time t. With alpha_t = cos(pi t / 2), sigma_t = sin(pi t / 2),
     z_s = cos(d) z_t - sin(d) v for d = pi (t - s) / 2, so
     v = (cos(d) z_t - z_t'') / sin(d). Ground truth: v_true = alpha_t eps - sigma_t y0.
   * ``"paper"`` (the algorithm's lines as written): eps_hat = (z_t - alpha_t'' x2) / sigma_t'',
     v_teacher = alpha_t'' eps_hat - sigma_t'' x2, student called on z_t with the label t''.
     Read with the coefficients of t'', that v gives x_hat = x2: the student's x0
     estimate equals the teacher's second x0 estimate; the step it implies is
     ``sampler.ddim_update`` with label t'' (the "paper" convention), which does
     not land on z_t'' in general. v_true = alpha_t'' eps - sigma_t'' y0. At
     t'' = 0 (i = 1) sigma_t'' = 0 and the lines divide by zero, so those rows
     regress the exact target (read out at t, as the paper convention's sampler
     does on its last step) while keeping the label t'' = 0, so that no two
     steps of a sampler share a label.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from cddm.diffusion import param, sampler, schedule

Target = Literal["exact", "paper"]
TARGETS: tuple[Target, ...] = ("exact", "paper")

TeacherFn = Callable[[Tensor, Tensor], Tensor]
"""(z [B, 1, P, 2], time label [B]) -> v_hat [B, 1, P, 2] of the frozen teacher."""


@dataclass(frozen=True)
class DistillTarget:
    """Regression targets for one student step; tensors [B, 1, P, 2], label [B]."""

    z_t: Tensor  # the noisy input both student and accelerated teacher are fed
    label: Tensor  # the time label they are called with
    v_teacher: Tensor
    v_true: Tensor
    z_teacher: Tensor  # the teacher's two-step point z_t'' (for tests and diagnostics)


def _b(c: Tensor) -> Tensor:
    return c[:, None, None, None]


@torch.no_grad()
def distillation_target(
    teacher: TeacherFn,
    *,
    y0: Tensor,
    eps: Tensor,
    t: Tensor,
    student_steps: int,
    target: Target,
    teacher_convention: str = "standard",
) -> DistillTarget:
    """Targets of Algorithm 1 lines 14-24 for a batch.

    Args:
        teacher: the frozen teacher's velocity function.
        y0: clean standardised future velocities [B, P, 2]; eps: noise [B, P, 2].
        t: training times [B], each i / K with i in 1..K.
        student_steps: K, the student's number of sampling steps.
        target: ``"exact"`` or ``"paper"``.
        teacher_convention: the sampler convention the teacher was trained for.
    """
    return distillation_targets(
        teacher,
        y0=y0,
        eps=eps,
        t=t,
        student_steps=student_steps,
        targets=(target,),
        teacher_convention=teacher_convention,
    )[target]


@torch.no_grad()
def distillation_targets(
    teacher: TeacherFn,
    *,
    y0: Tensor,
    eps: Tensor,
    t: Tensor,
    student_steps: int,
    targets: tuple[Target, ...],
    teacher_convention: str = "standard",
) -> dict[Target, DistillTarget]:
    """:func:`distillation_target` for each of ``targets``, from one pair of teacher
    half-steps: both targets are functions of the same z_t'' and x2 (a val sweep over
    targets pays for the teacher once)."""
    if not targets:
        raise ValueError("distillation_targets needs at least one target")
    for x in targets:
        if x not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {x!r}")
    y0, eps = y0[:, None], eps[:, None]
    a_t, s_t = _b(schedule.alpha(t)), _b(schedule.sigma(t))
    z_t = param.noisy_from_x_eps(x=y0, eps=eps, alpha=a_t, sigma=s_t)
    # 1. the two teacher half-steps
    t1 = t - 0.5 / student_steps
    t2 = (t - 1.0 / student_steps).clamp_min(0.0)
    conv = teacher_convention
    lab, ro = sampler.time_label(t, t1, conv), sampler.readout_time(t, t1, conv)
    z_1, _ = sampler.ddim_update(teacher(z_t, lab), z_t, t, t1, ro)
    lab, ro = sampler.time_label(t1, t2, conv), sampler.readout_time(t1, t2, conv)
    z_2, x2 = sampler.ddim_update(teacher(z_1, lab), z_1, t1, t2, ro)
    # 2. the exact one-step target (standard convention, label t)
    d = 0.5 * math.pi * (t - t2)
    v_exact = (_b(torch.cos(d)) * z_t - z_2) / _b(torch.sin(d))
    v_true_exact = param.v_from_x_eps(x=y0, eps=eps, alpha=a_t, sigma=s_t)
    out: dict[Target, DistillTarget] = {}
    if "exact" in targets:
        out["exact"] = DistillTarget(z_t, t, v_exact, v_true_exact, z_2)
    if "paper" in targets:
        # 3. the paper's lines, with label t''; rows with t'' = 0 keep the exact target
        a_2, s_2 = _b(schedule.alpha(t2)), _b(schedule.sigma(t2))
        eps_hat = (z_t - a_2 * x2) / s_2.clamp_min(1e-12)
        v_paper = param.v_from_x_eps(x=x2, eps=eps_hat, alpha=a_2, sigma=s_2)
        v_true_paper = param.v_from_x_eps(x=y0, eps=eps, alpha=a_2, sigma=s_2)
        last = _b(t2 <= 0)
        out["paper"] = DistillTarget(
            z_t=z_t,
            label=t2,
            v_teacher=torch.where(last, v_exact, v_paper),
            v_true=torch.where(last, v_true_exact, v_true_paper),
            z_teacher=z_2,
        )
    return out
