"""Model cost: parameters and FLOPs per sampling step (``cddm cost``).

FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and
attention; it counts a multiply-add as 2 FLOPs) for one agent and one sample,
so numbers compare with the paper's Table II per trajectory. The encoder runs
once per agent; the denoiser once per sample per step.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from cddm.data.features import batch_from_positions
from cddm.model.trajectory import ModelConfig, TrajectoryModel

# The paper's Table II (H=256 baseline / H=16 lightweight), for comparison.
PAPER_TABLE_II: dict[int, dict[str, float]] = {
    256: {
        "encoder_params": 175e3,
        "encoder_flops": 1.19e6,
        "decoder_params": 9.04e6,
        "decoder_flops": 50.25e6,
    },
    16: {
        "encoder_params": 175e3,
        "encoder_flops": 1.19e6,
        "decoder_params": 56e3,
        "decoder_flops": 0.64e6,
    },
}


def example_batch(neighbours: int = 5) -> Any:
    gen = torch.Generator().manual_seed(0)
    ego = torch.cumsum(torch.randn(1, 8, 2, generator=gen) * 0.4, dim=1)
    nbr = ego[:, None] + torch.randn(1, neighbours, 8, 2, generator=gen)
    return batch_from_positions(
        ego, torch.ones(1, 8, dtype=torch.bool), nbr, torch.ones(1, neighbours, 8, dtype=torch.bool)
    )


def count_flops(model: TrajectoryModel, neighbours: int = 5) -> dict[str, int]:
    """FLOPs of one encoder pass (one agent, ``neighbours`` neighbours) and one
    denoiser step (one agent, one sample)."""
    was_training = model.training
    model.eval()
    batch = example_batch(neighbours)
    with torch.no_grad():
        with FlopCounterMode(display=False) as enc:
            f = model.encode(batch)
        y = torch.zeros(1, 1, model.config.horizon, 2)
        with FlopCounterMode(display=False) as dec:
            model.velocity(y, torch.full((1,), 0.5), f)
    model.train(was_training)
    return {"encoder": int(enc.get_total_flops()), "denoiser_step": int(dec.get_total_flops())}


def cost_report(hiddens: list[int], neighbours: int = 5) -> dict[str, Any]:
    out: dict[str, Any] = {"neighbours": neighbours, "models": {}}
    for h in hiddens:
        model = TrajectoryModel(ModelConfig().with_hidden(h))
        flops = count_flops(model, neighbours)
        out["models"][str(h)] = {
            "encoder_params": sum(p.numel() for p in model.encoder.parameters()),
            "decoder_params": sum(p.numel() for p in model.denoiser.parameters()),
            "encoder_flops": flops["encoder"],
            "decoder_flops_per_step": flops["denoiser_step"],
            "paper": PAPER_TABLE_II.get(h),
        }
    return out
