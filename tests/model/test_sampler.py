"""DDIM with an exact analytic denoiser for Gaussian data."""

from __future__ import annotations

import itertools
import math

import torch

from cddm.diffusion import param, sampler, schedule

MU, STD = 1.5, 0.3  # data y0 ~ N(MU, STD^2) per coordinate


def exact_velocity(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Posterior-mean v for Gaussian data: x_hat = E[y0 | z_t], eps_hat = E[eps | z_t]."""
    a = sampler._bcast(schedule.alpha(t), z).double()
    s = sampler._bcast(schedule.sigma(t), z).double()
    var = a**2 * STD**2 + s**2
    d = z.double() - a * MU
    x_hat = MU + a * STD**2 * d / var
    eps_hat = s * d / var
    return param.v_from_x_eps(x=x_hat, eps=eps_hat, alpha=a, sigma=s).to(z.dtype)


def expected_std(steps: int) -> float:
    """DDIM is linear in z for Gaussian data: each step scales the deviation
    from the mean by (a_s a_t STD^2 + s_s s_t) / (a_t^2 STD^2 + s_t^2)."""
    grid = schedule.time_grid(steps).double()
    scale = 1.0
    for t, s in itertools.pairwise(grid):
        a_t, s_t = math.cos(math.pi * t / 2), math.sin(math.pi * t / 2)
        a_s, s_s = math.cos(math.pi * s / 2), math.sin(math.pi * s / 2)
        scale *= (a_s * a_t * STD**2 + s_s * s_t) / (a_t**2 * STD**2 + s_t**2)
    return scale


def test_ddim_gaussian_mean_and_variance() -> None:
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(200, 20, 12, 2, generator=gen, dtype=torch.float64)
    for steps in (1, 2, 4, 16):
        x = sampler.ddim_sample(exact_velocity, z, steps)
        assert x.shape == z.shape
        assert abs(float(x.mean()) - MU) < 4 * expected_std(steps) / math.sqrt(z.numel()) + 1e-9
        assert abs(float(x.std()) - expected_std(steps)) < 0.01 * expected_std(steps) + 1e-6
    # With many steps the probability-flow ODE is solved: variance -> STD^2.
    assert abs(expected_std(256) - STD) < 0.003
    assert abs(float(sampler.ddim_sample(exact_velocity, z, 256).std()) - STD) < 0.005
    # One step from pure noise can only return the mean.
    assert expected_std(1) < 1e-12  # (float32 time grid: sampled std ~4e-9)


def test_ddim_step_is_exact_for_the_true_velocity() -> None:
    """With v = alpha eps - sigma x known, one step lands on alpha_s x + sigma_s eps."""
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(8, 3, 12, 2, generator=gen, dtype=torch.float64)
    eps = torch.randn(8, 3, 12, 2, generator=gen, dtype=torch.float64)
    t = torch.full((8,), 0.7, dtype=torch.float64)
    s = torch.full((8,), 0.2, dtype=torch.float64)
    a_t, s_t = sampler._bcast(schedule.alpha(t), x), sampler._bcast(schedule.sigma(t), x)
    a_s, s_s = sampler._bcast(schedule.alpha(s), x), sampler._bcast(schedule.sigma(s), x)
    z_t = a_t * x + s_t * eps
    v = a_t * eps - s_t * x
    torch.testing.assert_close(sampler.ddim_step(v, z_t, t, s), a_s * x + s_s * eps)
