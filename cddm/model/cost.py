"""Model cost: parameters and FLOPs per sampling step (``cddm cost``, and every card).

FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode`` (a
multiply-add is 2 FLOPs; element-wise work is not counted) for one agent and
one sample, so numbers compare with the paper's Table II per trajectory. The
encoder runs once per agent; the denoiser once per sample per step.

FlopCounterMode has no formula for two kernels this model runs on the CPU,
so it would silently leave them out: the fused LSTM (``aten.mkldnn_rnn_layer``,
which is most of the encoder's arithmetic) and the CPU flash attention
(``aten._scaled_dot_product_flash_attention_for_cpu``). :data:`EXTRA_FORMULAS`
counts them and their backward kernels from their operands' shapes (attention
as it runs: over the keys padded to ``MIN_KEYS`` for the students' narrow heads, over
the keys as they are for the teacher's); ``tests/model/test_cost.py``
checks the totals against a count by hand.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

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


def _lstm_layer_flops(
    input_shape: tuple[int, ...],
    w_ih_shape: tuple[int, ...],
    w_hh_shape: tuple[int, ...],
    *args: Any,
    **kwargs: Any,
) -> int:
    """One LSTM layer: the input and recurrent products of every gate, every row, every step.

    input [T, B, D] (or [B, T, D]), W_ih [4H, D], W_hh [4H, H]: 2 * T * B * 4H * (D + H).
    """
    rows_times_steps = math.prod(input_shape) // input_shape[-1]
    return 2 * rows_times_steps * (math.prod(w_ih_shape) + math.prod(w_hh_shape))


def _sdpa_cpu_flops(
    query_shape: tuple[int, ...],
    key_shape: tuple[int, ...],
    value_shape: tuple[int, ...],
    *args: Any,
    **kwargs: Any,
) -> int:
    """Scaled dot-product attention: Q K^T and the weighted sum of V (torch's own formula)."""
    return int(sdpa_flop_count(query_shape, key_shape, value_shape))


def _lstm_layer_backward_flops(
    input_shape: tuple[int, ...],
    w_ih_shape: tuple[int, ...],
    w_hh_shape: tuple[int, ...],
    *args: Any,
    **kwargs: Any,
) -> int:
    """The layer's backward: gradients of the inputs, the hidden state and both weights,
    twice the forward's products (as for any linear map)."""
    return 2 * _lstm_layer_flops(input_shape, w_ih_shape, w_hh_shape)


def _sdpa_cpu_backward_flops(
    grad_out_shape: tuple[int, ...],
    query_shape: tuple[int, ...],
    key_shape: tuple[int, ...],
    value_shape: tuple[int, ...],
    *args: Any,
    **kwargs: Any,
) -> int:
    return int(sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape))


EXTRA_FORMULAS: dict[Any, Any] = {
    torch.ops.aten.mkldnn_rnn_layer: _lstm_layer_flops,
    torch.ops.aten.mkldnn_rnn_layer_backward: _lstm_layer_backward_flops,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _sdpa_cpu_flops,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: _sdpa_cpu_backward_flops,
}


def flop_counter() -> FlopCounterMode:
    """A FlopCounterMode that also counts the fused LSTM and the CPU attention kernel."""
    return FlopCounterMode(display=False, custom_mapping=EXTRA_FORMULAS)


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
    if next(model.parameters()).device.type != "cpu":
        # Counted on a CPU copy: the formulas above are for the CPU kernels.
        model = copy.deepcopy(model).cpu()
    was_training = model.training
    model.eval()
    batch = example_batch(neighbours)
    with torch.no_grad():
        with flop_counter() as enc:
            f = model.encode(batch)
        y = torch.zeros(1, 1, model.config.horizon, 2)
        with flop_counter() as dec:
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
