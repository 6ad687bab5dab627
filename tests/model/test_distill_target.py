"""The distillation target against a random (untrained) teacher."""

from __future__ import annotations

import pytest
import torch

from cddm.diffusion import param, sampler, schedule
from cddm.diffusion.target import distillation_target, distillation_targets
from cddm.model.denoiser import Denoiser, DenoiserConfig


@pytest.fixture
def setup():
    torch.manual_seed(0)
    net = Denoiser(DenoiserConfig(hidden=8, context_dim=6, time_dim=4, dropout=0.0)).double().eval()
    f = torch.randn(32, 6, dtype=torch.float64)
    gen = torch.Generator().manual_seed(3)
    y0 = torch.randn(32, 12, 2, generator=gen, dtype=torch.float64)
    eps = torch.randn(32, 12, 2, generator=gen, dtype=torch.float64)
    k = 4
    t = torch.randint(1, k + 1, (32,), generator=gen).double() / k
    return (lambda z, lab: net(z, lab, f)), y0, eps, t, k


def test_exact_target_lands_on_the_teachers_two_step_point(setup) -> None:
    teacher, y0, eps, t, k = setup
    tgt = distillation_target(teacher, y0=y0, eps=eps, t=t, student_steps=k, target="exact")
    s = (t - 1 / k).clamp_min(0)
    one_step = sampler.ddim_step(tgt.v_teacher, tgt.z_t, t, s)
    torch.testing.assert_close(one_step, tgt.z_teacher, atol=1e-5, rtol=0)
    # and the teacher point really is two DDIM steps of the teacher
    half = t - 0.5 / k
    z1 = sampler.ddim_step(teacher(tgt.z_t, t), tgt.z_t, t, half)
    torch.testing.assert_close(sampler.ddim_step(teacher(z1, half), z1, half, s), tgt.z_teacher)
    torch.testing.assert_close(tgt.label, t)


def test_paper_target_reproduces_the_teachers_second_x0_estimate(setup) -> None:
    teacher, y0, eps, t, k = setup
    tgt = distillation_target(teacher, y0=y0, eps=eps, t=t, student_steps=k, target="paper")
    half, s = t - 0.5 / k, t - 1 / k
    z1 = sampler.ddim_step(teacher(tgt.z_t, t), tgt.z_t, t, half)
    a1, s1 = schedule.alpha(half)[:, None, None, None], schedule.sigma(half)[:, None, None, None]
    x2 = param.x_from_v(z=z1, v=teacher(z1, half), alpha=a1, sigma=s1)
    inner = s > 0
    assert bool(inner.any()) and bool((~inner).any())
    a2, s2 = schedule.alpha(s)[:, None, None, None], schedule.sigma(s)[:, None, None, None]
    x_student = param.x_from_v(z=tgt.z_t, v=tgt.v_teacher, alpha=a2, sigma=s2)
    torch.testing.assert_close(x_student[inner], x2[inner], atol=1e-6, rtol=0)
    torch.testing.assert_close(tgt.label[inner], s[inner])
    # ... which is not the teacher's two-step point in general
    readout = sampler.readout_time(t, s.clamp_min(0), "paper")
    z_paper, _ = sampler.ddim_update(tgt.v_teacher, tgt.z_t, t, s.clamp_min(0), readout)
    assert not torch.allclose(z_paper[inner], tgt.z_teacher[inner], atol=1e-3)
    # rows with t'' = 0 regress the exact target but keep their own label 0
    exact = distillation_target(teacher, y0=y0, eps=eps, t=t, student_steps=k, target="exact")
    torch.testing.assert_close(tgt.v_teacher[~inner], exact.v_teacher[~inner])
    assert bool((tgt.label[~inner] == 0).all())
    assert torch.isfinite(tgt.v_teacher).all()


def test_v_true_is_the_ground_truth_velocity_at_the_label(setup) -> None:
    teacher, y0, eps, t, k = setup
    for target, conv in (("exact", "standard"), ("paper", "paper")):
        tgt = distillation_target(teacher, y0=y0, eps=eps, t=t, student_steps=k, target=target)
        ro = sampler.readout_time(t, (t - 1 / k).clamp_min(0), conv)  # v_true is read out here
        a = schedule.alpha(ro)[:, None, None, None]
        s = schedule.sigma(ro)[:, None, None, None]
        torch.testing.assert_close(tgt.v_true, a * eps[:, None] - s * y0[:, None])


def test_paper_convention_gives_every_step_its_own_label() -> None:
    grid = schedule.time_grid(2)
    labels = [
        float(sampler.time_label(grid[i : i + 1], grid[i + 1 : i + 2], "paper")) for i in range(2)
    ]
    assert labels == [0.5, 0.0]
    assert float(sampler.readout_time(grid[1:2], grid[2:3], "paper")) == 0.5


def test_both_targets_come_from_one_pair_of_teacher_passes(setup) -> None:
    teacher, y0, eps, t, k = setup
    calls = {"n": 0}

    def counted(z: torch.Tensor, lab: torch.Tensor) -> torch.Tensor:
        calls["n"] += 1
        return teacher(z, lab)

    kw = {"y0": y0, "eps": eps, "t": t, "student_steps": k}
    both = distillation_targets(counted, targets=("exact", "paper"), **kw)
    assert calls["n"] == 2  # two half-steps serve both targets
    for target in ("exact", "paper"):
        alone = distillation_target(teacher, target=target, **kw)
        for name in ("z_t", "label", "v_teacher", "v_true", "z_teacher"):
            assert torch.equal(getattr(both[target], name), getattr(alone, name)), (target, name)
    with pytest.raises(ValueError, match="got 'bogus'"):
        distillation_targets(teacher, targets=("exact", "bogus"), **kw)  # type: ignore[arg-type]
