"""A frozen, op-lean sampler for serving: the same math as
``TrajectoryModel.sample``, with everything that does not depend on the
request computed once when the plan is built.

Why: at serving sizes (one target, N = 20, K = 2) the H = 16 model is a few
hundred tiny tensor ops, so its latency is dispatch overhead, not FLOPs. The
plan removes ops rather than FLOPs:

* the context projections of every ConcatSquash layer are linear in
  ctx = [time embedding, f]. The f part is computed once per request for all
  layers in one matmul; the time part depends only on the step (all rows
  share t) and is precomputed per step count. A step then costs one add and
  one sigmoid for all gates and shifts instead of eight linears;
* keys and values are padded to ``MIN_KEYS`` for narrow heads (``PAD_MAX_HEAD_DIM``: the
  students; the torch CPU softmax is slow
  on rows shorter than 16) against one additive key mask built with the plan
  (padding the whole sequence once instead costs a third more FLOPs in every
  linear and is slower at 64 agents);
* the DDIM update for a v-predicting network is linear in (z, v) at fixed
  (t, s): z_s = c_z z + c_v v. The two coefficients per step come from
  ``cddm.diffusion.sampler.ddim_update`` itself (probed with unit inputs), so the plan
  follows whichever sampler convention the weights were trained for;
* denoiser layers are called as functions on detached copies of their
  weights (no module call overhead, and independent of later training of the
  model they came from); the encoder is the model's own module, in eval mode.

``tests/model/test_inference.py`` checks it against ``TrajectoryModel.sample``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from cddm.data.features import Batch, Placement, integrate_velocity
from cddm.diffusion import sampler, schedule
from cddm.model.layers import (
    MIN_KEYS,
    PAD_MAX_HEAD_DIM,
    ConcatSquashLinear,
    EncoderLayer,
    sinusoidal_time_embedding,
)
from cddm.model.trajectory import TrajectoryModel


@dataclass(frozen=True)
class _Step:
    cond_t: Tensor  # [C] time part of every layer's gate/shift pre-activation
    c_z: float
    c_v: float


@dataclass(frozen=True)
class _Attn:
    qkv_w: Tensor
    qkv_b: Tensor
    out_w: Tensor
    out_b: Tensor
    ff1_w: Tensor
    ff1_b: Tensor
    ff2_w: Tensor
    ff2_b: Tensor
    norm1: tuple[Tensor, Tensor]
    norm2: tuple[Tensor, Tensor]
    eps1: float
    eps2: float


def _frozen(t: Tensor) -> Tensor:
    return t.detach().clone()


def _update_coefficients(steps: int, convention: str) -> list[tuple[float, float, float]]:
    """(time label, c_z, c_v) per step such that ddim_update gives c_z z + c_v v."""
    grid = schedule.time_grid(steps)
    out = []
    one, zero = torch.ones(1, 1), torch.zeros(1, 1)
    for i in range(steps):
        t, s = grid[i : i + 1], grid[i + 1 : i + 2]
        label = sampler.time_label(t, s, convention)
        readout = sampler.readout_time(t, s, convention)
        c_z = sampler.ddim_update(zero, one, t, s, readout)[0]
        c_v = sampler.ddim_update(one, zero, t, s, readout)[0]
        out.append((float(label), float(c_z), float(c_v)))
    return out


class InferencePlan:
    """Sampling for one frozen ``TrajectoryModel``; build once, call per batch."""

    def __init__(self, model: TrajectoryModel) -> None:
        self.config = model.config
        self.encoder = model.encoder  # already one fused LSTM call per history when unmasked
        self.encoder.eval()
        den = model.denoiser
        cfg = den.config
        self.heads = cfg.heads
        self.time_dim = cfg.time_dim
        self.horizon = cfg.horizon
        layers: list[ConcatSquashLinear] = [den.embed, *den.head]  # type: ignore[list-item]
        # Gate pre-activations of all layers first, then all shifts: one sigmoid per step.
        gate_w = torch.cat([lin.hyper_gate.weight for lin in layers])
        gate_b = torch.cat([lin.hyper_gate.bias for lin in layers])
        shift_w = torch.cat([lin.hyper_bias.weight for lin in layers])
        w = torch.cat([gate_w, shift_w])  # [C, time_dim + F]
        self._cond_w_t = _frozen(w[:, : cfg.time_dim])
        self._cond_w_f = _frozen(w[:, cfg.time_dim :])
        self._cond_b = _frozen(torch.cat([gate_b, torch.zeros_like(gate_b)]))
        widths = [lin.layer.out_features for lin in layers]
        self._n_gate = sum(widths)
        self._splits = widths
        self._lin = [(_frozen(lin.layer.weight), _frozen(lin.layer.bias)) for lin in layers]
        p = self.horizon
        head_dim = 2 * den.config.hidden // den.config.heads
        self._pad = max(0, MIN_KEYS - p) if head_dim <= PAD_MAX_HEAD_DIM else 0
        pos = den.get_buffer("positions")
        self._positions = _frozen(pos)  # [P, 2H]
        keys = p + self._pad
        mask = torch.zeros(keys)
        mask[p:] = float("-inf")
        self._key_mask = mask[None, :]  # additive, broadcast over [B, heads, P, P + pad]
        self._attn = [self._freeze_layer(layer) for layer in den.transformer]  # type: ignore[arg-type]
        self._steps: dict[int, list[_Step]] = {}

    @staticmethod
    def _freeze_layer(layer: EncoderLayer) -> _Attn:
        return _Attn(
            qkv_w=_frozen(layer.qkv.weight),
            qkv_b=_frozen(layer.qkv.bias),
            out_w=_frozen(layer.out.weight),
            out_b=_frozen(layer.out.bias),
            ff1_w=_frozen(layer.ff1.weight),
            ff1_b=_frozen(layer.ff1.bias),
            ff2_w=_frozen(layer.ff2.weight),
            ff2_b=_frozen(layer.ff2.bias),
            norm1=(_frozen(layer.norm1.weight), _frozen(layer.norm1.bias)),
            norm2=(_frozen(layer.norm2.weight), _frozen(layer.norm2.bias)),
            eps1=layer.norm1.eps,
            eps2=layer.norm2.eps,
        )

    def _schedule(self, steps: int) -> list[_Step]:
        plan = self._steps.get(steps)
        if plan is None:
            plan = []
            for label, c_z, c_v in _update_coefficients(steps, self.config.sampler):
                temb = sinusoidal_time_embedding(torch.tensor([label]), self.time_dim)[0]
                plan.append(_Step(cond_t=self._cond_w_t @ temb, c_z=c_z, c_v=c_v))
            self._steps[steps] = plan
        return plan

    def _layer(self, x: Tensor, a: _Attn) -> Tensor:
        b, p, d = x.shape
        h = self.heads
        q, k, v = F.linear(x, a.qkv_w, a.qkv_b).view(b, p, 3, h, d // h).permute(2, 0, 3, 1, 4)
        if self._pad:
            k = F.pad(k, (0, 0, 0, self._pad))
            v = F.pad(v, (0, 0, 0, self._pad))
        mask = self._key_mask if self._pad else None  # nothing to mask: keys as they are
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        att = F.linear(att.transpose(1, 2).reshape(b, p, d), a.out_w, a.out_b)
        x = F.layer_norm(x + att, (d,), a.norm1[0], a.norm1[1], a.eps1)
        ff = F.linear(F.relu(F.linear(x, a.ff1_w, a.ff1_b)), a.ff2_w, a.ff2_b)
        return F.layer_norm(x + ff, (d,), a.norm2[0], a.norm2[1], a.eps2)

    def _velocity(self, z: Tensor, cond: Tensor) -> Tensor:
        """v_hat [R, S, P, 2] from z [R, S, P, 2] and this step's pre-activations [R, C]."""
        r, s, p, _ = z.shape
        gates = torch.sigmoid(cond[:, : self._n_gate]).split(self._splits, dim=1)
        shifts = cond[:, self._n_gate :].split(self._splits, dim=1)
        (w0, b0), *head = self._lin
        x = torch.addcmul(
            shifts[0][:, None, None, :], F.linear(z, w0, b0), gates[0][:, None, None, :]
        )
        x = (x + self._positions).reshape(r * s, p, -1)
        for a in self._attn:
            x = self._layer(x, a)
        x = x.reshape(r, s, p, -1)
        for i, (w, b) in enumerate(head, start=1):
            x = torch.addcmul(
                shifts[i][:, None, None, :], F.linear(x, w, b), gates[i][:, None, None, :]
            )
            if i < len(head):
                x = F.leaky_relu(x)
        return x

    @torch.inference_mode()
    def sample(self, batch: Batch, *, steps: int, noise: Tensor) -> Tensor:
        """World positions [B, N, P, 2] from K = ``steps`` DDIM steps on ``noise`` [B, N, P, 2]."""
        self._check_noise(noise, batch.hist.shape[0])
        cond_f = self._context(batch)
        z = self._denoise(noise, cond_f, steps)
        return batch.placement.to_world(
            integrate_velocity(
                z, batch.origin[:, None, :], self.config.dt, self.config.standardisation
            )
        )

    def _check_noise(self, noise: Tensor, rows: int) -> None:
        if noise.dim() != 4 or noise.shape[0] != rows or noise.shape[2:] != (self.horizon, 2):
            want = f"[{rows}, N, {self.horizon}, 2]"
            raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {want}")

    def _context(self, batch: Batch) -> Tensor:
        """Every layer's gate and shift pre-activations from f: [B, C], once per request."""
        return torch.addmm(self._cond_b, self.encoder(batch), self._cond_w_f.T)

    def _denoise(self, noise: Tensor, cond_f: Tensor, steps: int) -> Tensor:
        """K DDIM steps from ``noise`` [B, N, P, 2]: standardised future velocities."""
        return self._run(noise, cond_f, steps, 0, steps)

    def _run(self, z: Tensor, cond_f: Tensor, steps: int, start: int, stop: int) -> Tensor:
        for step in self._schedule(steps)[start:stop]:
            v = self._velocity(z, cond_f + step.cond_t)
            z = torch.add(z * step.c_z, v, alpha=step.c_v)
        return z

    # -- a request in pieces (the service's large requests: a few ms of work per call,
    # so that other requests, deadlines and cancellations get a turn in between) ------
    @torch.inference_mode()
    def context(self, batch: Batch) -> tuple[Tensor, Placement]:
        """(cond_f [B, C], placement): what every step of ``batch``'s rows needs,
        computed once (:meth:`sample` = ``context`` + ``advance`` over all steps)."""
        return self._context(batch), batch.placement

    @torch.inference_mode()
    def advance(
        self,
        z: Tensor,
        cond_f: Tensor,
        *,
        steps: int,
        start: int,
        stop: int,
        placement: Placement | None = None,
    ) -> Tensor:
        """Steps ``[start, stop)`` of the K = ``steps`` schedule from ``z`` [B, N, P, 2]
        (the noise at ``start == 0``); with ``placement`` (:meth:`context`'s; give it
        with ``stop == steps``) world positions, else the state for the next piece.
        Pieces that cover ``[0, steps)`` in order give :meth:`sample`'s answer."""
        if not 0 <= start < stop <= steps:
            raise ValueError(f"steps [{start}, {stop}) are not within [0, {steps})")
        self._check_noise(z, cond_f.shape[0])
        return self._advance(z, cond_f, steps, start, stop, placement)

    def _advance(
        self,
        z: Tensor,
        cond_f: Tensor,
        steps: int,
        start: int,
        stop: int,
        placement: Placement | None,
    ) -> Tensor:
        z = self._run(z, cond_f, steps, start, stop)
        if placement is None:
            return z
        return placement.to_world(
            integrate_velocity(
                z, placement.origin[:, None, :], self.config.dt, self.config.standardisation
            )
        )
