"""Parameterisations between data y0, noise eps, noisy y_t and velocity v.

All functions are pure, keyword-only, and broadcast ``alpha``/``sigma`` of
shape [B, 1, 1] (or scalars) against tensors of shape [B, P, 2].
Definitions (Salimans & Ho, 2022)::

    y_t = alpha y0 + sigma eps
    v   = alpha eps - sigma y0
    y0  = alpha y_t - sigma v
    eps = sigma y_t + alpha v
"""

from __future__ import annotations

from torch import Tensor


def noisy_from_x_eps(*, x: Tensor, eps: Tensor, alpha: Tensor, sigma: Tensor) -> Tensor:
    """Forward diffusion y_t = alpha x + sigma eps."""
    return alpha * x + sigma * eps


def v_from_x_eps(*, x: Tensor, eps: Tensor, alpha: Tensor, sigma: Tensor) -> Tensor:
    """Velocity target v = alpha eps - sigma x."""
    return alpha * eps - sigma * x


def x_from_v(*, z: Tensor, v: Tensor, alpha: Tensor, sigma: Tensor) -> Tensor:
    """Data estimate from a velocity: x = alpha z - sigma v."""
    return alpha * z - sigma * v


def eps_from_v(*, z: Tensor, v: Tensor, alpha: Tensor, sigma: Tensor) -> Tensor:
    """Noise estimate from a velocity: eps = sigma z + alpha v."""
    return sigma * z + alpha * v


def eps_from_x(*, z: Tensor, x: Tensor, alpha: Tensor, sigma: Tensor) -> Tensor:
    """Noise implied by a data estimate: eps = (z - alpha x) / sigma (needs sigma > 0)."""
    return (z - alpha * x) / sigma


def v_from_x_z(*, z: Tensor, x: Tensor, alpha: Tensor, sigma: Tensor) -> Tensor:
    """Velocity that maps z to the data estimate x at (alpha, sigma); needs sigma > 0."""
    eps = eps_from_x(z=z, x=x, alpha=alpha, sigma=sigma)
    return v_from_x_eps(x=x, eps=eps, alpha=alpha, sigma=sigma)
