"""Cost-based admission, large requests in pieces, and what they guarantee: the same
answer as in one call, no starvation of small requests, cancellation and deadlines
between pieces, shedding by estimated wait."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import numpy as np
import pytest

from service.batching import plan_pieces
from service.errors import ServiceError
from service.main import build_plane
from service.schemas import PredictRequest, Work
from tests.service.conftest import settings_for
from tests.service.test_rest import SCENE, walker

BIG = [(f"x{i}", walker(i, 0, 1, 0)) for i in range(16)]
SMALL = [(a["id"], a["history"]) for a in SCENE]


def _work(agents: int, samples: int, steps: int) -> Work:
    z = np.zeros((agents, 8, 2), np.float32)
    return Work(
        model="m", version="v", steps=steps, num_samples=samples,
        target_ids=[f"a{i}" for i in range(agents)], ego=z, ego_mask=np.ones((agents, 8), bool),
        nbr=np.zeros((agents, 1, 8, 2), np.float32), nbr_mask=np.zeros((agents, 1, 8), bool),
        seed=None,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("agents", "samples", "steps", "budget"),
    [(64, 20, 2, 200), (3, 256, 128, 300), (1, 20, 4, 10_000), (5, 7, 3, 1), (64, 20, 128, 640)],
)
def test_pieces_cover_every_row_and_step_once_in_order(agents, samples, steps, budget) -> None:
    pieces = plan_pieces(_work(agents, samples, steps), budget)
    covered = np.zeros((agents, steps), int)
    last_stop: dict[int, int] = {}
    for p in pieces:
        covered[p.row : p.stop_row, p.start : p.stop] += 1
        assert last_stop.get(p.row, 0) == p.start  # a row group's steps in order
        last_stop[p.row] = p.stop
        units = (p.stop_row - p.row) * samples * (p.stop - p.start)
        assert units <= max(budget, samples)  # a piece is one step of one row at least
    assert (covered == 1).all()


def _plane(registry: Path, **kw: object):
    plane = build_plane(settings_for(registry, batch_window_ms=0.0, **kw))
    plane.store.load_all(warmup=False)
    return plane


def _predict(plane, agents, **kw) -> np.ndarray:
    async def go() -> np.ndarray:
        res = await plane.predict(PredictRequest(agents=agents, **kw), protocol="rest")
        return res.samples

    return asyncio.run(go())


@pytest.mark.parametrize("steps", [4, 2])
def test_a_request_in_pieces_gives_the_same_seeded_answer(tiny_registry: Path, steps) -> None:
    whole = _plane(tiny_registry, chunk_above_ms=1e9)
    pieced = _plane(tiny_registry, chunk_above_ms=0.0, chunk_ms=0.01)  # many tiny pieces
    calls = []
    real = pieced._compute_piece
    pieced.batcher.compute_piece = lambda w, p: calls.append(p) or real(w, p)
    kw = {"num_samples": 9, "steps": steps, "seed": 5}
    a, b = _predict(whole, BIG, **kw), _predict(pieced, BIG, **kw)
    assert len(calls) > 1 and {p.stop for p in calls} >= {steps}
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)  # the fused sampler: equal bit for bit
    if whole.store.get("ped").summary.sampler == "fused":
        assert np.array_equal(a, b)


def test_the_cost_cap_is_a_422_naming_the_limit(tiny_registry: Path) -> None:
    plane = _plane(tiny_registry, max_request_cost=1000)
    with pytest.raises(ServiceError) as info:
        _predict(plane, BIG, num_samples=20, steps=4)  # 16 x 20 x 4 = 1,280
    assert info.value.code == "invalid_argument" and info.value.field == "num_samples"
    assert "1,280" in info.value.message and "CDDM_MAX_REQUEST_COST" in info.value.message
    assert _predict(plane, BIG, num_samples=20, steps=4, targets=["x0"]).shape[0] == 1


def test_a_small_request_is_not_starved_by_a_large_one(tiny_registry: Path) -> None:
    plane = _plane(tiny_registry, chunk_above_ms=0.0, chunk_ms=0.05)
    order: list[str] = []

    async def go() -> None:
        big = asyncio.create_task(
            plane.predict(PredictRequest(agents=BIG, num_samples=256, steps=4), protocol="rest")
        )
        await asyncio.sleep(0.003)  # the big one is computing its first pieces
        await plane.predict(PredictRequest(agents=SMALL, num_samples=2, steps=2), protocol="rest")
        order.append("small" if not big.done() else "big first")
        await big
        order.append("big")

    asyncio.run(go())
    assert order == ["small", "big"]


def test_a_cancelled_or_disconnected_request_stops_between_pieces(tiny_registry: Path) -> None:
    plane = _plane(tiny_registry, chunk_above_ms=0.0, chunk_ms=0.01)
    computed = []
    real = plane._compute_piece
    plane.batcher.compute_piece = lambda w, p: computed.append(p) or real(w, p)
    gone = threading.Event()

    def alive() -> bool:
        if len(computed) >= 3:
            gone.set()
        return not gone.is_set()

    async def go() -> None:
        req = PredictRequest(agents=BIG, num_samples=64, steps=4)
        with pytest.raises(ServiceError) as info:
            await plane.predict(req, protocol="rest", alive=alive)
        assert info.value.code == "cancelled"

    asyncio.run(go())
    total = len(plan_pieces(_work(16, 64, 4), 1))  # far more than were computed
    assert 3 <= len(computed) <= 4 < total
    assert plane.batcher.queued == 0 and plane.batcher.wait_s == 0.0


def test_admission_sheds_by_estimated_wait(tiny_registry: Path) -> None:
    plane = _plane(tiny_registry, max_queue_wait_s=0.05, chunk_above_ms=1e9)
    plane.batcher.rates["ped"] = 1e-3  # 1 ms per agent-sample-step: 16 x 20 x 4 = 1.28 s
    gate = threading.Event()
    real = plane._compute
    plane.batcher.compute = lambda works: gate.wait(30) and real(works)

    async def go() -> None:
        first = asyncio.create_task(
            plane.predict(PredictRequest(agents=BIG, num_samples=20, steps=4), protocol="rest")
        )
        await asyncio.sleep(0.05)  # taken: computing (held by the gate)
        second = asyncio.create_task(
            plane.predict(PredictRequest(agents=BIG, num_samples=20, steps=4), protocol="rest")
        )
        await asyncio.sleep(0.05)  # queued: 1.28 s of work ahead of anyone else now
        with pytest.raises(ServiceError) as info:
            await plane.predict(PredictRequest(agents=SMALL, steps=2), protocol="rest")
        assert info.value.code == "resource_exhausted" and info.value.retry_after_s >= 1
        with pytest.raises(ServiceError) as info:  # its own deadline is too near
            await plane.predict(
                PredictRequest(agents=BIG, num_samples=20, steps=4, deadline=0.0), protocol="rest"
            )
        with pytest.raises(ServiceError) as info:  # the front ends' check before parsing
            plane.admit()
        assert info.value.code == "resource_exhausted"
        plane.draining = True  # an overloaded server that drains says go elsewhere
        with pytest.raises(ServiceError) as info:
            plane.admit()
        assert info.value.code == "unavailable"
        plane.draining = False
        gate.set()
        await first
        await second

    asyncio.run(go())


def test_the_end_of_the_drain_stops_a_large_request_between_pieces(tiny_registry: Path) -> None:
    plane = _plane(tiny_registry, chunk_above_ms=0.0, chunk_ms=0.01)
    real = plane._compute_piece
    computed = []
    loops = []

    def piece(w, p):
        computed.append(p)
        if len(computed) == 2:  # what serve() does when the drain period ends
            loops[0].call_soon_threadsafe(plane.batcher.fail_all, "server is shutting down")
        return real(w, p)

    plane.batcher.compute_piece = piece

    async def go() -> None:
        loops.append(asyncio.get_running_loop())
        with pytest.raises(ServiceError) as info:
            await plane.predict(
                PredictRequest(agents=BIG, num_samples=64, steps=4), protocol="rest"
            )
        assert info.value.code == "unavailable"

    asyncio.run(go())
    assert len(computed) == 2


def test_a_rest_client_that_disconnects_stops_its_large_request(tiny_registry: Path) -> None:
    import json
    import socket
    import time

    from tests.service.conftest import LiveService

    svc = LiveService(settings_for(tiny_registry, chunk_above_ms=0.0, chunk_ms=0.01))
    try:
        svc.wait_ready()
        plane = svc.running.plane
        computed = []
        real = plane._compute_piece
        plane.batcher.compute_piece = lambda w, p: computed.append(p) or real(w, p)
        body = json.dumps(
            {"agents": [{"id": a, "history": h} for a, h in BIG], "num_samples": 256}
        ).encode()
        with socket.create_connection(("127.0.0.1", svc.running.http_port), timeout=10) as s:
            s.sendall(
                b"POST /v1/predict HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                + f"Content-Length: {len(body)}\r\n\r\n".encode()
                + body
            )
            t0 = time.monotonic()
            while not computed and time.monotonic() - t0 < 10:
                time.sleep(0.005)
        # the client has gone: its request stops at the next piece
        counter = plane.metrics.requests.labels("rest", "ped", "4", "cancelled")
        t0 = time.monotonic()
        while counter._value.get() < 1 and time.monotonic() - t0 < 10:
            time.sleep(0.01)
        assert counter._value.get() == 1
        assert len(computed) < len(plan_pieces(_work(16, 256, 4), 1))
    finally:
        svc.stop()
