"""The Learner shared by pretraining and distillation: schedule, clipping, EMA, state."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

from cddm.training.learner import Learner, OptimConfig, ema_decay_at, freeze, warmup_ema


def _net(seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 1))


def _cfg(**kw: float) -> OptimConfig:
    base = dict(lr=1e-2, weight_decay=0.01, grad_clip=1.0, ema_decay=0.9, total_steps=10)
    return OptimConfig(**{**base, **kw})  # type: ignore[arg-type]


def _loss(model: nn.Module, step: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(step)
    x, y = torch.randn(8, 3, generator=g), torch.randn(8, 1, generator=g)
    return ((model(x) - y) ** 2).mean()


def test_ema_warmup_forgets_the_initial_weights() -> None:
    assert ema_decay_at(0.995, 0) == pytest.approx(0.1)
    assert ema_decay_at(0.995, 10_000) == 0.995
    init, model = nn.Linear(1, 1, bias=False), nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        init.weight.fill_(100.0)  # the initial weights
        model.weight.fill_(1.0)
    ema = AveragedModel(init, multi_avg_fn=warmup_ema(0.995))
    ema.update_parameters(init)  # the initial copy, as the Learner makes it
    for _ in range(320):  # a cpu-preset teacher run
        ema.update_parameters(model)
    # Without warm-up 0.995**320 ~ 20% of the initial 100 would remain (~21).
    assert abs(ema.module.weight.item() - 1.0) < 1.0


def test_learning_rate_decays_linearly_to_zero_and_ema_follows_the_formula() -> None:
    model = _net(0)
    learner = Learner(model, _cfg())
    ema = [p.detach().clone() for p in model.parameters()]
    for step in range(10):
        assert learner.lr == pytest.approx(1e-2 * (1 - step / 10))
        learner.step(_loss(model, step))
        d = ema_decay_at(0.9, step)
        ema = [d * e + (1 - d) * p.detach() for e, p in zip(ema, model.parameters(), strict=True)]
    assert learner.lr == pytest.approx(0.0) and learner.step_count == 10
    for e, p in zip(ema, learner.ema.parameters(), strict=True):
        torch.testing.assert_close(p, e)
    assert not any(p.requires_grad for p in learner.ema.parameters())


def test_a_frozen_part_is_its_own_average_and_the_rest_follows_the_formula() -> None:
    model = _net(0)
    model[1].register_buffer("counter", torch.zeros(2))  # kept in sync, not averaged
    freeze(model[0])  # as a student's shared encoder
    learner = Learner(model, _cfg())
    frozen = [p.detach().clone() for p in model[0].parameters()]
    ema = [p.detach().clone() for p in model[2].parameters()]
    reference = AveragedModel(model, multi_avg_fn=warmup_ema(0.9))  # every tensor, each step
    reference.update_parameters(model)
    for step in range(5):
        learner.step(_loss(model, step))
        model[1].counter += 1
        reference.update_parameters(model)
        d = ema_decay_at(0.9, step)
        ema = [
            d * e + (1 - d) * p.detach() for e, p in zip(ema, model[2].parameters(), strict=True)
        ]
    for f, p in zip(frozen, learner.ema[0].parameters(), strict=True):
        assert torch.equal(p, f)
    for e, p in zip(ema, learner.ema[2].parameters(), strict=True):
        torch.testing.assert_close(p, e)
    assert not torch.equal(learner.ema[2].weight, model[2].weight)  # it did average
    for a, b in zip(learner.ema.parameters(), reference.module.parameters(), strict=True):
        assert torch.equal(a, b)  # bit for bit what averaging every tensor gives
    assert torch.equal(learner.ema[1].counter, torch.full((2,), 4.0))  # synced at each step
    assert int(learner.state()[0]["ema_updates"]) == int(reference.n_averaged) == 6


def test_gradients_are_clipped() -> None:
    model = _net(0)
    learner = Learner(model, _cfg(grad_clip=1e-3))
    norm = learner.step(1e4 * _loss(model, 0))
    assert norm > 1e-3
    total = torch.sqrt(sum((p.grad**2).sum() for p in model.parameters()))  # type: ignore[misc]
    assert float(total) == pytest.approx(1e-3, rel=1e-4)


def test_frozen_parameters_stay_out_of_the_optimiser_but_in_the_ema() -> None:
    model = _net(0)
    freeze(model[0])
    before = model[0].weight.detach().clone()
    learner = Learner(model, _cfg())
    assert len(learner.params) == 2  # the second layer's weight and bias
    for step in range(3):
        learner.step(_loss(model, step))
    assert torch.equal(model[0].weight, before)
    assert torch.equal(learner.ema[0].weight, before)
    assert not torch.equal(learner.ema[2].weight, model[2].weight)


def test_state_round_trip_resumes_bit_for_bit() -> None:
    a = Learner(_net(0), _cfg())
    for step in range(4):
        a.step(_loss(a.model, step))
    tensors, meta = a.state()
    b = Learner(_net(1), _cfg())  # other weights: everything must come from the state
    b.load_state({k: v.clone() for k, v in tensors.items()}, meta)
    for step in range(4, 10):
        a.step(_loss(a.model, step))
        b.step(_loss(b.model, step))
    assert b.lr == a.lr and b.step_count == a.step_count
    for x, y in zip(a.ema.parameters(), b.ema.parameters(), strict=True):
        assert torch.equal(x, y)
    for x, y in zip(a.model.parameters(), b.model.parameters(), strict=True):
        assert torch.equal(x, y)
