"""The native dropout masks (cddm.model.dropout): torch's dropout semantics (rate,
scale, gradient, eval and p = 0), independence of elements and calls, and runs that
repeat under torch.manual_seed."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from cddm.model import dropout as D

pytestmark = pytest.mark.skipif(not D.available(), reason="native dropout module not built")


def _sigmas(observed: float, p: float, n: int) -> float:
    return abs(observed - p) / (p * (1 - p) / n) ** 0.5


@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
def test_drops_at_rate_p_and_scales_the_rest(p: float) -> None:
    torch.manual_seed(0)
    x = torch.rand(2_000_000) + 0.5
    y = D.dropout(x, p, True)
    dropped = y == 0
    assert _sigmas(dropped.double().mean().item(), p, x.numel()) < 5
    torch.testing.assert_close(y[~dropped], x[~dropped] / (1 - p), rtol=1e-6, atol=0)


def test_elements_and_calls_are_independent() -> None:
    torch.manual_seed(1)
    p, n = 0.5, 1 << 21
    m = D.keep_mask((n,), p) == 0
    # neighbours (the two halves of one word), across words (lag 2) and blocks (lag 8)
    for lag in (1, 2, 7, 8, 64):
        both = (m[:-lag] & m[lag:]).double().mean().item()
        assert _sigmas(both, p * p, n - lag) < 5, lag
    again = D.keep_mask((n,), p) == 0  # the next call draws a new key
    assert _sigmas((m & again).double().mean().item(), p * p, n) < 5


def test_repeats_under_manual_seed_and_differs_across_seeds() -> None:
    x = torch.ones(4096)
    torch.manual_seed(7)
    a = D.dropout(x, 0.3, True)
    torch.manual_seed(7)
    b = D.dropout(x, 0.3, True)
    torch.manual_seed(8)
    c = D.dropout(x, 0.3, True)
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("n", [1, 7, 8, 9, 15, 17])
def test_a_partial_block_is_the_start_of_the_full_one(n: int) -> None:
    from cddm.model import _dropout  # type: ignore[attr-defined]

    full, part = torch.empty(24), torch.full((n + 1,), -1.0)
    _dropout.fill_mask(full.data_ptr(), 24, 12345, 32768, 2.0)
    _dropout.fill_mask(part.data_ptr(), n, 12345, 32768, 2.0)
    assert torch.equal(part[:n], full[:n]) and part[n] == -1.0  # nothing written past n
    assert set(full.tolist()) <= {0.0, 2.0}


def test_bf16_drops_the_elements_fp32_drops_and_keeps_its_dtype() -> None:
    x = torch.rand(100_000) + 0.5
    torch.manual_seed(5)
    full = D.dropout(x, 0.1, True)
    torch.manual_seed(5)
    half = D.dropout(x.to(torch.bfloat16), 0.1, True)
    assert half.dtype == torch.bfloat16
    assert torch.equal(half == 0, full == 0)  # the same mask from the same seed
    kept = full != 0
    # x and 1 / 0.9 each rounded to bf16, then their product: within a few bf16 ulps
    torch.testing.assert_close(half[kept].float(), full[kept], rtol=2e-2, atol=0)
    xb = x.to(torch.bfloat16).requires_grad_()
    torch.manual_seed(5)
    D.dropout(xb, 0.1, True).sum().backward()
    assert xb.grad is not None and xb.grad.dtype == torch.bfloat16
    assert torch.equal(xb.grad == 0, full == 0)
    torch.manual_seed(6)
    m32 = D.keep_mask((1000,), 0.1)
    torch.manual_seed(6)
    m16 = D.keep_mask((1000,), 0.1, torch.bfloat16)
    assert torch.equal(m16, m32.to(torch.bfloat16))  # scale rounded as torch rounds it
    with pytest.raises(ValueError, match="mask dtype"):
        D.keep_mask((4,), 0.1, torch.float64)


def test_gradient_is_the_mask() -> None:
    torch.manual_seed(2)
    x = torch.randn(64, 12, 32, requires_grad=True)
    y = D.dropout(x, 0.2, True)
    y.backward(torch.ones_like(y))
    assert x.grad is not None
    torch.testing.assert_close(x.grad, (y != 0).float() / 0.8)


def test_eval_p0_and_other_dtypes_behave_as_torch() -> None:
    x = torch.randn(256)
    assert D.dropout(x, 0.5, False) is x and D.dropout(x, 0.0, True) is x
    module = D.Dropout(0.5).eval()
    assert module(x) is x
    half = x.to(torch.float16)
    torch.manual_seed(3)
    h = D.dropout(half, 0.5, True)
    torch.manual_seed(3)
    assert h.dtype == torch.float16 and torch.equal(h, F.dropout(half, 0.5, True))  # torch's
    with D.use("torch"):
        assert D.current() == "torch" and D.impl_for("cpu", "fp32") == "torch"
        torch.manual_seed(3)
        ours = D.dropout(x, 0.5, True)
        torch.manual_seed(3)
        assert torch.equal(ours, F.dropout(x, 0.5, True))
    assert D.impl_for("cpu", "fp32") == "native" and D.impl_for("cpu", "bf16") == "native"
    assert D.impl_for("meta", "fp32") == "torch"
    with pytest.raises(ValueError, match="dropout implementation"):
        D.use("fast").__enter__()  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dropout p"):
        D.Dropout(1.0)


def test_the_model_trains_with_it_and_keeps_its_state_dict_keys() -> None:
    from cddm.model.layers import EncoderLayer

    layer = EncoderLayer(32, 4, 32, 0.1)
    assert isinstance(layer.dropout, D.Dropout)
    assert all("dropout" not in k for k in layer.state_dict())  # checkpoints unchanged
    layer.train()
    x = torch.randn(8, 12, 32)
    torch.manual_seed(4)
    a = layer(x)
    torch.manual_seed(4)
    assert torch.equal(a, layer(x)) and not torch.equal(a, layer.eval()(x))


def test_the_environment_chooses_for_a_process() -> None:
    import os
    import subprocess
    import sys

    code = "from cddm.model import dropout; print(dropout.current())"
    for value, want in (("torch", "torch"), ("native", "native")):
        env = {**os.environ, D.ENV: value}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert out.stdout.strip() == want
    env = {**os.environ, D.ENV: "fast"}
    bad = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert bad.returncode != 0 and "CDDM_DROPOUT must be one of" in bad.stderr
