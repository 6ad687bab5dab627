"""FLOP counting is complete: the LSTMs and the attention are counted, and the totals
equal a count by hand from the layer shapes."""

from __future__ import annotations

import pytest
import torch

from cddm.data.features import batch_from_positions
from cddm.model.cost import cost_report, count_flops, flop_counter
from cddm.model.trajectory import ModelConfig, TrajectoryModel


def encoder_by_hand(neighbours: int, *, d: int = 8, hh: int = 128, he: int = 64) -> int:
    t, ctx = 8, 256
    ego_lstm = 2 * t * 4 * hh * (d + hh)  # input and recurrent products of 4 gates, 8 steps
    edge_lstm = neighbours * 2 * t * 4 * he * (2 * d + he)  # edge input: [neighbour, ego]
    query, keys = 2 * hh * he, neighbours * 2 * he * he
    out = 2 * (hh + he) * ctx
    return ego_lstm + edge_lstm + query + keys + out


def denoiser_step_by_hand(hidden: int, *, p: int = 12, keys: int = 16, ctx: int = 16 + 256) -> int:
    d = 2 * hidden

    def squash(d_in: int, d_out: int) -> int:  # W x over P tokens, gate and shift of ctx
        return 2 * p * d_in * d_out + 2 * 2 * ctx * d_out

    layer = 2 * p * d * 3 * d + 2 * 2 * p * keys * d + 3 * 2 * p * d * d  # qkv, attn, out+ff
    head = squash(d, hidden) + squash(hidden, hidden // 2) + squash(hidden // 2, 2)
    return squash(2, d) + 3 * layer + head


@pytest.mark.parametrize("hidden", [16, 256])
def test_count_equals_the_hand_count(hidden: int) -> None:
    model = TrajectoryModel(ModelConfig().with_hidden(hidden))
    for neighbours in (1, 5):
        flops = count_flops(model, neighbours)
        assert flops["encoder"] == encoder_by_hand(neighbours)
        # the students' 8-wide heads attend over keys padded to 16; the teacher's
        # 128-wide heads over the 12 as they are (cddm.model.layers.PAD_MAX_HEAD_DIM)
        keys = 16 if hidden == 16 else 12
        assert flops["denoiser_step"] == denoiser_step_by_hand(hidden, keys=keys)
    # five neighbours: ~2.9 MFLOP, 94% of it in the LSTMs the plain counter misses
    assert encoder_by_hand(5) == 2_908_160


def test_masked_histories_count_the_same_as_fused_ones() -> None:
    """A partly observed history runs the LSTM cell step by step (linears the counter
    sees natively); it must count the same as the fused kernel of a full history."""
    model = TrajectoryModel(ModelConfig().with_hidden(16)).eval()
    ego = torch.cumsum(torch.full((1, 8, 2), 0.4), dim=1)
    nbr = ego[:, None] + 1.0
    mask = torch.ones(1, 8, dtype=torch.bool)
    mask[:, :3] = False
    batch = batch_from_positions(ego, mask, nbr, mask[:, None].clone())
    with torch.no_grad(), flop_counter() as counter:
        model.encode(batch)
    assert counter.get_total_flops() == encoder_by_hand(1)


def test_cost_report_shows_the_complete_encoder() -> None:
    report = cost_report([16])
    assert report["models"]["16"]["encoder_flops"] == encoder_by_hand(5)
    assert report["models"]["16"]["decoder_flops_per_step"] == denoiser_step_by_hand(16)


def test_backward_of_the_lstm_and_attention_is_counted() -> None:
    """Training FLOPs: the encoder's backward (LSTMs included) is about twice its forward."""
    from cddm.model.cost import example_batch

    model = TrajectoryModel(ModelConfig().with_hidden(16)).train()
    batch = example_batch(5)
    with flop_counter() as fwd:
        f = model.encode(batch)
    with flop_counter() as both:
        f = model.encode(batch)
        f.sum().backward()
    assert fwd.get_total_flops() == encoder_by_hand(5)
    ratio = both.get_total_flops() / fwd.get_total_flops()
    assert 2.9 < ratio <= 3.0  # forward + 2x backward (the first input needs no gradient)
