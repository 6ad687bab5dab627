"""Schedule identities and parameterisation round trips."""

from __future__ import annotations

import math

import torch

from cddm.diffusion import param, schedule


def test_alpha_sigma_unit_norm_and_endpoints() -> None:
    t = torch.linspace(0, 1, 1001, dtype=torch.float64)
    a, s = schedule.alpha_sigma(t)
    torch.testing.assert_close(a**2 + s**2, torch.ones_like(t))
    assert a[0] == 1 and s[0] == 0
    assert abs(float(a[-1])) < 1e-12 and float(s[-1]) == 1.0
    assert bool((a[1:] < a[:-1]).all()) and bool((s[1:] > s[:-1]).all())


def test_log_snr_matches_alpha_sigma_and_decreases() -> None:
    t = torch.linspace(0.01, 0.99, 99, dtype=torch.float64)
    a, s = schedule.alpha_sigma(t)
    torch.testing.assert_close(schedule.log_snr(t), torch.log(a**2 / s**2))
    assert bool((schedule.log_snr(t)[1:] < schedule.log_snr(t)[:-1]).all())
    # Documented endpoint of the training grid: SNR(1/128) = cot^2(pi/256).
    snr = math.exp(float(schedule.log_snr(torch.tensor(1 / 128, dtype=torch.float64))))
    assert abs(snr - 1 / math.tan(math.pi / 256) ** 2) < 1e-6 * snr


def test_time_grid() -> None:
    g = schedule.time_grid(4)
    torch.testing.assert_close(g, torch.tensor([1.0, 0.75, 0.5, 0.25, 0.0]))


def test_round_trips() -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(64, 12, 2, generator=gen)
    eps = torch.randn(64, 12, 2, generator=gen)
    t = torch.rand(64, 1, 1, generator=gen).clamp(0.01, 0.99)
    a, s = schedule.alpha_sigma(t)
    z = param.noisy_from_x_eps(x=x, eps=eps, alpha=a, sigma=s)
    v = param.v_from_x_eps(x=x, eps=eps, alpha=a, sigma=s)
    torch.testing.assert_close(param.x_from_v(z=z, v=v, alpha=a, sigma=s), x, atol=1e-5, rtol=0)
    torch.testing.assert_close(param.eps_from_v(z=z, v=v, alpha=a, sigma=s), eps, atol=1e-5, rtol=0)
    torch.testing.assert_close(param.eps_from_x(z=z, x=x, alpha=a, sigma=s), eps, atol=1e-4, rtol=0)
    torch.testing.assert_close(param.v_from_x_z(z=z, x=x, alpha=a, sigma=s), v, atol=1e-4, rtol=0)
