"""Stateless DDIM sampling (eta = 0) over a v-predicting denoiser.

The sampler never sees the network: it gets a ``VelocityFn`` that maps
(z, t) to v_hat and turns it into data and noise estimates with the
parameterisation helpers. Everything is vectorised: ``z`` carries all agents
and all samples at once (shape [A, N, P, 2]), so there is no Python loop over
samples or agents, only over the K steps.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from cddm.diffusion import param, schedule

VelocityFn = Callable[[Tensor, Tensor], Tensor]
"""(z [A, N, P, 2], t [A]) -> v_hat [A, N, P, 2]; all rows share one t per call."""


def _bcast(c: Tensor, like: Tensor) -> Tensor:
    """Reshape a per-row coefficient [A] to broadcast over [A, ...]."""
    return c.reshape(c.shape[0], *([1] * (like.dim() - 1)))


def ddim_step(v_hat: Tensor, z: Tensor, t: Tensor, s: Tensor) -> Tensor:
    """One deterministic DDIM update from time t to time s < t (DDIM eq. 12, eta = 0).

    x_hat = alpha_t z - sigma_t v_hat, eps_hat = sigma_t z + alpha_t v_hat,
    z_s = alpha_s x_hat + sigma_s eps_hat. Using eps from v keeps t = 1 well posed.
    ``t`` and ``s`` have shape [A] and broadcast over the remaining dims of z.
    """
    a_t, s_t = _bcast(schedule.alpha(t), z), _bcast(schedule.sigma(t), z)
    a_s, s_s = _bcast(schedule.alpha(s), z), _bcast(schedule.sigma(s), z)
    x_hat = param.x_from_v(z=z, v=v_hat, alpha=a_t, sigma=s_t)
    eps_hat = param.eps_from_v(z=z, v=v_hat, alpha=a_t, sigma=s_t)
    return a_s * x_hat + s_s * eps_hat


CONVENTIONS = ("standard", "paper")


def _check(convention: str) -> None:
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")


def time_label(t: Tensor, s: Tensor, convention: str) -> Tensor:
    """The time the network is called with for a step t -> s, per row [A].

    ``standard``: the start time t (pretrained models, ``--target exact``).
    ``paper``: the end time s, as the paper's Algorithm 1 feeds its student
    (``--target paper``), including s = 0 on the last step, so that every step
    of a K-step sampler has a label of its own.
    """
    _check(convention)
    return t if convention == "standard" else s


def readout_time(t: Tensor, s: Tensor, convention: str) -> Tensor:
    """The time whose coefficients turn the network's v into x_hat, per row [A].

    ``standard``: t. ``paper``: s, except on the last step (s = 0), where
    sigma_0 = 0 would ignore the network; there it is t (and that step is
    trained with the exact target, see ``cddm.diffusion.target``).
    """
    _check(convention)
    return t if convention == "standard" else torch.where(s > 0, s, t)


def ddim_update(
    v_hat: Tensor, z: Tensor, t: Tensor, s: Tensor, readout: Tensor
) -> tuple[Tensor, Tensor]:
    """One DDIM step t -> s, reading the network's output at time ``readout`` (t or s per row).

    x_hat = alpha_r z - sigma_r v_hat; the step then goes
    z_s = alpha_s x_hat + sigma_s eps_hat with eps_hat = (z - alpha_t x_hat) / sigma_t
    (computed as sigma_t z + alpha_t v_hat where r = t, which needs no division).
    Returns (z_s, x_hat).
    """
    standard = ddim_step(v_hat, z, t, s)
    a_t, s_t = _bcast(schedule.alpha(t), z), _bcast(schedule.sigma(t), z)
    a_s, s_s = _bcast(schedule.alpha(s), z), _bcast(schedule.sigma(s), z)
    a_r, s_r = _bcast(schedule.alpha(readout), z), _bcast(schedule.sigma(readout), z)
    x_hat = param.x_from_v(z=z, v=v_hat, alpha=a_r, sigma=s_r)
    at_start = _bcast(readout == t, z)
    if bool(at_start.all()):
        return standard, x_hat
    eps_hat = param.eps_from_x(z=z, x=x_hat, alpha=a_t, sigma=s_t.clamp_min(1e-12))
    return torch.where(at_start, standard, a_s * x_hat + s_s * eps_hat), x_hat


@torch.no_grad()
def ddim_sample(
    velocity: VelocityFn, z: Tensor, steps: int, *, convention: str = "standard"
) -> Tensor:
    """Run K = ``steps`` DDIM steps on the grid t_i = i / K from t = 1 down to 0.

    Args:
        velocity: the v-predicting denoiser, see ``VelocityFn``.
        z: initial noise, [A, N, P, 2] (any trailing shape works).
        steps: number of denoiser evaluations K >= 1.
        convention: ``"standard"`` or ``"paper"``, see ``time_label`` and ``readout_time``.

    Returns:
        The final data estimate x at t = 0, same shape as z.
    """
    grid = schedule.time_grid(steps, device=z.device)
    rows = z.shape[0]
    for i in range(steps):
        t = grid[i].expand(rows)
        s = grid[i + 1].expand(rows)
        label = time_label(t, s, convention)
        readout = readout_time(t, s, convention)
        z, _ = ddim_update(velocity(z, label), z, t, s, readout)
    return z
