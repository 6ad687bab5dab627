"""The serving plan computes what TrajectoryModel.sample computes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from cddm.data.features import batch_from_positions, collate
from cddm.model.encoder import _masked_lstm
from cddm.model.inference import InferencePlan
from cddm.model.trajectory import ModelConfig, TrajectoryModel


def _randomise(model: TrajectoryModel, seed: int) -> TrajectoryModel:
    """Non-trivial weights everywhere (fresh init leaves some biases at zero)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=gen))
    return model.eval()


@pytest.mark.parametrize("convention", ["standard", "paper"])
@pytest.mark.parametrize("steps", [1, 2, 4, 7])
def test_plan_matches_model_sample(tiny_model, synthetic_windows, convention, steps) -> None:
    model = TrajectoryModel(replace(tiny_model.config, sampler=convention))
    model.load_state_dict(tiny_model.state_dict())
    model = _randomise(model, steps)
    train, val = synthetic_windows
    for ws in (train, val):  # short, masked histories and full ones
        batch = collate(ws, np.arange(8), rotate=False, generator=None)
        noise = torch.randn(8, 5, 12, 2, generator=torch.Generator().manual_seed(3))
        want = model.sample(batch, num_samples=5, steps=steps, noise=noise)
        got = InferencePlan(model).sample(batch, steps=steps, noise=noise)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_plan_at_the_paper_student_size_and_without_neighbours() -> None:
    torch.manual_seed(0)
    model = _randomise(TrajectoryModel(ModelConfig().with_hidden(16)), 1)
    gen = torch.Generator().manual_seed(0)
    ego = torch.cumsum(torch.randn(3, 8, 2, generator=gen) * 0.3, dim=1)
    batch = batch_from_positions(
        ego,
        torch.ones(3, 8, dtype=torch.bool),
        torch.zeros(3, 0, 8, 2),
        torch.zeros(3, 0, 8, dtype=torch.bool),
    )
    noise = torch.randn(3, 20, 12, 2, generator=gen)
    want = model.sample(batch, num_samples=20, steps=2, noise=noise)
    got = InferencePlan(model).sample(batch, steps=2, noise=noise)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_plan_is_a_snapshot_and_checks_the_noise_shape(tiny_model, synthetic_windows) -> None:
    _, val = synthetic_windows
    batch = collate(val, np.arange(2), rotate=False, generator=None)
    noise = torch.randn(2, 3, 12, 2, generator=torch.Generator().manual_seed(0))
    plan = InferencePlan(tiny_model)
    before = plan.sample(batch, steps=2, noise=noise)
    with torch.no_grad():
        tiny_model.denoiser.head[-1].layer.bias.add_(1.0)
    after = plan.sample(batch, steps=2, noise=noise)
    assert torch.equal(before, after)
    assert not torch.allclose(tiny_model.sample(batch, num_samples=3, steps=2, noise=noise), after)
    with pytest.raises(ValueError, match="noise has shape"):
        plan.sample(batch, steps=2, noise=noise[:, :, :6])


def test_fused_lstm_path_equals_the_cell_loop() -> None:
    cell = torch.nn.LSTMCell(6, 10)
    x = torch.randn(4, 8, 6)
    full = torch.ones(4, 8, dtype=torch.bool)
    fused = _masked_lstm(cell, x, full)
    h = c = torch.zeros(4, 10)
    for t in range(8):
        h, c = cell(x[:, t], (h, c))
    torch.testing.assert_close(fused, h, atol=1e-6, rtol=1e-6)
    fused.sum().backward()  # trains through the fused path too
    assert cell.weight_ih.grad is not None and cell.weight_ih.grad.abs().sum() > 0
