"""Best-of-N displacement errors (metres)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class BestOfN:
    """Per-agent best-of-N errors, each [B] in metres.

    ``min_ade``/``min_fde``: the community convention, the minimum over samples
    taken separately for ADE and for FDE. ``joint_fde``: the FDE of the sample
    that minimises ADE (one sample chosen per agent).
    """

    min_ade: Tensor
    min_fde: Tensor
    joint_fde: Tensor


def displacement(pred: Tensor, gt: Tensor) -> Tensor:
    """Euclidean distance per step: pred [B, N, P, 2], gt [B, P, 2] -> [B, N, P]."""
    if (
        pred.dim() != 4
        or gt.dim() != 3
        or pred.shape[0] != gt.shape[0]
        or pred.shape[2:] != gt.shape[1:]
    ):
        raise ValueError(f"shapes pred {tuple(pred.shape)} and gt {tuple(gt.shape)} do not match")
    return torch.linalg.vector_norm(pred - gt[:, None], dim=-1)


def best_of_n(pred: Tensor, gt: Tensor) -> BestOfN:
    """minADE_N / minFDE_N over the N samples of pred [B, N, P, 2] against gt [B, P, 2]."""
    d = displacement(pred, gt)
    ade = d.mean(dim=-1)  # [B, N]
    fde = d[..., -1]
    best = ade.argmin(dim=-1)
    joint = fde.gather(1, best[:, None])[:, 0]
    return BestOfN(min_ade=ade.min(dim=-1).values, min_fde=fde.min(dim=-1).values, joint_fde=joint)


def endpoint_spread(pred: Tensor) -> Tensor:
    """How far the N sampled endpoints scatter: RMS distance from their mean, [B] in metres.

    A diagnostic beside best-of-N: a sampler that collapses towards the mean
    future has a small spread, which best-of-N errors punish.
    """
    if pred.dim() != 4:
        raise ValueError(f"pred must be [B, N, P, 2], got {tuple(pred.shape)}")
    end = pred[:, :, -1]
    return (end - end.mean(dim=1, keepdim=True)).square().sum(-1).mean(1).sqrt()
