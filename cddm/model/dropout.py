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

Where the native module is missing, the tensor is not a float32 CPU tensor
(bf16 autocast, CUDA), or :func:`use` (or ``CDDM_DROPOUT=torch`` in the
environment, for a whole process) says ``"torch"``, it is torch's dropout.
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


def current() -> Impl:
    """The implementation a float32 CPU tensor gets now."""
    return _switch.current()


use = _switch.use


def impl_for(device: str | torch.device, precision: str) -> Impl:
    """What training on ``device`` at ``precision`` ("fp32", "bf16") draws its masks with
    (bf16 autocast's activations are not float32: torch's)."""
    native = torch.device(device).type == "cpu" and precision == "fp32"
    return "native" if native and current() == "native" else "torch"


def keep_mask(shape: torch.Size | tuple[int, ...], p: float) -> Tensor:
    """A float32 multiplier of ``shape``: 1 / (1 - p) with probability 1 - p, else 0."""
    if _dropout is None:
        raise RuntimeError("the native dropout module is not built")
    if not 0.0 <= p < 1.0:
        raise ValueError(f"dropout p must be in [0, 1), got {p}")
    out = torch.empty(shape, dtype=torch.float32)
    key = int(torch.randint(-(2**63), 2**63 - 1, (1,), dtype=torch.int64).item()) % 2**64
    threshold = round(p * _SPAN)
    _dropout.fill_mask(out.data_ptr(), out.numel(), key, threshold, 1.0 / (1.0 - p))
    return out


def dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """``F.dropout(x, p, training)`` with the native mask where it applies."""
    if not training or p == 0.0:
        return x
    native = x.dtype == torch.float32 and x.device.type == "cpu" and current() == "native"
    if not native:
        return F.dropout(x, p, True)
    return x * keep_mask(x.shape, p)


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
