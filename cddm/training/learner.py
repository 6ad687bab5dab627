"""The one optimisation loop step shared by pretraining and every distillation method.

A :class:`Learner` owns what training one model needs: AdamW over the
parameters that require a gradient, the learning rate decaying linearly to 0
(``torch.optim.lr_scheduler.LambdaLR``), gradient clipping, and an
exponential moving average of the whole model with warm-up
(``torch.optim.swa_utils.AveragedModel``), whose weights are what a run keeps.
Its state (weights, EMA, optimiser, schedule) round-trips through flat tensors
and JSON so that a run resumes bit for bit (:mod:`cddm.training.state`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import torch
from torch import Tensor, nn
from torch.optim.lr_scheduler import LambdaLR
from torch.optim.swa_utils import AveragedModel

M = TypeVar("M", bound=nn.Module)


def freeze(module: M) -> M:
    """Eval mode and no gradients, in place; returns ``module``."""
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


def frozen_copy(module: M) -> M:
    """A frozen deep copy (the teacher of a round, or an EMA to evaluate)."""
    return freeze(copy.deepcopy(module))


def ema_decay_at(decay: float, step: int) -> float:
    """EMA decay with warm-up: min(decay, (1 + n) / (10 + n)) after n updates.

    Without it the average keeps decay^n of its starting weights: 0.995^320
    ~ 20% of the random initialisation after a `cpu`-preset teacher run, which
    cost ~20% val minADE (docs/results.md, "EMA warm-up"). With it the early
    updates move the average quickly and the nominal decay takes over later.
    """
    return min(decay, (1.0 + step) / (10.0 + step))


_Tensors = tuple[Tensor, ...] | list[Tensor]


def warmup_ema(decay: float) -> Callable[[_Tensors, _Tensors, Tensor | int], None]:
    """``AveragedModel`` multi-average function: ema <- d ema + (1 - d) model, d = ema_decay_at.

    ``AveragedModel`` counts the initial copy as one average, so its n-th update
    after that is step n - 1 of :func:`ema_decay_at`.
    """
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"EMA decay must be in [0, 1), got {decay}")

    @torch.no_grad()
    def update(ema: _Tensors, model: _Tensors, n_averaged: Tensor | int) -> None:
        d = ema_decay_at(decay, int(n_averaged) - 1)
        torch._foreach_lerp_(ema, model, 1.0 - d)

    return update


@dataclass(frozen=True)
class OptimConfig:
    """How one model is optimised: AdamW, linear decay to 0 over ``total_steps``, EMA."""

    lr: float
    weight_decay: float
    grad_clip: float
    ema_decay: float
    total_steps: int

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.grad_clip <= 0 or self.total_steps < 1:
            raise ValueError(f"OptimConfig needs lr > 0, grad_clip > 0, total_steps >= 1: {self}")


class Learner(Generic[M]):
    """Trains the parameters of ``model`` that require a gradient (see the module docstring).

    A frozen part (the shared encoder of a student) stays out of the optimiser
    but inside the EMA, which therefore is a complete model.
    """

    def __init__(self, model: M, cfg: OptimConfig) -> None:
        self.model, self.cfg = model, cfg
        self.params = [p for p in model.parameters() if p.requires_grad]
        if not self.params:
            raise ValueError("the model has no parameter that requires a gradient")
        # The fused AdamW kernel: the fastest optimiser step measured here, same loss
        # (results/bench_train.json, "adamw-fused": 1.03-1.04x per training step).
        self.opt = torch.optim.AdamW(
            self.params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True
        )
        total = cfg.total_steps
        self.schedule = LambdaLR(self.opt, lambda step: 1.0 - step / total)
        self._average = AveragedModel(model, multi_avg_fn=warmup_ema(cfg.ema_decay))
        self._average.update_parameters(model)  # the first "average" is a copy
        freeze(self._average.module)
        # What each step averages: the trained tensors only. A frozen one (a student's
        # shared encoder) is its own average, since the lerp of a copy with itself is
        # that copy bit for bit. Views made once, in place of AveragedModel's per-tensor
        # detach and grouping every step (together ~1 ms of a student step).
        pairs = zip(self.ema.parameters(), model.parameters(), strict=True)
        moving = [(e.detach(), m.detach()) for e, m in pairs if m.requires_grad]
        self._ema_moving = [e for e, _ in moving]
        self._model_moving = [m for _, m in moving]
        # buffers are kept in sync, not averaged (AveragedModel, use_buffers=False)
        buffers = zip(self.ema.buffers(), model.buffers(), strict=True)
        self._buffer_pairs = [(e.detach(), m.detach()) for e, m in buffers]

    @property
    def ema(self) -> M:
        """The averaged model (frozen, eval mode): what a run evaluates and saves."""
        return self._average.module  # type: ignore[return-value]

    @property
    def step_count(self) -> int:
        return int(self.schedule.last_epoch)

    @property
    def lr(self) -> float:
        """The learning rate of the next step."""
        return float(self.opt.param_groups[0]["lr"])

    def step(self, loss: Tensor) -> float:
        """Backward, clip, AdamW step, schedule step, EMA update; returns the gradient norm."""
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.params, self.cfg.grad_clip)
        self.opt.step()
        self.schedule.step()
        self._update_ema()
        return float(grad_norm)

    @torch.no_grad()
    def _update_ema(self) -> None:
        """``AveragedModel.update_parameters`` with :func:`warmup_ema`, on the trained tensors."""
        d = ema_decay_at(self.cfg.ema_decay, int(self._average.n_averaged) - 1)
        torch._foreach_lerp_(self._ema_moving, self._model_moving, 1.0 - d)
        for e, m in self._buffer_pairs:
            e.copy_(m)
        self._average.n_averaged += 1

    # -- resumable state -----------------------------------------------------
    def state(self) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """Flat tensors (model, EMA, optimiser moments) and JSON metadata."""
        tensors: dict[str, Tensor] = {}
        for k, v in self.model.state_dict().items():
            tensors[f"model.{k}"] = v
        for k, v in self.ema.state_dict().items():
            tensors[f"ema.{k}"] = v
        tensors["ema_updates"] = self._average.n_averaged.detach().clone()
        opt_state = self.opt.state_dict()
        for pid, st in opt_state["state"].items():
            for name, val in st.items():
                tensors[f"opt.{pid}.{name}"] = val if torch.is_tensor(val) else torch.tensor(val)
        sched = {k: v for k, v in self.schedule.state_dict().items() if k != "lr_lambdas"}
        return tensors, {"param_groups": opt_state["param_groups"], "schedule": sched}

    def load_state(self, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
        """Restore what :meth:`state` returned."""
        self.model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        self.ema.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
        self._average.n_averaged.copy_(tensors["ema_updates"])
        state: dict[int, dict[str, Tensor]] = {}
        for k, v in tensors.items():
            if k.startswith("opt."):
                _, pid, name = k.split(".", 2)
                state.setdefault(int(pid), {})[name] = v
        self.schedule.load_state_dict({**meta["schedule"], "lr_lambdas": [None]})
        if state:
            self.opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        else:  # a snapshot without AdamW moments: a warm restart where the schedule is
            for group, lr in zip(self.opt.param_groups, self.schedule.get_last_lr(), strict=True):
                group["lr"] = lr
