"""The diffusion backbone F_theta (paper, Implementation Details).

ConcatSquash 2 -> 2H, + fixed sinusoidal positions, 3 Transformer encoder
layers (4 heads, feed-forward 2H), then ConcatSquash 2H -> H -> H/2 -> 2.
Every ConcatSquash layer is conditioned on ctx = [time embedding, f].
H = 256 is the baseline, H = 16 the lightweight student.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cddm.model import trunk
from cddm.model.layers import (
    ConcatSquashLinear,
    EncoderLayer,
    sinusoidal_positions,
    sinusoidal_time_embedding,
)


@dataclass(frozen=True)
class DenoiserConfig:
    """Shape of the denoiser. ``hidden`` is the paper's H."""

    hidden: int = 256
    context_dim: int = 256
    time_dim: int = 16
    layers: int = 3
    heads: int = 4
    horizon: int = 12
    dropout: float = 0.1

    def __post_init__(self) -> None:
        if self.hidden < 2 or self.hidden % 2:
            raise ValueError(f"hidden must be an even number >= 2, got {self.hidden}")
        if (2 * self.hidden) % self.heads:
            raise ValueError(f"2*hidden={2 * self.hidden} must be divisible by heads={self.heads}")
        if self.time_dim % 2:
            raise ValueError(f"time_dim must be even, got {self.time_dim}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict[str, int | float]:
        return asdict(self)


class Denoiser(nn.Module):
    """v-prediction network: (y_t [R, S, P, 2], t [R], f [R, F]) -> v_hat [R, S, P, 2].

    R context rows (agents), S samples per row sharing the row's context.
    """

    def __init__(self, config: DenoiserConfig) -> None:
        super().__init__()
        self.config = config
        h, d_ctx = config.hidden, config.context_dim + config.time_dim
        self.embed = ConcatSquashLinear(2, 2 * h, d_ctx)
        self.register_buffer(
            "positions", sinusoidal_positions(config.horizon, 2 * h), persistent=False
        )
        self.transformer = nn.ModuleList(
            EncoderLayer(2 * h, config.heads, 2 * h, config.dropout) for _ in range(config.layers)
        )
        self.head = nn.ModuleList(
            [
                ConcatSquashLinear(2 * h, h, d_ctx),
                ConcatSquashLinear(h, h // 2, d_ctx),
                ConcatSquashLinear(h // 2, 2, d_ctx),
            ]
        )

    def context(self, t: Tensor, f: Tensor) -> Tensor:
        """ctx = [sinusoidal(t), f]: [R], [R, F] -> [R, time_dim + F]."""
        return torch.cat([sinusoidal_time_embedding(t, self.config.time_dim), f], dim=-1)

    def forward(self, y: Tensor, t: Tensor, f: Tensor) -> Tensor:
        r, s, p, _ = y.shape
        if p != self.config.horizon:
            raise ValueError(f"expected horizon {self.config.horizon}, got {p}")
        ctx = self.context(t, f)
        x = self.embed(y, ctx) + self.positions
        x = x.reshape(r * s, p, -1)
        if trunk.applies(self.transformer, x):  # a student in training: natively
            x = trunk.run(self.transformer, x)
        else:
            for layer in self.transformer:
                x = layer(x)
        x = x.reshape(r, s, p, -1)
        for i, lin in enumerate(self.head):
            x = lin(x, ctx)
            if i < len(self.head) - 1:
                x = F.leaky_relu(x)
        return x
