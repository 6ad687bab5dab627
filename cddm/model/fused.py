"""The fused sampler: :class:`InferencePlan` with its K denoiser steps in one native call.

The encoder and the per-request context projection stay in torch (a handful
of ops, one fused LSTM call per history); the K DDIM steps of the denoiser,
which are ~1,150 tiny torch ops per call at serving sizes, run in
``cddm/model/_fused.cpp`` with every sequence (agent x sample) as a SIMD lane
(see that file for the layout). The math is the plan's, in fp32, so results
equal ``TrajectoryModel.sample`` with the same noise to ~1e-6 m
(``tests/model/test_fused.py``).

The native module is built at install (``setup.py``; optional: without a
compiler the build skips it). :func:`available` says whether it is there;
the service selects the path by setting and falls back to the PyTorch plan
when it is not.
"""

from __future__ import annotations

import torch
from torch import Tensor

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
    return None


def _f32(t: Tensor) -> Tensor:
    return t.detach().to(torch.float32).contiguous().clone()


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
        for a in self._attn:
            weights += [
                _f32(t)
                for t in (
                    a.qkv_w,
                    a.qkv_b,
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

    def _denoise(self, noise: Tensor, cond_f: Tensor, steps: int) -> Tensor:
        rows, samples = noise.shape[:2]
        if rows == 0 or samples == 0 or steps < 1:
            return super()._denoise(noise, cond_f, steps)
        assert _fused is not None  # checked at construction
        z0 = noise.to(torch.float32).contiguous()
        cf = cond_f.to(torch.float32).contiguous()
        cond_t, c_z, c_v = self._step_tables(steps)
        out = torch.empty_like(z0)
        p, d, heads, layers, h1, h2, d_ff = self._dims_model
        dims = (rows, samples, p, steps, d, heads, layers, h1, h2, d_ff)
        ptrs = tuple(t.data_ptr() for t in (z0, out, cf, cond_t, c_z, c_v, *self._weights))
        _fused.sample(ptrs, dims, self._eps)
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
