"""Load shedding, deadlines before compute, readiness and SIGTERM draining."""

from __future__ import annotations

import asyncio
import signal
import threading
import time
from pathlib import Path

import httpx

from service.main import build_plane
from service.rest import asgi_app
from tests.service.conftest import settings_for, start_process
from tests.service.test_rest import SCENE, walker


def _slow_plane(registry: Path, delay: float, **kw: object):
    plane = build_plane(settings_for(registry, **kw))
    plane.store.load_all(warmup=False)
    real = plane._compute

    def slow(works):
        time.sleep(delay)
        return real(works)

    plane.batcher.compute = slow
    return plane


def test_queue_full_sheds_with_429_and_retry_after(tiny_registry: Path) -> None:
    plane = _slow_plane(tiny_registry, 0.3, queue_bound=1, batch_window_ms=0.0)
    app = asgi_app(plane, max_body_bytes=1 << 20)

    async def go() -> list[httpx.Response]:
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://t", timeout=30
        ) as c:
            first = asyncio.create_task(c.post("/v1/predict", json={"agents": SCENE}))
            await asyncio.sleep(0.05)  # first is computing; the queue is empty again
            second = asyncio.create_task(c.post("/v1/predict", json={"agents": SCENE}))
            await asyncio.sleep(0.05)  # second waits in the queue (bound 1)
            third = await c.post("/v1/predict", json={"agents": SCENE})
            return [await first, await second, third]

    first, second, third = asyncio.run(go())
    assert first.status_code == 200 and second.status_code == 200
    assert third.status_code == 429 and third.headers["Retry-After"] == "1"
    assert third.json()["error"]["code"] == "resource_exhausted"
    assert any(
        s.labels.get("code") == "resource_exhausted" and s.value == 1
        for m in plane.metrics.registry.collect()
        for s in m.samples
        if s.name == "cddm_requests_total"
    )


def test_deadline_passing_in_the_queue_gives_504(tiny_registry: Path) -> None:
    plane = _slow_plane(tiny_registry, 0.3, batch_window_ms=0.0)
    app = asgi_app(plane, max_body_bytes=1 << 20)

    async def go() -> tuple[int, int]:
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://t", timeout=30
        ) as c:
            slow = asyncio.create_task(c.post("/v1/predict", json={"agents": SCENE}))
            await asyncio.sleep(0.05)
            late = await c.post(
                "/v1/predict", json={"agents": SCENE}, headers={"X-Request-Timeout-Ms": "50"}
            )
            return (await slow).status_code, late.status_code

    assert asyncio.run(go()) == (200, 504)


def test_sigterm_drains_and_exits(tiny_registry: Path) -> None:
    env = {
        "CDDM_REGISTRY": str(tiny_registry),
        "CDDM_DEFAULT_MODEL": "ped",
        "CDDM_DRAIN_SECONDS": "15",  # ample on a loaded CI machine; the test ends sooner
        # a 1.5 s batching window keeps a request in flight while SIGTERM lands (it
        # follows another within the window, so the batcher waits for companions)
        "CDDM_BATCH_WINDOW_MS": "1500",
        "CDDM_MAX_BATCH_AGENTS": "256",  # room for the 64-agent request's companions
        "CDDM_CHUNK_ABOVE_MS": "1e9",  # whole requests: the window (not pieces) holds it
        "CDDM_TORCH_THREADS": "1",
    }
    proc, url = start_process(env)
    try:
        big = {
            "agents": [{"id": f"x{i}", "history": walker(i, 0, 1, 0)} for i in range(64)],
            "num_samples": 256,
        }
        result: dict[str, object] = {}

        def call() -> None:
            r = httpx.post(f"{url}/v1/predict", json=big, timeout=30)
            result["status"], result["body"] = r.status_code, r.text[:300]

        th = threading.Thread(target=call)
        assert httpx.post(f"{url}/v1/predict", json=big, timeout=30).is_success  # same lane
        th.start()
        time.sleep(0.5)  # the request is queued in the batching window
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        late = httpx.post(f"{url}/v1/predict", json={"agents": SCENE}, timeout=10)
        assert late.status_code == 503  # new requests are refused while draining
        assert httpx.get(f"{url}/readyz", timeout=5).status_code == 503
        th.join(30)
        assert result.get("status") == 200, result  # the in-flight request finished
        assert proc.wait(timeout=20) == 0  # and the process exited within the grace period
    finally:
        if proc.poll() is None:
            proc.kill()
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert "draining" in out and "stopped" in out


def test_sigterm_during_a_long_request_exits_within_the_drain(tmp_path: Path) -> None:
    """A 21 s request (the shipped 128-step student, 64 agents x 256 samples) computing
    at SIGTERM: it is stopped between its pieces when the 1 s drain ends, its client
    gets a 503 in the envelope (not a plain-text 500), and the process exits within
    drain + 1 s."""
    env = {"CDDM_DRAIN_SECONDS": "1", "CDDM_MAX_REQUEST_COST": str(64 * 256 * 128)}
    proc, url = start_process(env)
    try:
        big = {
            "agents": [{"id": f"x{i}", "history": walker(i, 0, 1, 0)} for i in range(64)],
            "num_samples": 256,
            "steps": 128,
        }
        result: dict[str, object] = {}

        def call() -> None:
            r = httpx.post(f"{url}/v1/predict", json=big, timeout=60)
            result["status"], result["body"] = r.status_code, r.json()

        th = threading.Thread(target=call)
        th.start()
        time.sleep(1.0)  # computing its first pieces
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        exit_s = time.monotonic() - t_term
        th.join(10)
        assert result.get("status") == 503, result
        assert result["body"]["error"]["code"] == "unavailable"  # type: ignore[index]
        assert exit_s < 1.0 + 1.0 + 0.5, exit_s  # drain + 1 s (+ scheduling slack)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_sigterm_under_load_loses_no_accepted_request(tiny_registry: Path) -> None:
    """Four clients in a loop through SIGTERM, each stopping at its first 503: every
    request is answered 200 or refused 503 in the envelope (draining); none is accepted
    and then dropped (a reset or an empty reply), and exit is within drain + 1 s."""
    env = {"CDDM_REGISTRY": str(tiny_registry), "CDDM_DEFAULT_MODEL": "ped",
           "CDDM_DRAIN_SECONDS": "2"}  # fmt: skip
    proc, url = start_process(env)
    outcomes: list[str] = []
    stop = threading.Event()

    def client() -> None:
        body = {"agents": SCENE, "num_samples": 8}
        while not stop.is_set():
            try:
                r = httpx.post(f"{url}/v1/predict", json=body, timeout=10)
            except httpx.ConnectError:
                outcomes.append("refused connection")
                time.sleep(0.01)
                continue
            except httpx.TransportError as exc:  # sent, then no answer: lost
                outcomes.append(f"lost: {type(exc).__name__}")
                continue
            outcomes.append(str(r.status_code))
            if r.status_code == 503:  # draining: this client stops (as a client would)
                assert r.json()["error"]["code"] == "unavailable"
                return

    threads = [threading.Thread(target=client) for _ in range(4)]
    try:
        for t in threads:
            t.start()
        # under load: SIGTERM once the clients have had answers (not after a fixed time:
        # on a busy machine a second held as few as 6)
        t0 = time.monotonic()
        while outcomes.count("200") <= 10 and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        exit_s = time.monotonic() - t_term
        time.sleep(0.2)
    finally:
        stop.set()
        for t in threads:
            t.join(15)
        if proc.poll() is None:
            proc.kill()
    assert outcomes.count("200") > 10
    assert set(outcomes) <= {"200", "503", "refused connection"}, sorted(set(outcomes))
    assert exit_s < 2.0 + 1.0 + 0.5, exit_s
