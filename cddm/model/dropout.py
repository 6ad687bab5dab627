"""Dropout with a counter-based mask generator on the CPU.

torch's CPU dropout draws its mask from one sequential Mersenne Twister
(``bernoulli_``): ~13 ns an element here, 20 ms for one [256, 12, 512] activation
of the H = 256 teacher and nine of them a step, about a fifth of the training step
(``scripts/bench_train.py``). :class:`Dropout` draws the same kind of mask (each
element kept with probability 1 - p and scaled by 1 / (1 - p)) from Philox4x32-10
in native code (``cddm/model/_dropout.cpp``), keyed by 64 bits taken from torch's
global generator, so ``torch.manual_seed`` still makes a run repeatable. The
output is ``x * mask``: autograd saves the mask and the gradient is
``grad * mask``, as torch's.

A bfloat16 CPU tensor (bf16 autocast's activations) gets the same mask as
bfloat16 words (its 1 / (1 - p) rounded to bf16, as torch's bf16 dropout's is):
the same seed drops the same elements in either precision. Where the native
module is missing, the tensor is on another device or of another dtype, or
:func:`use` (or ``CDDM_DROPOUT=torch`` in the environment, for a whole process)
says ``"torch"``, it is torch's dropout. The Transformer layers' attention weights
are dropped by these masks too in training (:class:`cddm.model.layers.EncoderLayer`).
The two draw different masks from the same seed: a run is repeatable under one
implementation, and the training card records which (``precision["dropout"]``,
from :func:`impl_for`; each epoch's log line too).
"""

from __future__ import annotations

from typing import Final

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cddm.model.switch import Impl, Switch

try:
    from cddm.model import _dropout  # type: ignore[attr-defined]
except ImportError:  # not built (no compiler at install): torch's dropout
    _dropout = None

ENV: Final = "CDDM_DROPOUT"
_SPAN: Final = 65536  # the mask's 16 bits per element: p is quantised to 1/65536
_switch = Switch(ENV, _dropout is not None, "dropout")


def available() -> bool:
    """Whether the native mask generator was built and imports."""
    return _dropout is not None


NATIVE_DTYPES: Final = (torch.float32, torch.bfloat16)
PRECISIONS: Final = ("fp32", "bf16")  # training precisions whose activations are NATIVE_DTYPES


def current() -> Impl:
    """The implementation a float32 or bfloat16 CPU tensor gets now."""
    return _switch.current()


use = _switch.use


def impl_for(device: str | torch.device, precision: str) -> Impl:
    """What training on ``device`` at ``precision`` ("fp32", "bf16") draws its masks with
    (bf16 autocast's activations are bfloat16: native too)."""
    native = torch.device(device).type == "cpu" and precision in PRECISIONS
    return "native" if native and current() == "native" else "torch"


def keep_mask(
    shape: torch.Size | tuple[int, ...], p: float, dtype: torch.dtype = torch.float32
) -> Tensor:
    """A multiplier of ``shape`` (float32 or bfloat16): 1 / (1 - p) with probability
    1 - p, else 0. One seed gives the same zeros in either dtype."""
    if _dropout is None:
        raise RuntimeError("the native dropout module is not built")
    if not 0.0 <= p < 1.0:
        raise ValueError(f"dropout p must be in [0, 1), got {p}")
    if dtype not in NATIVE_DTYPES:
        raise ValueError(f"dropout mask dtype must be one of {NATIVE_DTYPES}, got {dtype}")
    out = torch.empty(shape, dtype=dtype)
    key = int(torch.randint(-(2**63), 2**63 - 1, (1,), dtype=torch.int64).item()) % 2**64
    threshold = round(p * _SPAN)
    scale = 1.0 / (1.0 - p)
    if dtype == torch.float32:
        _dropout.fill_mask(out.data_ptr(), out.numel(), key, threshold, scale)
    else:  # scale's bfloat16 bits, rounded as torch rounds
        bits = int(torch.tensor(scale, dtype=torch.bfloat16).view(torch.int16).item()) & 0xFFFF
        _dropout.fill_mask16(out.data_ptr(), out.numel(), key, threshold, bits)
    return out


def applies(x: Tensor) -> bool:
    """Whether :func:`dropout` of ``x`` draws the native mask (else it is torch's)."""
    return x.dtype in NATIVE_DTYPES and x.device.type == "cpu" and current() == "native"


def dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """``F.dropout(x, p, training)`` with the native mask where it applies."""
    if not training or p == 0.0:
        return x
    if not applies(x):
        return F.dropout(x, p, True)
    return x * keep_mask(x.shape, p, x.dtype)


class Dropout(nn.Module):
    """``nn.Dropout`` on :func:`dropout` (no parameters or buffers: checkpoints match)."""

    def __init__(self, p: float = 0.5) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout p must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"
