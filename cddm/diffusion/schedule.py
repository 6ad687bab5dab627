"""Continuous-time noise schedule over t in [0, 1].

We use the cosine schedule of Nichol & Dhariwal as Salimans & Ho use it for
progressive distillation::

    alpha(t) = cos(pi t / 2),   sigma(t) = sin(pi t / 2),   alpha^2 + sigma^2 = 1
    log_snr(t) = log(alpha^2 / sigma^2) = -2 log tan(pi t / 2)

Why this schedule and not MID's linear-beta table:

* it is defined for every t, so teacher and student grids (t_i = i / K for any
  K) line up exactly, which progressive distillation needs (the paper's
  "continuous sampling steps");
* SNR(1) = 0 exactly: y_1 is pure N(0, I), so sampling from noise has no
  train/test mismatch at the start, which matters most at K = 2 and 1 where
  the first step does almost all of the work;
* with v-prediction the network stays well posed at both ends
  (at t = 1: y0_hat = -v_hat; near t = 0: y0_hat ~ y_t).

Endpoint SNR on the training grid: t = 1/128 gives SNR = cot^2(pi/256)
~ 6.6e3 (log-SNR 8.8); t = 1 gives SNR 0 (log-SNR -inf). The time embedding
uses t itself (bounded), not log-SNR (infinite at t = 1).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def alpha(t: Tensor) -> Tensor:
    """Signal coefficient alpha(t) = cos(pi t / 2); shape of t."""
    return torch.cos(0.5 * math.pi * t)


def sigma(t: Tensor) -> Tensor:
    """Noise coefficient sigma(t) = sin(pi t / 2); shape of t."""
    return torch.sin(0.5 * math.pi * t)


def alpha_sigma(t: Tensor) -> tuple[Tensor, Tensor]:
    """Both coefficients at once."""
    return alpha(t), sigma(t)


def log_snr(t: Tensor) -> Tensor:
    """log(alpha^2 / sigma^2); +inf at t = 0 and -inf at t = 1."""
    return -2.0 * torch.log(torch.tan(0.5 * math.pi * t))


def time_grid(steps: int, *, device: torch.device | None = None) -> Tensor:
    """The sampling grid t_i = i / K for i = K, K-1, ..., 0 (descending), shape [K + 1]."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return torch.arange(steps, -1, -1, device=device, dtype=torch.float64).float() / steps
