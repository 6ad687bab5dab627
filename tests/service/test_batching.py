"""The batcher on its own, with a fake compute: the window is waited only when
requests arrive closer together than it, and merged batches split back."""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from service.batching import Batcher
from service.schemas import Work


def _work(tag: float, agents: int = 1) -> Work:
    ego = np.full((agents, 8, 2), tag, np.float32)
    return Work(
        model="m",
        version="v",
        steps=2,
        num_samples=3,
        target_ids=[f"a{i}" for i in range(agents)],
        ego=ego,
        ego_mask=np.ones((agents, 8), bool),
        nbr=np.zeros((agents, 1, 8, 2), np.float32),
        nbr_mask=np.zeros((agents, 1, 8), bool),
        seed=None,
    )


def _batcher(window_s: float) -> tuple[Batcher, list[int]]:
    sizes: list[int] = []

    def compute(works: list[Work]) -> list[np.ndarray]:
        sizes.append(len(works))
        return [np.full((w.agents, 3, 12, 2), w.ego[0, 0, 0]) for w in works]

    return Batcher(
        compute, ThreadPoolExecutor(1), window_s=window_s, max_agents=64, queue_bound=100
    ), sizes


def test_a_lone_request_does_not_wait_for_the_window() -> None:
    batcher, sizes = _batcher(window_s=0.5)

    async def run() -> float:
        t0 = time.monotonic()
        await batcher.submit(_work(1.0))
        return time.monotonic() - t0

    assert asyncio.run(run()) < 0.25  # far below the 0.5 s window
    assert sizes == [1]


def test_close_arrivals_are_merged_and_split_back() -> None:
    batcher, sizes = _batcher(window_s=0.05)

    async def run() -> list[np.ndarray]:
        first = await batcher.submit(_work(0.0))  # a lone request first: dispatched at once
        assert first.shape == (1, 3, 12, 2)
        return await asyncio.gather(*(batcher.submit(_work(float(i), agents=i)) for i in (1, 2, 3)))

    outs = asyncio.run(run())
    assert sizes == [1, 3]  # the three close arrivals went in one sampler call
    for i, out in zip((1, 2, 3), outs, strict=True):
        assert out.shape == (i, 3, 12, 2) and np.all(out == i)  # each caller its own agents


def test_at_a_high_rate_the_window_gathers_later_arrivals() -> None:
    batcher, sizes = _batcher(window_s=0.2)

    async def later(delay: float, tag: float) -> np.ndarray:
        await asyncio.sleep(delay)
        return await batcher.submit(_work(tag))

    async def run() -> float:
        await batcher.submit(_work(0.0))
        t0 = time.monotonic()
        # 5 ms after the first: within the window, so this batch waits for company,
        # and a request 50 ms later still joins it.
        await asyncio.gather(later(0.005, 1.0), later(0.05, 2.0))
        return time.monotonic() - t0

    elapsed = asyncio.run(run())
    assert sizes == [1, 2]
    assert elapsed >= 0.2


def test_noise_seeded_from_its_seed_alone_unseeded_from_the_stream() -> None:
    from types import SimpleNamespace

    import torch

    from service.dataplane import DataPlane

    plane = SimpleNamespace(_stream=torch.Generator().manual_seed(1))
    a, b = _work(0.0, agents=2), _work(1.0, agents=3)
    merged = DataPlane._noise(plane, [a, b], 12)  # type: ignore[arg-type]
    assert merged.shape == (5, 3, 12, 2)
    assert not torch.equal(merged[0], merged[1])  # every agent its own draw
    again = DataPlane._noise(plane, [a, b], 12)  # type: ignore[arg-type]
    assert not torch.equal(merged, again)  # the stream moves on
    a.seed = 7
    seeded = DataPlane._noise(plane, [a], 12)  # type: ignore[arg-type]
    want = torch.randn((2, 3, 12, 2), generator=torch.Generator().manual_seed(7))
    assert torch.equal(seeded, want)
    mixed = DataPlane._noise(plane, [a, b], 12)  # type: ignore[arg-type]
    assert torch.equal(mixed[:2], want) and mixed.shape == (5, 3, 12, 2)


def _threads_batcher(inline_s: float, compute_s: float = 0.0):
    """A batcher whose compute records the thread it ran on."""
    threads: list[str] = []

    def compute(works: list[Work]) -> list[np.ndarray]:
        import threading

        threads.append(threading.current_thread().name)
        time.sleep(compute_s)
        return [np.full((w.agents, 3, 12, 2), w.ego[0, 0, 0]) for w in works]

    batcher = Batcher(
        compute,
        ThreadPoolExecutor(1, thread_name_prefix="compute"),
        window_s=0.0,
        max_agents=64,
        queue_bound=100,
        inline_s=inline_s,
    )
    return batcher, threads


def test_a_lone_small_request_on_an_idle_server_is_computed_on_the_loop() -> None:
    import threading

    batcher, threads = _threads_batcher(inline_s=1.0)
    batcher.rates["m"] = 1e-6  # 6 units: 6 us estimated, far below the 1 s bound
    out = asyncio.run(batcher.submit(_work(4.0)))
    assert np.all(out == 4.0)
    assert threads == [threading.main_thread().name] and batcher.inlined == 1


def test_inline_not_while_the_compute_thread_is_busy_or_for_large_or_refused_batches() -> None:
    batcher, threads = _threads_batcher(inline_s=1e-3, compute_s=0.05)
    batcher.rates["m"] = 1e-6

    async def run() -> None:
        # a long request first (its estimate 2 ms > 1 ms: to the executor), then a small
        # one of another lane while it computes: the compute thread is busy, so the small
        # one waits for it rather than run beside it on the loop
        big = asyncio.create_task(batcher.submit(_work(1.0, agents=400)))
        await asyncio.sleep(0.01)
        work = _work(2.0)
        work.steps = 4
        small = await batcher.submit(work)
        assert np.all(small == 2.0)
        await big

    asyncio.run(run())
    assert threads == ["compute_0", "compute_0"] and batcher.inlined == 0
    refused, threads = _threads_batcher(inline_s=1.0)
    refused.rates["m"] = 1e-6
    refused.can_inline = lambda works: False  # e.g. the PyTorch sampler
    asyncio.run(refused.submit(_work(3.0)))
    assert threads == ["compute_0"] and refused.inlined == 0
