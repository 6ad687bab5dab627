"""The small denoiser's Transformer trunk in training: forward and backward natively.

At the H = 16 student's size (3 encoder layers of width 32 over 12 tokens) the trunk is
a few hundred tiny torch ops a training step, forward and backward, and the attention
takes torch's math path with its probability dropout drawn by the sequential Mersenne
Twister; the time is dispatch, not arithmetic (``scripts/bench_train.py``). Here
:class:`_Trunk` (an autograd Function) runs every layer in one native call each way
(``cddm/model/_trunk.cpp``): the same math as :class:`cddm.model.layers.EncoderLayer` in
training mode, fp32, with the dropout masks drawn by :func:`cddm.model.dropout.keep_mask`
(Philox, keyed from torch's generator), so ``torch.manual_seed`` still repeats a run.
Gradients equal torch autograd's on the same masks to float rounding
(``tests/model/test_trunk.py``).

It applies where :func:`applies` says so: a float32 CPU tensor with gradients on, the
layers in training mode, width 2H at most :data:`MAX_WIDTH` (the teacher's H = 256
trunk is matrix products, which torch does at the machine's GEMM rate), the native
module built, and :func:`current` "native" (``CDDM_TRUNK=torch`` in the environment,
or :func:`use`, keeps torch's layers). Cards record which (``precision["trunk"]``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any, Final, cast

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from cddm.model import dropout
from cddm.model.layers import EncoderLayer
from cddm.model.switch import Impl, Switch

try:
    from cddm.model import _trunk  # type: ignore[attr-defined]
except ImportError:  # not built (no compiler at install): torch's layers
    _trunk = None

ENV: Final = "CDDM_TRUNK"
MAX_WIDTH: Final = 128  # widest d_model (2H) run natively: the students' sizes
MAX_TOKENS: Final = 64  # _trunk.cpp's kMaxTokens
MAX_LAYERS: Final = 8  # _trunk.cpp's kMaxLayers
_switch = Switch(ENV, _trunk is not None, "trunk")


def available() -> bool:
    """Whether the native trunk was built and imports."""
    return _trunk is not None


def current() -> Impl:
    """What a trunk that fits gets now."""
    return _switch.current()


use = _switch.use


def fits(layers: Sequence[EncoderLayer], tokens: int) -> bool:
    """Whether the native trunk can run these layers (shape and uniform dropout)."""
    if not layers or len(layers) > MAX_LAYERS or tokens > MAX_TOKENS:
        return False
    first = layers[0]
    d = first.qkv.in_features
    return d <= MAX_WIDTH and all(
        layer.qkv.in_features == d
        and layer.nhead == first.nhead
        and layer.ff1.out_features == first.ff1.out_features
        and layer.dropout.p == first.dropout.p
        for layer in layers
    )


def impl_for(denoiser: nn.Module, device: str | torch.device, precision: str) -> Impl:
    """What ``denoiser`` (a :class:`cddm.model.denoiser.Denoiser`) training on ``device``
    at ``precision`` runs its trunk with: what :func:`applies` will say of its layers on
    its horizon (for the card and the log)."""
    layers = list(getattr(denoiser, "transformer", ()))
    tokens = int(getattr(getattr(denoiser, "config", None), "horizon", 0))
    native = torch.device(device).type == "cpu" and precision == "fp32"
    ok = native and current() == "native" and _static_fit(layers, tokens)
    return "native" if ok else "torch"


def _static_fit(seq: list[nn.Module], tokens: int) -> bool:
    """The layers are EncoderLayers the kernel runs on ``tokens`` tokens, with masks it can
    draw: native ones (the trunk never mixes torch's masks into its layers)."""
    if not seq or not all(isinstance(layer, EncoderLayer) for layer in seq):
        return False
    layers = cast(list[EncoderLayer], seq)
    p = layers[0].dropout.p
    return fits(layers, tokens) and (p == 0.0 or dropout.current() == "native")


def _encoder_layers(layers: Iterable[nn.Module]) -> list[EncoderLayer]:
    seq = list(layers)
    if not all(isinstance(layer, EncoderLayer) for layer in seq):
        raise TypeError("the native trunk runs cddm.model.layers.EncoderLayer layers only")
    return cast(list[EncoderLayer], seq)


def applies(modules: Iterable[nn.Module], x: Tensor) -> bool:
    """Whether ``run(layers, x)`` goes native: training, gradients on, fp32 CPU, x of shape
    [B >= 1, P >= 1, D] with D the layers' width, and :func:`fits`."""
    seq = list(modules)
    return (
        current() == "native"
        and torch.is_grad_enabled()
        and x.dtype == torch.float32
        and x.device.type == "cpu"
        and x.dim() == 3
        and x.shape[0] > 0
        and x.shape[1] > 0
        and not torch.is_autocast_enabled("cpu")
        and _static_fit(seq, x.shape[1])
        and all(cast(EncoderLayer, layer).training for layer in seq)
        and x.shape[2] == cast(EncoderLayer, seq[0]).qkv.in_features
    )


def _params(layer: EncoderLayer) -> list[Tensor]:
    """A layer's parameters in _trunk.cpp's order (its gradient slots)."""
    return [
        layer.qkv.weight,
        layer.qkv.bias,
        layer.out.weight,
        layer.out.bias,
        layer.ff1.weight,
        layer.ff1.bias,
        layer.ff2.weight,
        layer.ff2.bias,
        layer.norm1.weight,
        layer.norm1.bias,
        layer.norm2.weight,
        layer.norm2.bias,
    ]


def _pointers(params: Sequence[Tensor]) -> tuple[list[int], list[Tensor]]:
    """_trunk.cpp's 16 pointers per layer from _params order (and the transposes, which
    must outlive the call)."""
    ptrs: list[int] = []
    keep: list[Tensor] = []
    for i in range(0, len(params), 12):
        qw, qb, ow, ob, w1, b1, w2, b2, n1w, n1b, n2w, n2b = params[i : i + 12]
        trans = [w.t().contiguous() for w in (qw, ow, w1, w2)]
        keep += trans
        ptrs += [w.data_ptr() for w in (qw, ow, w1, w2, *trans)]
        ptrs += [t.data_ptr() for t in (qb, ob, b1, b2, n1w, n1b, n2w, n2b)]
    return ptrs, keep


def sizes(dims: tuple[int, ...]) -> tuple[int, int, int, int]:
    """(groups of 8 sequences, workspace and mask floats per group and layer, gradient
    floats per layer) of a trunk call with these dims."""
    return _trunk.sizes(dims)


def mask_views(masks: Tensor, dims: tuple[int, ...]) -> list[tuple[Tensor, Tensor, Tensor, Tensor]]:
    """The masks of a call in sequence layout, per layer: (probabilities [B, heads, P, P],
    m_1 [B, P, D], m_2 [B, P, F], m_3 [B, P, D]); ``masks`` [groups, layers, floats] holds
    each group's 8 sequences as the last axis of every slot."""
    b, p, d, heads, ff, n_layers = dims[:6]
    groups = masks.shape[0]
    lanes = masks.view(groups, n_layers, -1, 8).permute(0, 3, 1, 2)
    per_seq = lanes.reshape(groups * 8, n_layers, -1)[:b]
    out = []
    for layer in range(n_layers):
        a, m1, m2, m3 = torch.split(per_seq[:, layer], [heads * p * p, p * d, p * ff, p * d], dim=1)
        out.append((a.view(b, heads, p, p), m1.view(b, p, d), m2.view(b, p, ff), m3.view(b, p, d)))
    return out


class _Trunk(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: Tensor, masks: Tensor | None, meta: tuple[Any, ...], *params: Tensor
    ) -> Tensor:
        dims, eps = meta
        groups, ws_floats, _, _ = _trunk.sizes(dims)
        work = torch.empty((groups, dims[5], ws_floats), dtype=torch.float32)
        y = torch.empty_like(x)
        plist = [p.detach().contiguous() for p in params]
        wptrs, keep = _pointers(plist)
        head = [x.data_ptr(), y.data_ptr(), work.data_ptr()]
        head.append(0 if masks is None else masks.data_ptr())
        _trunk.forward(tuple(head + wptrs), dims, eps)
        del keep
        ctx.meta = meta
        ctx.has_masks = masks is not None
        ctx.save_for_backward(work, *([masks] if masks is not None else []), *plist)
        return y

    @staticmethod
    @once_differentiable  # one native call: no graph of its own to differentiate again
    def backward(ctx: Any, dy: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        dims, eps = ctx.meta
        saved = ctx.saved_tensors
        work = saved[0]
        masks = saved[1] if ctx.has_masks else None
        plist = saved[2:] if ctx.has_masks else saved[1:]
        _, _, _, per_layer = _trunk.sizes(dims)
        grads = torch.empty(dims[5] * per_layer, dtype=torch.float32)
        dy = dy.contiguous()
        dx = torch.empty_like(dy)
        wptrs, keep = _pointers(plist)
        head = [dy.data_ptr(), dx.data_ptr(), work.data_ptr()]
        head += [0 if masks is None else masks.data_ptr(), grads.data_ptr()]
        _trunk.backward(tuple(head + wptrs), dims, eps)
        del keep
        out: list[Tensor] = []
        offset = 0
        for p in plist:
            out.append(grads[offset : offset + p.numel()].view_as(p))
            offset += p.numel()
        return (dx, None, None, *out)


def run(modules: Iterable[nn.Module], x: Tensor) -> Tensor:
    """The layers applied to ``x`` [B, P, D] in training mode, natively (see
    :func:`applies`): dropout masks drawn here, one native call forward, one backward."""
    seq = _encoder_layers(modules)
    b, p, d = x.shape
    first = seq[0]
    dims = (b, p, d, first.nhead, first.ff1.out_features, len(seq), torch.get_num_threads())
    eps = tuple(float(e) for layer in seq for e in (layer.norm1.eps, layer.norm2.eps))
    groups, _, mask_floats, _ = _trunk.sizes(dims)
    drop = first.dropout.p
    masks = dropout.keep_mask((groups, len(seq), mask_floats), drop) if drop > 0 else None
    params = [t for layer in seq for t in _params(layer)]
    return _Trunk.apply(x.contiguous(), masks, (dims, eps), *params)
