"""The fused sampler: :class:`InferencePlan` with its K denoiser steps in one native call.

Two native calls per batch (``cddm/model/_fused.cpp``): the context encoder
with the projection of f onto every gate and shift (``encode``: the LSTMs with
up to 4 sequences sharing each weight load), then the K DDIM steps of the
denoiser (``sample``: every sequence, agent x sample, a SIMD lane), which are
~1,150 tiny torch ops per call at serving sizes in the PyTorch plan. The math
is the plan's, in fp32, so results equal ``TrajectoryModel.sample`` with the
same noise to ~1e-6 m (``tests/model/test_fused.py``).

The native module is built at install (``setup.py``; optional: without a
compiler the build skips it). :func:`available` says whether it is there;
the service selects the path by setting and falls back to the PyTorch plan
when it is not.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from cddm.data.features import (
    Batch,
    Placement,
    heading_rotations_np,
    integrate_velocity,
    into_frame_np,
    last_step,
)
from cddm.model.encoder import ContextEncoder
from cddm.model.inference import InferencePlan
from cddm.model.trajectory import TrajectoryModel

try:
    from cddm.model import _fused  # type: ignore[attr-defined]
except ImportError:  # not built (no compiler at install): the PyTorch plan serves
    _fused = None

MAX_TOKENS = 64  # _fused.cpp's kMaxTokens
MAX_LAYERS = 8  # _fused.cpp's kMaxLayers


def available() -> bool:
    """Whether the native module was built and imports."""
    return _fused is not None


def unsupported(model: TrajectoryModel) -> str | None:
    """Why ``model`` cannot use the fused sampler, or None when it can."""
    if _fused is None:
        return "the native module cddm.model._fused is not built"
    den = model.denoiser
    cfg = den.config
    d = 2 * cfg.hidden
    if cfg.horizon > MAX_TOKENS:
        return f"horizon {cfg.horizon} > {MAX_TOKENS}"
    if cfg.layers > MAX_LAYERS:
        return f"{cfg.layers} layers > {MAX_LAYERS}"
    if d % cfg.heads:
        return f"width {d} is not divisible by {cfg.heads} heads"
    if any(layer.ff1.out_features < d for layer in den.transformer):  # type: ignore[union-attr,operator]
        return "feed-forward narrower than the model width"
    enc = model.encoder.config
    if enc.history_hidden % 8 or enc.edge_hidden % 8:
        return "encoder widths must be multiples of 8"
    return None


def fold_flops(model: TrajectoryModel) -> tuple[int, int]:
    """What folding the embedding into the first layer's QKV (``_fused.cpp``) changes in
    the arithmetic: (FLOPs saved per sample and step, FLOPs added per agent and step).

    Per token the 3D x D product (2 FLOPs per multiply-add) becomes 2 multiply-adds
    and an add per output; per (agent, step) M and c cost three 3D x D products.
    """
    cfg = model.denoiser.config
    d, p = 2 * cfg.hidden, cfg.horizon
    saved = p * 3 * d * (2 * d - 5)
    added = 3 * (2 * 3 * d * d)
    return saved, added


def _f32(t: Tensor) -> Tensor:
    return t.detach().to(torch.float32).contiguous().clone()


def _encoder_weights(
    enc: ContextEncoder, w_c: Tensor, b_c: Tensor
) -> tuple[list[Tensor], tuple[int, int, int, int]]:
    """The encoder's weights as the native encoder reads them, and its dims: each
    LSTM's [W_ih | W_hh] transposed with one bias, the attention projections
    transposed, and the output layer folded into the projection ``w_c``, ``b_c`` that
    follows it (its output: b_c + w_c (W_out [ego, infl] + b_out))."""
    f64 = torch.float64

    def cell(c: torch.nn.LSTMCell) -> list[Tensor]:
        w = torch.cat([c.weight_ih, c.weight_hh], dim=1).T
        return [_f32(w), _f32(c.bias_ih + c.bias_hh)]

    w_c = w_c.to(f64)
    cond_wt = (w_c @ enc.out.weight.to(f64)).T
    cond_b = b_c.to(f64) + w_c @ enc.out.bias.to(f64)
    dims = (
        enc.config.state_dim,
        enc.config.history_hidden,
        enc.config.edge_hidden,
        int(w_c.shape[0]),
    )
    weights = [
        *cell(enc.history),
        *cell(enc.edge),
        _f32(enc.query.weight.T),
        _f32(enc.query.bias),
        _f32(enc.key.weight.T),
        _f32(enc.key.bias),
        _f32(cond_wt),
        _f32(cond_b),
    ]
    return weights, dims


def _encode(
    batch: Batch, weights: tuple[int, ...], dims: tuple[int, int, int, int], threads: int = 1
) -> Tensor:
    """The native encoder on a batch's features (``weights``: their addresses), its rows
    split over ``threads`` OpenMP workers in the native call (every row's result is the
    same at any thread count)."""
    assert _fused is not None  # checked by the callers
    state, hh, he, n_out = dims
    hist = batch.hist.to(torch.float32).contiguous()
    rows, steps = hist.shape[:2]
    nbr = batch.nbr.to(torch.float32).contiguous()
    hist_mask = batch.hist_mask.to(torch.bool).contiguous()
    nbr_mask = batch.nbr_mask.to(torch.bool).contiguous()
    slots = nbr.shape[1]
    if hist.shape[2] != state or nbr.shape != (rows, slots, steps, state):
        raise ValueError(f"batch features {tuple(hist.shape)} / {tuple(nbr.shape)} do not fit")
    if hist_mask.shape != (rows, steps) or nbr_mask.shape != (rows, slots, steps):
        raise ValueError("batch masks do not fit its features")
    out = torch.empty(rows, n_out, dtype=torch.float32)
    if rows == 0:
        return out
    views = (hist, hist_mask, nbr, nbr_mask)
    ptrs = tuple(t.data_ptr() for t in views) + weights + (out.data_ptr(),)
    _fused.encode(ptrs, (rows, slots, steps, state, hh, he, n_out, max(1, threads)))
    return out


class FrozenEncoder:
    """A frozen context encoder's f [B, F] in one native call, for training on it.

    A student trains on its teacher's encoder, frozen: every batch's context is the
    encoder's eval-mode forward without a gradient, which in torch is ~150 small ops
    (two masked LSTMs over 8 steps, the attention over neighbours) and, measured by
    ``scripts/bench_train.py``, over a third of the H=16 student's step. This is the
    fused sampler's native encoder with an identity after the output layer: the same
    math in fp32, f equal to ``encoder(batch)`` to ~1e-6 (tests/model/test_fused.py).
    The weights are read once: build it after the encoder is frozen (a later change to
    the encoder's weights is not seen).
    """

    def __init__(self, encoder: ContextEncoder) -> None:
        why = encoder_unsupported(encoder)
        if why is not None:
            raise RuntimeError(f"native encoder unavailable: {why}")
        f = encoder.config.context_dim
        eye = torch.eye(f, dtype=torch.float64)
        self._weights, self._dims = _encoder_weights(
            encoder, eye, torch.zeros(f, dtype=torch.float64)
        )
        self._ptrs = tuple(t.data_ptr() for t in self._weights)

    @torch.no_grad()
    def __call__(self, batch: Batch) -> Tensor:
        """f [B, F]; its rows split over torch's intra-op thread count, as torch's own
        encoder would use them."""
        return _encode(batch, self._ptrs, self._dims, torch.get_num_threads())


def frozen_context(
    encoder: ContextEncoder, device: str | torch.device, precision: str
) -> FrozenEncoder | None:
    """The native context of a frozen ``encoder`` where it computes what training on
    ``device`` at ``precision`` would (the CPU in fp32), else None (use the encoder)."""
    if torch.device(device).type != "cpu" or precision != "fp32":
        return None
    if encoder_unsupported(encoder) is not None:
        return None
    return FrozenEncoder(encoder)


def encoder_unsupported(encoder: ContextEncoder) -> str | None:
    """Why ``encoder`` cannot run natively, or None when it can."""
    if _fused is None:
        return "the native module cddm.model._fused is not built"
    c = encoder.config
    if c.history_hidden % 8 or c.edge_hidden % 8 or c.context_dim % 8:
        return "encoder widths must be multiples of 8"
    return None


class FusedPlan(InferencePlan):
    """:class:`InferencePlan` whose denoising loop is one native call per batch."""

    def __init__(self, model: TrajectoryModel) -> None:
        why = unsupported(model)
        if why is not None:
            raise RuntimeError(f"fused sampler unavailable: {why}")
        super().__init__(model)
        den = model.denoiser
        cfg = den.config
        self._d_ff = den.transformer[0].ff1.out_features  # type: ignore[union-attr]
        (w0, b0), *head = self._lin
        weights = [_f32(w0), _f32(b0), _f32(self._positions)]
        eps: list[float] = []
        d = 2 * cfg.hidden
        # softmax in base 2 (_fused.cpp's attention): queries scaled by log2(e) / sqrt(dh)
        q_scale = torch.ones(3 * d, dtype=torch.float64)
        q_scale[:d] = math.log2(math.e) / math.sqrt(d // cfg.heads)
        for a in self._attn:
            weights += [
                _f32(t)
                for t in (
                    a.qkv_w.to(torch.float64) * q_scale[:, None],
                    a.qkv_b.to(torch.float64) * q_scale,
                    a.out_w,
                    a.out_b,
                    a.ff1_w,
                    a.ff1_b,
                    a.ff2_w,
                    a.ff2_b,
                    *a.norm1,
                    *a.norm2,
                )
            ]
            eps += [float(a.eps1), float(a.eps2)]
        # the first layer's QKV folded through the embedding (_fused.cpp): Wqkv pos[t]
        # [P, 3D] and Wqkv^T [D, 3D], from the scaled weights above
        qkv0 = self._attn[0].qkv_w.to(torch.float64) * q_scale[:, None]
        weights[3:3] = [
            _f32(self._positions.to(torch.float64) @ qkv0.T),
            _f32(qkv0.T.contiguous()),
        ]
        for w, b in head:
            weights += [_f32(w), _f32(b)]
        self._weights = weights  # kept alive: the native call reads them by address
        self._eps = tuple(eps)
        self._dims_model = (
            self.horizon,
            2 * cfg.hidden,
            cfg.heads,
            cfg.layers,
            cfg.hidden,
            cfg.hidden // 2,
            self._d_ff,
        )
        self._tables: dict[int, tuple[Tensor, Tensor, Tensor]] = {}
        self._encoder_weights = self._fold_encoder(model)
        # their addresses, once (the tensors are kept and never change)
        self._weight_ptrs = tuple(t.data_ptr() for t in self._weights)
        self._encoder_ptrs = tuple(t.data_ptr() for t in self._encoder_weights)
        std = self.config.standardisation
        self._feature_scales = (
            float(np.float32(self.config.dt)),
            std.pos_scale_m,
            std.vel_scale_m_s,
            std.acc_scale_m_s2,
            float(np.float32(std.heading_eps_m_s**2)),
        )

    def _fold_encoder(self, model: TrajectoryModel) -> list[Tensor]:
        """The encoder's weights with its output layer folded into the gate projection
        (cond_f = cond_b + W_c (W_out [ego, infl] + b_out), one product)."""
        weights, self._enc_dims = _encoder_weights(model.encoder, self._cond_w_f, self._cond_b)
        return weights

    def _context(self, batch: Batch) -> Tensor:
        """The encoder and the gate projection in one native call."""
        return _encode(batch, self._encoder_ptrs, self._enc_dims)

    @torch.inference_mode()
    def sample_positions(
        self,
        ego: np.ndarray,
        ego_mask: np.ndarray,
        nbr: np.ndarray,
        nbr_mask: np.ndarray,
        *,
        steps: int,
        noise: Tensor,
    ) -> Tensor:
        """:meth:`sample` from world positions, the features computed natively too.

        ``ego`` float32 ``[B, T, 2]`` with ``T`` the model's history and the last step
        observed, ``nbr`` ``[B, M, T, 2]`` (``M`` may be 0), bool masks ``[B, T]`` and
        ``[B, M, T]`` (values at masked steps are ignored, even NaN). The same result
        as ``sample(batch_from_positions(...))`` to float32 rounding (tested)."""
        cond_f, placement = self.context_positions(ego, ego_mask, nbr, nbr_mask)
        self._check_noise(noise, cond_f.shape[0])
        return placement.to_world(self._denoise(noise, cond_f, steps, origin=placement.origin))

    @torch.inference_mode()
    def context_positions(
        self, ego: np.ndarray, ego_mask: np.ndarray, nbr: np.ndarray, nbr_mask: np.ndarray
    ) -> tuple[Tensor, Placement]:
        """:meth:`context` from world positions (the arrays of :meth:`sample_positions`);
        a ``heading``-frame model's are rotated into each ego's frame first."""
        ego = np.ascontiguousarray(ego, np.float32)
        nbr = np.ascontiguousarray(nbr, np.float32)
        ego_m = np.ascontiguousarray(ego_mask, bool)
        nbr_m = np.ascontiguousarray(nbr_mask, bool)
        rows, hist = ego.shape[0], self.config.history
        if ego.shape != (rows, hist, 2) or ego_m.shape != (rows, hist):
            raise ValueError(f"ego {ego.shape} / mask {ego_m.shape}: expected [B, {hist}, 2]")
        if nbr.ndim != 4 or nbr.shape[0] != rows or nbr.shape[2:] != (hist, 2):
            raise ValueError(f"nbr {nbr.shape}: expected [{rows}, M, {hist}, 2]")
        if nbr_m.shape != nbr.shape[:3]:
            raise ValueError(f"nbr_mask {nbr_m.shape} vs nbr {nbr.shape}")
        if rows and not ego_m[:, -1].all():
            raise ValueError("the ego's current (last) step must be observed")
        origin = np.ascontiguousarray(ego[:, -1, :])
        rotation = None
        if self.config.frame == "heading" and rows:
            rotation = heading_rotations_np(ego, ego_m, self.config.dt)
            ego, nbr = (np.ascontiguousarray(a) for a in into_frame_np(ego, nbr, origin, rotation))
        assert _fused is not None
        state, hh, he, n_cond = self._enc_dims
        cond_f = torch.empty(rows, n_cond, dtype=torch.float32)
        if rows:
            arrays = (ego, ego_m, nbr, nbr_m)
            ptrs = tuple(a.ctypes.data for a in arrays) + self._encoder_ptrs + (cond_f.data_ptr(),)
            dims = (rows, nbr.shape[1], hist, state, hh, he, n_cond)
            _fused.encode(ptrs, dims, self._feature_scales)
        return cond_f, Placement(
            torch.from_numpy(origin),
            None if rotation is None else torch.from_numpy(rotation),
            last_step(ego, ego_m) if self.config.cv_residual else None,
        )

    @torch.inference_mode()
    def context(self, batch: Batch) -> tuple[Tensor, Placement]:
        return self._context(batch), batch.placement._replace(
            origin=batch.origin.to(torch.float32).contiguous()
        )

    def _advance(
        self,
        z: Tensor,
        cond_f: Tensor,
        steps: int,
        start: int,
        stop: int,
        placement: Placement | None,
    ) -> Tensor:
        """Natively: the pieces' answers equal one call's bit for bit (every sequence is
        a lane of its own, the state kept in float32)."""
        if placement is None:
            return self._denoise(z, cond_f, steps, start=start, stop=stop)
        origin = placement.origin.to(torch.float32).contiguous()
        out = self._denoise(z, cond_f, steps, origin=origin, start=start, stop=stop)
        return placement.to_world(out)

    def _step_tables(self, steps: int) -> tuple[Tensor, Tensor, Tensor]:
        """cond_t [K, C], c_z [K], c_v [K] of a step count, built once."""
        tab = self._tables.get(steps)
        if tab is None:
            plan = self._schedule(steps)
            tab = (
                _f32(torch.stack([s.cond_t for s in plan])),
                torch.tensor([s.c_z for s in plan], dtype=torch.float32),
                torch.tensor([s.c_v for s in plan], dtype=torch.float32),
            )
            self._tables[steps] = tab
        return tab

    @torch.inference_mode()
    def sample(self, batch: Batch, *, steps: int, noise: Tensor) -> Tensor:
        """:meth:`InferencePlan.sample`, integrated to world positions natively too."""
        rows = batch.hist.shape[0]
        self._check_noise(noise, rows)
        origin = batch.origin.to(torch.float32).contiguous()
        return batch.placement.to_world(
            self._denoise(noise, self._context(batch), steps, origin=origin)
        )

    def _denoise(
        self,
        noise: Tensor,
        cond_f: Tensor,
        steps: int,
        origin: Tensor | None = None,
        start: int = 0,
        stop: int | None = None,
    ) -> Tensor:
        """Steps [start, stop) of K natively; with ``origin`` [B, 2], world positions (the
        plan's ``integrate_velocity``), else the standardised velocities."""
        stop = steps if stop is None else stop
        rows, samples = noise.shape[:2]
        if rows == 0 or samples == 0 or steps < 1:
            z = super()._run(noise, cond_f, steps, start, stop)
            if origin is None:
                return z
            return integrate_velocity(
                z, origin[:, None, :], self.config.dt, self.config.standardisation
            )
        assert _fused is not None  # checked at construction
        z0 = noise.to(torch.float32).contiguous()
        cf = cond_f.to(torch.float32).contiguous()
        cond_t, c_z, c_v = self._step_tables(steps)
        if (start, stop) != (0, steps):
            cond_t, c_z, c_v = (t[start:stop].contiguous() for t in (cond_t, c_z, c_v))
        out = torch.empty_like(z0)
        p, d, heads, layers, h1, h2, d_ff = self._dims_model
        dims = (rows, samples, p, stop - start, d, heads, layers, h1, h2, d_ff)
        ptrs = tuple(t.data_ptr() for t in (z0, out, cf, cond_t, c_z, c_v)) + self._weight_ptrs
        if origin is None:
            _fused.sample(ptrs, dims, self._eps)
        else:  # positions: origin + dt * future_vel_scale * cumsum(z)
            scale = float(self.config.dt) * self.config.standardisation.future_vel_scale_m_s
            _fused.sample(ptrs, dims, self._eps, (origin.data_ptr(), scale))
        return out


SAMPLERS = ("auto", "fused", "torch")


def make_plan(model: TrajectoryModel, sampler: str = "auto") -> tuple[InferencePlan, str]:
    """The serving sampler of ``model`` and its name ("fused" or "torch").

    ``auto``: the fused sampler where it is built and supports the model, else
    the PyTorch plan; ``fused``: the fused sampler or an error saying why not;
    ``torch``: the PyTorch plan (the reference)."""
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    why = unsupported(model) if sampler != "torch" else "the torch sampler was asked for"
    if why is None:
        return FusedPlan(model), "fused"
    if sampler == "fused":
        raise RuntimeError(f"fused sampler unavailable: {why}")
    return InferencePlan(model), "torch"
