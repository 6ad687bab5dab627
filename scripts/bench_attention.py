"""Benchmark the denoiser's attention path on this CPU (reports, asserts nothing).

Shows (1) the plain softmax over rows of 12 vs 16 elements, the slow path this
torch build has for short rows, and (2) ``nn.TransformerEncoderLayer`` vs our
SDPA-based ``EncoderLayer`` (keys padded to 16 with a mask) on the real
12-step sequence, at the student
(H=16) and baseline (H=256) widths. Usage: python scripts/bench_attention.py
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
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


if __name__ == "__main__":
    main()
