"""Training objectives of the diffusion model (no networks: the model enters as a function)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from cddm.diffusion import param, schedule

ConditionedVelocityFn = Callable[[Tensor, Tensor, Tensor], Tensor]
"""(y_t [B, S, P, 2], t [B], f [B, F]) -> v_hat [B, S, P, 2], e.g. ``TrajectoryModel.velocity``."""


def discrete_times(batch: int, steps: int, generator: torch.Generator | None) -> Tensor:
    """t = i / K with i ~ U{1, ..., K}: [batch] (the paper's K-step grid)."""
    i = torch.randint(1, steps + 1, (batch,), generator=generator)
    return i.float() / steps


def v_loss(
    velocity: ConditionedVelocityFn,
    y0: Tensor,
    f: Tensor,
    t: Tensor,
    eps: Tensor,
) -> Tensor:
    """Standard v-prediction loss ||v_hat(y_t, t) - (alpha eps - sigma y0)||^2, mean.

    y0, eps: [B, P, 2] standardised future velocities and noise; t: [B]; f: [B, F].
    """
    a = schedule.alpha(t)[:, None, None]
    s = schedule.sigma(t)[:, None, None]
    z = param.noisy_from_x_eps(x=y0, eps=eps, alpha=a, sigma=s)
    target = param.v_from_x_eps(x=y0, eps=eps, alpha=a, sigma=s)
    v_hat = velocity(z[:, None], t, f)[:, 0]
    return torch.mean((v_hat - target) ** 2)
