"""Building blocks of the denoiser: context-conditioned linear layers,
sinusoidal embeddings and a Transformer encoder layer on fused attention."""

from __future__ import annotations

import math
from typing import Final

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cddm.model import dropout
from cddm.model.dropout import Dropout

MIN_KEYS: Final = 16  # shortest attention row that avoids the slow CPU softmax path
# Keys are padded to MIN_KEYS only for heads this narrow (the H=16 students' 8): at the
# H=256 teacher's 128 the padding's copies and the wider kernel cost 2-4x the unpadded
# attention (inference and training; scripts/bench_attention.py).
PAD_MAX_HEAD_DIM: Final = 32


class ConcatSquashLinear(nn.Module):
    """A linear layer gated and shifted by a context vector (FFJORD / MID).

    out = (W x + b) * sigmoid(G c + g) + B c

    x: [R, S, P, d_in] (R context rows, S samples sharing each row's context),
    c: [R, d_ctx]. The gate and shift are computed once per context row and
    broadcast over samples and positions, so N samples cost one context
    projection, not N.
    """

    def __init__(self, d_in: int, d_out: int, d_ctx: int) -> None:
        super().__init__()
        self.layer = nn.Linear(d_in, d_out)
        self.hyper_gate = nn.Linear(d_ctx, d_out)
        self.hyper_bias = nn.Linear(d_ctx, d_out, bias=False)

    def forward(self, x: Tensor, ctx: Tensor) -> Tensor:
        gate = torch.sigmoid(self.hyper_gate(ctx))[:, None, None, :]
        shift = self.hyper_bias(ctx)[:, None, None, :]
        return self.layer(x) * gate + shift


def sinusoidal_time_embedding(t: Tensor, dim: int, max_period: float = 1000.0) -> Tensor:
    """Sinusoidal features of continuous time t in [0, 1]: [R] -> [R, dim].

    t is scaled by ``max_period`` so the lowest frequency spans the unit
    interval and the highest resolves 1/128 steps.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device) / half)
    angles = (t.float() * max_period)[:, None] * freqs[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def sinusoidal_positions(length: int, dim: int) -> Tensor:
    """Fixed Transformer positional encoding (Vaswani et al.), [length, dim]."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(length, dim)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div[: pe[:, 1::2].shape[1]])
    return pe


class EncoderLayer(nn.Module):
    """Post-norm Transformer encoder layer (as ``nn.TransformerEncoderLayer``
    with ReLU), written on ``scaled_dot_product_attention``.

    Why not ``nn.TransformerEncoderLayer``: in this torch build the CPU
    softmax over rows shorter than 16 (our 12 future steps) is several times
    slower than over 16. We pad keys and values to ``MIN_KEYS`` with a key mask,
    which gives the same result (tested) and is ~1.6x faster at serving batch
    sizes for the students' narrow heads; for heads wider than ``PAD_MAX_HEAD_DIM``
    (the H=256 teacher's 128) torch's attention over the 6 or 12 keys as they are is
    2-4x faster than over the padded 16, so they are not padded.
    ``scripts/bench_attention.py`` measures both.

    In training, where the native dropout masks apply (:mod:`cddm.model.dropout`), the
    attention weights are dropped by them, the attention written out (scores, softmax,
    mask, product) instead of SDPA's math path, which draws its own masks from torch's
    sequential generator: half the time of SDPA's forward and backward with dropout at
    the teacher's shapes, in bf16 and fp32 (``scripts/bench_train.py``). Without dropout
    (eval, p = 0) it is SDPA, as before.
    """

    def __init__(self, d_model: int, nhead: int, d_ff: int, dropout: float) -> None:
        super().__init__()
        if d_model % nhead:
            raise ValueError(f"d_model={d_model} is not divisible by nhead={nhead}")
        self.nhead = nhead
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.ff1 = nn.Linear(d_model, d_ff)
        self.ff2 = nn.Linear(d_ff, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = Dropout(dropout)

    def _attention(self, x: Tensor) -> Tensor:
        b, p, d = x.shape
        h = self.nhead
        q, k, v = self.qkv(x).view(b, p, 3, h, d // h).permute(2, 0, 3, 1, 4)
        mask = None
        if p < MIN_KEYS and d // h <= PAD_MAX_HEAD_DIM:
            k = F.pad(k, (0, 0, 0, MIN_KEYS - p))
            v = F.pad(v, (0, 0, 0, MIN_KEYS - p))
            mask = torch.arange(MIN_KEYS, device=x.device)[None, :] < p
        drop = self.dropout.p if self.training else 0.0
        if drop > 0.0 and dropout.applies(q):
            scores = torch.matmul(q, k.transpose(-1, -2)) * (d // h) ** -0.5
            if mask is not None:
                scores = scores.masked_fill(~mask, float("-inf"))
            # the softmax in fp32 (the scores are few: [B, heads, P, keys]), as SDPA's math
            weights = dropout.dropout(torch.softmax(scores.float(), dim=-1), drop, True)
            att = torch.matmul(weights.to(v.dtype), v)
        else:
            att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=drop)
        return self.out(att.transpose(1, 2).reshape(b, p, d))

    def forward(self, x: Tensor) -> Tensor:
        x = self.norm1(x + self.dropout(self._attention(x)))
        ff = self.ff2(self.dropout(F.relu(self.ff1(x))))
        return self.norm2(x + self.dropout(ff))
