"""The native training trunk (cddm.model.trunk) against torch autograd on the same math."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cddm.model import dropout, trunk
from cddm.model.denoiser import Denoiser, DenoiserConfig
from cddm.model.layers import EncoderLayer

pytestmark = pytest.mark.skipif(not trunk.available(), reason="native trunk not built")

B, P, D, HEADS, FF, LAYERS = 5, 12, 32, 4, 32, 3


def _layers(p: float, seed: int = 0, d: int = D, ff: int = FF) -> nn.ModuleList:
    torch.manual_seed(seed)
    layers = nn.ModuleList(EncoderLayer(d, HEADS, ff, p) for _ in range(LAYERS))
    with torch.no_grad():  # non-trivial norms, so their gradients are checked too
        for layer in layers:
            for norm in (layer.norm1, layer.norm2):
                norm.weight.uniform_(0.5, 1.5)
                norm.bias.uniform_(-0.2, 0.2)
    return layers.train()


def _dims(b: int = B) -> tuple[int, ...]:
    return (b, P, D, HEADS, FF, LAYERS, torch.get_num_threads())


def _reference(layers: nn.ModuleList, x: Tensor, masks: Tensor | None) -> Tensor:
    """EncoderLayer's training math in plain torch ops, with the given masks."""
    views = trunk.mask_views(masks, _dims(x.shape[0])) if masks is not None else None
    for i, layer in enumerate(layers):
        b, p, d = x.shape
        dh = d // HEADS
        q, k, v = layer.qkv(x).view(b, p, 3, HEADS, dh).permute(2, 0, 3, 1, 4)
        probs = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(dh), dim=-1)
        if masks is not None:
            ma, m1, m2, m3 = views[i]
            probs = probs * ma
        att = (probs @ v).transpose(1, 2).reshape(b, p, d)
        u = layer.out(att)
        x1 = layer.norm1(x + (u * m1 if masks is not None else u))
        h = F.relu(layer.ff1(x1))
        g = layer.ff2(h * m2 if masks is not None else h)
        x = layer.norm2(x1 + (g * m3 if masks is not None else g))
    return x


def _grads(layers: nn.ModuleList, x: Tensor, fn, weight: Tensor) -> list[Tensor]:
    for prm in layers.parameters():
        prm.grad = None
    xi = x.clone().requires_grad_(True)
    y = fn(xi)
    (y * weight).sum().backward()
    return [y.detach(), xi.grad] + [prm.grad.clone() for prm in layers.parameters()]


def _native_with(masks: Tensor | None):
    def fn(layers: nn.ModuleList, x: Tensor) -> Tensor:
        seq = list(layers)
        dims = _dims(x.shape[0])
        eps = tuple(float(e) for layer in seq for e in (layer.norm1.eps, layer.norm2.eps))
        params = [t for layer in seq for t in trunk._params(layer)]
        return trunk._Trunk.apply(x, masks, (dims, eps), *params)

    return fn


def test_the_reference_is_the_layer_without_dropout() -> None:
    layers = _layers(0.0)
    x = torch.randn(B, P, D)
    out = x
    for layer in layers:
        out = layer(out)
    torch.testing.assert_close(_reference(layers, x, None), out, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("batch", [B, 19])  # one partial group of 8 lanes; three groups
@pytest.mark.parametrize("with_masks", [False, True])
def test_forward_and_gradients_equal_autograd_on_the_same_masks(
    with_masks: bool, batch: int
) -> None:
    layers = _layers(0.1)
    x = torch.randn(batch, P, D)
    weight = torch.randn(batch, P, D)  # a loss that weighs every output differently
    masks = None
    if with_masks:
        groups, _, per, _ = trunk.sizes(_dims(batch))
        torch.manual_seed(3)
        masks = dropout.keep_mask((groups, LAYERS, per), 0.3)
        assert 0 < int((masks == 0).sum()) < masks.numel()
    ref = _grads(layers, x, lambda xi: _reference(layers, xi, masks), weight)
    nat = _grads(layers, x, lambda xi: _native_with(masks)(layers, xi), weight)
    names = ["y", "dx"] + [n for n, _ in layers.named_parameters()]
    for name, a, b in zip(names, nat, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=2e-4, atol=2e-5, msg=name)


def test_the_denoiser_trains_natively_with_torchs_results_without_dropout() -> None:
    cfg = DenoiserConfig(hidden=16, dropout=0.0)
    torch.manual_seed(0)
    model = Denoiser(cfg).train()
    y, t, f = torch.randn(6, 2, 12, 2), torch.rand(6), torch.randn(6, cfg.context_dim)
    results = {}
    for impl in ("native", "torch"):
        model.zero_grad()
        with trunk.use(impl):
            assert trunk.applies(model.transformer, torch.zeros(1, 12, 32)) == (impl == "native")
            loss = (model(y, t, f) ** 2).mean()
        loss.backward()
        results[impl] = [loss.detach()] + [p.grad.clone() for p in model.parameters()]
    for a, b in zip(results["native"], results["torch"], strict=True):
        torch.testing.assert_close(a, b, rtol=2e-4, atol=2e-6)


def test_no_second_order_gradients() -> None:
    layers = _layers(0.0)
    x = torch.randn(B, P, D, requires_grad=True)
    (g,) = torch.autograd.grad(trunk.run(layers, x).sum(), x, create_graph=True)
    with pytest.raises(RuntimeError):
        g.sum().backward()  # once_differentiable: an error, not a silently wrong gradient


def test_dropout_follows_the_seed_and_is_on_only_in_training() -> None:
    layers = _layers(0.1)
    x = torch.randn(B, P, D)
    torch.manual_seed(5)
    a = trunk.run(layers, x)
    torch.manual_seed(5)
    b = trunk.run(layers, x)
    torch.manual_seed(6)
    c = trunk.run(layers, x)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    layers.eval()
    assert not trunk.applies(layers, x)  # eval: torch's layers (no dropout)


def test_threads_split_sequences_without_changing_results() -> None:
    layers = _layers(0.1)
    x = torch.randn(37, P, D)  # five groups of 8 lanes, over 1 and 3 threads
    weight = torch.randn(37, P, D)
    before = torch.get_num_threads()
    out = {}
    try:
        for n in (1, 3):
            torch.set_num_threads(n)
            torch.manual_seed(9)
            out[n] = _grads(layers, x, lambda xi: trunk.run(layers, xi), weight)
        torch.set_num_threads(3)
        torch.manual_seed(9)
        again = _grads(layers, x, lambda xi: trunk.run(layers, xi), weight)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(out[1][0], out[3][0])  # the forward is per sequence
    for a, b in zip(out[1], out[3], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)  # sums in another order
    for a, b in zip(out[3], again, strict=True):  # the thread count decides, not timing
        assert torch.equal(a, b)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_the_kernels_work_on_torchs_own_openmp_threads() -> None:
    """Threads of their own would compete with torch's OpenMP threads, which spin after
    each parallel op (measured: no gain from a second thread): the native kernels are
    built with OpenMP and, loaded after torch, share its one OpenMP runtime."""
    from cddm.model import _trunk, fused  # type: ignore[attr-defined]

    assert _trunk.openmp() > 0
    if fused.available():
        from cddm.model import _fused  # type: ignore[attr-defined]

        assert _fused.openmp() > 0
    maps = Path("/proc/self/maps").read_text().splitlines()
    runtimes = {"libgomp", "libomp", "libiomp5"}
    loaded = {ln.split()[-1] for ln in maps if any(r in ln.split()[-1] for r in runtimes)}
    assert len(loaded) == 1, loaded


def test_where_it_does_not_apply() -> None:
    layers = _layers(0.1)
    x = torch.randn(B, P, D)
    assert trunk.applies(layers, x)
    with torch.no_grad():
        assert not trunk.applies(layers, x)
    with trunk.use("torch"):
        assert not trunk.applies(layers, x)
    assert not trunk.applies(layers, x.double())
    assert not trunk.applies(layers, x[:0])  # an empty batch: torch's layers
    wide = _layers(0.1, d=2 * trunk.MAX_WIDTH, ff=2 * trunk.MAX_WIDTH)
    assert not trunk.applies(wide, torch.randn(B, P, 2 * trunk.MAX_WIDTH))
    # shapes the layers do not take: torch's layers (and their errors)
    assert not trunk.applies(layers, torch.randn(B, P, D // 2))
    assert not trunk.applies(layers, torch.randn(B, P, 2 * D))
    assert not trunk.applies(layers, torch.randn(B, 2, P, D))
    assert not trunk.applies(layers, torch.randn(B, 0, D))
    assert not trunk.applies([nn.Linear(D, D)], x)
    with dropout.use("torch"):  # the trunk draws native masks only: torch's masks, torch's layers
        assert not trunk.applies(layers, x)
    # what cards record: what applies() will say of a denoiser on its horizon
    student, teacher = Denoiser(DenoiserConfig(hidden=16)), Denoiser(DenoiserConfig(hidden=256))
    assert trunk.impl_for(student, "cpu", "fp32") == "native"
    assert trunk.impl_for(teacher, "cpu", "fp32") == "torch"
    assert trunk.impl_for(student, "cpu", "bf16") == "torch"
    deep = Denoiser(DenoiserConfig(hidden=16, layers=trunk.MAX_LAYERS + 1))
    assert trunk.impl_for(deep, "cpu", "fp32") == "torch"
    with dropout.use("torch"):
        assert trunk.impl_for(student, "cpu", "fp32") == "torch"
    with pytest.raises(ValueError, match="trunk implementation"), trunk.use("fast"):  # type: ignore[arg-type]
        pass
