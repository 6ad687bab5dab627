"""Encoder, denoiser and sampling behaviour of the full model."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cddm.data.features import batch_from_positions, collate
from cddm.data.windows import WindowSet
from cddm.model.denoiser import DenoiserConfig
from cddm.model.layers import EncoderLayer
from cddm.model.trajectory import ModelConfig, TrajectoryModel


def _batch(ws: WindowSet, n: int = 6):
    return collate(ws, np.arange(n), rotate=False, generator=None)


def test_paper_sizes_parameter_counts() -> None:
    """H=256 and H=16 decoders with the paper's layout; counts are reported in docs."""
    big = TrajectoryModel(ModelConfig())
    small = TrajectoryModel(ModelConfig().with_hidden(16))
    n_big = sum(p.numel() for p in big.denoiser.parameters())
    n_small = sum(p.numel() for p in small.denoiser.parameters())
    n_enc = sum(p.numel() for p in small.encoder.parameters())
    assert 4_000_000 < n_big < 10_000_000
    assert 40_000 < n_small < 70_000  # paper: 56K
    assert 120_000 < n_enc < 200_000  # paper: 175K
    assert n_big / n_small > 80


def test_sample_shapes_and_seeding(tiny_model: TrajectoryModel, synthetic_windows) -> None:
    train, _ = synthetic_windows
    batch = _batch(train)
    a = tiny_model.sample(batch, num_samples=5, steps=3, generator=torch.Generator().manual_seed(1))
    b = tiny_model.sample(batch, num_samples=5, steps=3, generator=torch.Generator().manual_seed(1))
    c = tiny_model.sample(batch, num_samples=5, steps=3, generator=torch.Generator().manual_seed(2))
    assert a.shape == (6, 5, 12, 2)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.isfinite(a).all()


def test_samples_are_independent_of_batch_companions(
    tiny_model: TrajectoryModel, synthetic_windows
) -> None:
    """Given its noise, an agent's samples do not depend on the other rows of the batch."""
    train, _ = synthetic_windows
    batch = _batch(train, 6)
    noise = torch.randn(6, 4, 12, 2, generator=torch.Generator().manual_seed(0))
    full = tiny_model.sample(batch, num_samples=4, steps=2, noise=noise)
    single = collate(train, np.array([3]), rotate=False, generator=None)
    one = tiny_model.sample(single, num_samples=4, steps=2, noise=noise[3:4])
    torch.testing.assert_close(full[3:4], one, atol=1e-5, rtol=1e-5)


def test_encoder_ignores_neighbour_order_and_masked_values(tiny_model: TrajectoryModel) -> None:
    gen = torch.Generator().manual_seed(0)
    ego = torch.cumsum(torch.randn(2, 8, 2, generator=gen) * 0.3, dim=1)
    nbr = ego[:, None] + torch.randn(2, 3, 8, 2, generator=gen)
    ego_mask = torch.ones(2, 8, dtype=torch.bool)
    ego_mask[0, :3] = False
    nbr_mask = torch.ones(2, 3, 8, dtype=torch.bool)
    nbr_mask[1, 2] = False  # an empty slot
    f = tiny_model.encode(batch_from_positions(ego, ego_mask, nbr, nbr_mask))
    perm = torch.tensor([2, 0, 1])
    f_perm = tiny_model.encode(batch_from_positions(ego, ego_mask, nbr[:, perm], nbr_mask[:, perm]))
    torch.testing.assert_close(f, f_perm, atol=1e-5, rtol=1e-5)
    ego2 = ego.clone()
    ego2[0, :3] = 100.0  # masked history values must not matter
    nbr2 = nbr.clone()
    nbr2[1, 2] = -50.0
    f2 = tiny_model.encode(batch_from_positions(ego2, ego_mask, nbr2, nbr_mask))
    torch.testing.assert_close(f, f2, atol=1e-5, rtol=1e-5)
    # No neighbours at all works and differs from having some.
    f_alone = tiny_model.encode(batch_from_positions(ego, ego_mask, nbr[:, :0], nbr_mask[:, :0]))
    assert torch.isfinite(f_alone).all() and not torch.allclose(f_alone, f)


def test_padded_attention_matches_plain_attention() -> None:
    torch.manual_seed(0)
    layer = EncoderLayer(32, 4, 32, 0.0).eval()
    x = torch.randn(5, 12, 32)
    q, k, v = layer.qkv(x).view(5, 12, 3, 4, 8).permute(2, 0, 3, 1, 4)
    att = F.softmax(q @ k.transpose(-1, -2) / 8**0.5, dim=-1) @ v
    ref = layer.out(att.transpose(1, 2).reshape(5, 12, 32))
    x1 = layer.norm1(x + ref)
    ref = layer.norm2(x1 + layer.ff2(F.relu(layer.ff1(x1))))
    torch.testing.assert_close(layer(x), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("d", "heads"), [(32, 4), (512, 4)])  # padded keys; the teacher's
def test_training_attention_drops_its_weights_by_the_native_masks(d: int, heads: int) -> None:
    from cddm.model import dropout as D

    if not D.available():
        pytest.skip("native dropout module not built")
    torch.manual_seed(0)
    layer = EncoderLayer(d, heads, 32, 0.2).train()
    x = torch.randn(5, 12, d, requires_grad=True)
    torch.manual_seed(1)
    got = layer._attention(x)
    got.sum().backward()
    grad = x.grad.clone()
    # the reference: softmax over the 12 keys, then the first mask drawn after the seed
    x.grad = None
    dh = d // heads
    q, k, v = layer.qkv(x).view(5, 12, 3, heads, dh).permute(2, 0, 3, 1, 4)
    torch.manual_seed(1)
    keys = 16 if dh <= 32 else 12  # the padded keys' weights are 0 before the mask
    mask = D.keep_mask((5, heads, 12, keys), 0.2)[..., :12]
    weights = F.softmax(q @ k.transpose(-1, -2) / dh**0.5, dim=-1) * mask
    ref = layer.out((weights @ v).transpose(1, 2).reshape(5, 12, d))
    ref.sum().backward()
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grad, x.grad, atol=1e-5, rtol=1e-5)
    # torch's masks: SDPA with its own dropout, as before
    with D.use("torch"):
        torch.manual_seed(1)
        theirs = layer._attention(x)
    assert theirs.shape == got.shape and not torch.allclose(theirs, got)
    # bf16 autocast: the same masks, the weights' softmax in fp32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        torch.manual_seed(1)
        half = layer._attention(x)
    assert half.dtype == torch.bfloat16
    torch.testing.assert_close(half.float(), got, atol=0.05, rtol=0.05)


def test_configs_fail_early_with_the_field_name() -> None:
    with pytest.raises(ValueError, match="hidden"):
        DenoiserConfig(hidden=15)
    with pytest.raises(ValueError, match="heads"):
        DenoiserConfig(hidden=10, heads=3)
    with pytest.raises(ValueError, match="context_dim"):
        ModelConfig(denoiser=DenoiserConfig(context_dim=128))
