"""Context encoder F_phi: ego-history LSTM + neighbour edge encoder with
attention aggregation (Trajectron++-style, as MID uses it) -> f in R^256."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from cddm.data.features import STATE_DIM, Batch
from cddm.model.dropout import Dropout


@dataclass(frozen=True)
class EncoderConfig:
    state_dim: int = STATE_DIM
    history_hidden: int = 128
    edge_hidden: int = 64
    context_dim: int = 256
    dropout: float = 0.25

    def __post_init__(self) -> None:
        for name in ("state_dim", "history_hidden", "edge_hidden", "context_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict[str, int | float]:
        return asdict(self)


def _masked_lstm(cell: nn.LSTMCell, x: Tensor, mask: Tensor) -> Tensor:
    """Run an LSTM cell over time, holding the state where a step is masked.

    x: [R, T, D], mask: [R, T] bool. Histories are left-padded, so the state
    stays zero until the first observed step and the last state encodes "now".
    Returns the final hidden state [R, hidden].
    """
    r = x.shape[0]
    if bool(mask.all()):
        # Every step observed (the usual serving case): one fused LSTM call on the
        # cell's own weights instead of T cell calls; same math (tested).
        h0 = x.new_zeros(1, r, cell.hidden_size)
        weights = [cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh]
        _, h_n, _ = torch.lstm(x, (h0, h0), weights, True, 1, 0.0, False, False, True)
        return h_n[0]
    h = x.new_zeros(r, cell.hidden_size)
    c = x.new_zeros(r, cell.hidden_size)
    for step in range(x.shape[1]):
        h_new, c_new = cell(x[:, step], (h, c))
        m = mask[:, step, None]
        h = torch.where(m, h_new, h)
        c = torch.where(m, c_new, c)
    return h


class ContextEncoder(nn.Module):
    """Batch -> context f [B, context_dim].

    * ego history: masked LSTM over the ego's 8 standardised states;
    * edges: one masked LSTM over [neighbour state, ego state] per
      (ego, neighbour) pair (neighbour positions are relative to the ego);
    * aggregation: dot-product attention of the ego encoding over its
      neighbours' edge encodings (no neighbours -> zero influence);
    * f = Linear([ego, influence]) after dropout (dropout is off in eval()).
    """

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.history = nn.LSTMCell(c.state_dim, c.history_hidden)
        self.edge = nn.LSTMCell(2 * c.state_dim, c.edge_hidden)
        self.query = nn.Linear(c.history_hidden, c.edge_hidden)
        self.key = nn.Linear(c.edge_hidden, c.edge_hidden)
        self.dropout = Dropout(c.dropout)
        self.out = nn.Linear(c.history_hidden + c.edge_hidden, c.context_dim)

    def forward(self, batch: Batch) -> Tensor:
        b, m = batch.nbr.shape[:2]
        ego = _masked_lstm(self.history, batch.hist, batch.hist_mask)  # [B, Hh]

        present = batch.nbr_mask.any(dim=-1)  # [B, M]
        influence = ego.new_zeros(b, self.config.edge_hidden)
        if bool(present.any()):
            rows, cols = present.nonzero(as_tuple=True)
            pair_in = torch.cat([batch.nbr[rows, cols], batch.hist[rows]], dim=-1)  # [E, T, 2D]
            edges = _masked_lstm(self.edge, pair_in, batch.nbr_mask[rows, cols])  # [E, He]
            scores = (self.query(ego)[rows] * self.key(edges)).sum(-1)
            scores = scores / self.config.edge_hidden**0.5
            # Absent slots get a large negative score; multiplying by `present`
            # zeroes the (uniform) weights of egos that have no neighbour at all.
            dense = scores.new_full((b, m), -1e9)
            dense[rows, cols] = scores
            weights = torch.softmax(dense, dim=-1) * present
            enc = edges.new_zeros(b, m, self.config.edge_hidden)
            enc[rows, cols] = edges
            influence = (weights[..., None] * enc).sum(dim=1)
        return self.out(self.dropout(torch.cat([ego, influence], dim=-1)))
