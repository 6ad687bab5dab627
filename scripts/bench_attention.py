"""Benchmark the denoiser's attention path on this CPU (reports, asserts nothing).

Shows (1) the plain softmax over rows of 12 vs 16 elements, the slow path this
torch build has for short rows, (2) ``nn.TransformerEncoderLayer`` vs our
SDPA-based ``EncoderLayer`` on the real 12-step sequence, at the student
(H=16) and baseline (H=256) widths, and (3) attention over keys padded to 16 with a
mask against the keys as they are, by head width and sequence (6: nuScenes, 12:
ETH-UCY), in sampling and in a training step's forward and backward: what
``cddm.model.layers.PAD_MAX_HEAD_DIM`` is set from. The variants run interleaved,
median of the repetitions. Usage: python scripts/bench_attention.py
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from cddm.model.layers import EncoderLayer


def bench(fn: Callable[[], object], reps: int) -> float:
    """Mean milliseconds per call after a short warm-up."""
    with torch.no_grad():
        for _ in range(3):
            fn()
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
    return (time.perf_counter() - t0) / reps * 1e3


def main() -> None:
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}\n")
    print("| softmax rows | 12 columns ms | 16 columns ms |")
    print("|---|---|---|")
    for rows in (20 * 4 * 12, 1280 * 4 * 12):
        a12, a16 = torch.randn(rows, 12), torch.randn(rows, 16)
        t12 = bench(lambda a=a12: a.softmax(-1), 50)
        t16 = bench(lambda a=a16: a.softmax(-1), 50)
        print(f"| {rows} | {t12:.3f} | {t16:.3f} |")
    print("\n| H | rows | nn.TransformerEncoderLayer ms | EncoderLayer (SDPA, 16 keys) ms |")
    print("|---|---|---|---|")
    for hidden, rows, reps in [(16, 20, 200), (16, 1280, 20), (256, 20, 20)]:
        d = 2 * hidden
        ref = nn.TransformerEncoderLayer(d, 4, d, dropout=0.0, batch_first=True).eval()
        ours = EncoderLayer(d, 4, d, 0.0).eval()
        x = torch.randn(rows, 12, d)
        t_ref = bench(lambda m=ref, x=x: m(x), reps)
        t_ours = bench(lambda m=ours, x=x: m(x), reps)
        print(f"| {hidden} | {rows} | {t_ref:.3f} | {t_ours:.3f} |")
    print(
        "\n| head dim | P | sequences | pass | keys padded to 16 ms | keys as they are ms | ratio |"
    )
    print("|---|---|---|---|---|---|---|")
    for dh, p, b, train in [
        (8, 6, 1280, False),
        (8, 12, 1280, False),
        (128, 6, 1280, False),
        (128, 12, 1280, False),
        (128, 6, 256, True),
        (128, 12, 256, True),
    ]:
        padded, plain = padded_vs_plain(dh, p, b, train)
        what = "train fwd+bwd" if train else "sampling"
        print(f"| {dh} | {p} | {b} | {what} | {padded:.2f} | {plain:.2f} | {padded / plain:.2f}x |")
    print("\n| H=256 denoiser sampling step | P | keys padded to 16 ms | as they are ms | ratio |")
    print("|---|---|---|---|---|")
    for horizon in (6, 12):
        padded, plain = denoiser_step(horizon)
        ratio = padded / plain
        print(
            f"| 64 windows x 20 samples | {horizon} | {padded:.0f} | {plain:.0f} | {ratio:.2f}x |"
        )


def denoiser_step(horizon: int, reps: int = 4) -> tuple[float, float]:
    """Median milliseconds of one H=256 denoiser call (64 windows x 20 samples) with the
    keys padded for every head width and with the adopted rule, interleaved."""
    from cddm.model import layers
    from cddm.model.denoiser import Denoiser, DenoiserConfig

    den = Denoiser(DenoiserConfig(hidden=256, horizon=horizon)).eval()
    y, t, f = torch.randn(64, 20, horizon, 2), torch.full((64,), 0.5), torch.randn(64, 256)
    adopted = layers.PAD_MAX_HEAD_DIM
    times: dict[int, list[float]] = {1 << 30: [], adopted: []}
    try:
        with torch.no_grad():
            den(y, t, f)
            for _ in range(reps):
                for limit, out in times.items():
                    layers.PAD_MAX_HEAD_DIM = limit
                    t0 = time.perf_counter()
                    den(y, t, f)
                    out.append((time.perf_counter() - t0) * 1e3)
    finally:
        layers.PAD_MAX_HEAD_DIM = adopted
    return statistics.median(times[1 << 30]), statistics.median(times[adopted])


def padded_vs_plain(dh: int, p: int, b: int, train: bool, reps: int = 9) -> tuple[float, float]:
    """Median milliseconds of 4-head attention over [b, 4, p, dh] with keys padded to 16
    (masked) and as they are, interleaved."""
    q, k, v = (torch.randn(b, 4, p, dh, requires_grad=train) for _ in range(3))
    mask = torch.arange(16)[None, :] < p

    def padded() -> torch.Tensor:
        kk, vv = F.pad(k, (0, 0, 0, 16 - p)), F.pad(v, (0, 0, 0, 16 - p))
        return F.scaled_dot_product_attention(q, kk, vv, attn_mask=mask)

    def plain() -> torch.Tensor:
        return F.scaled_dot_product_attention(q, k, v)

    times: dict[str, list[float]] = {"padded": [], "plain": []}
    for _ in range(reps):
        for name, fn in (("padded", padded), ("plain", plain)):
            t0 = time.perf_counter()
            if train:
                fn().sum().backward()
            else:
                with torch.no_grad():
                    fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times["padded"]), statistics.median(times["plain"])


if __name__ == "__main__":
    main()
