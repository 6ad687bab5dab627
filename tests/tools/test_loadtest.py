"""The open-loop load generator: schedules, scenes, outcome classification and
measurement against the real service (and a deliberately slow one)."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import time
from collections.abc import Iterator
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry, generate_latest

from service.metrics import Metrics
from tests.service.conftest import LiveService, settings_for
from tools import loadtest as lt

SERVER_DELAY_S = 0.1  # per batch, on the slow server (one request per batch)


def rest(svc: LiveService, **kw: Any) -> lt.RestTransport:
    return lt.RestTransport(f"http://127.0.0.1:{svc.running.http_port}", **kw)


def grpc_t(svc: LiveService, **kw: Any) -> lt.GrpcTransport:
    return lt.GrpcTransport(f"127.0.0.1:{svc.running.grpc_port}", **kw)


def metrics_url(svc: LiveService) -> str:
    return f"http://127.0.0.1:{svc.running.http_port}"


def step(make: Any, svc: LiveService, rate: float, duration: float, **kw: Any) -> lt.StepReport:
    """run_step on a fresh transport from ``make(svc)``, closed afterwards."""
    transport_kw = {k: kw.pop(k) for k in ("timeout_s",) if k in kw}

    async def go() -> lt.StepReport:
        t = make(svc, **transport_kw)
        try:
            return await lt.run_step(
                t, rate, duration, metrics_url=metrics_url(svc), **transport_kw, **kw
            )
        finally:
            await t.aclose()

    return asyncio.run(go())


def check_consistent(r: lt.StepReport) -> None:
    assert r.ok + sum(r.errors.values()) == r.scheduled
    assert r.sent == r.scheduled
    assert r.shed == sum(v for k, v in r.errors.items() if k in lt.SHED_CODES)
    assert 0 <= r.late_sends <= r.sent and r.late_max_ms >= 0
    json.dumps(asdict(r))  # JSON-serialisable as it is


# ---------------------------------------------------------------------------
# schedule


def test_fixed_schedule_is_exactly_spaced() -> None:
    offs = lt.schedule(20.0, 3.0, poisson=False, rng=np.random.default_rng(0))
    assert len(offs) == 60
    assert offs == pytest.approx([i * 0.05 for i in range(60)], abs=1e-12)
    assert lt.schedule(2.5, 3.0, poisson=False, rng=np.random.default_rng(0)) == pytest.approx(
        [0.0, 0.4, 0.8, 1.2, 1.6, 2.0, 2.4]
    )


def test_poisson_schedule_mean_rate_and_burstiness() -> None:
    rng = np.random.default_rng(1)
    rate, duration = 50.0, 4.0
    gaps: list[float] = []
    for _ in range(200):
        offs = lt.schedule(rate, duration, poisson=True, rng=rng)
        assert len(offs) == 200 and offs == sorted(offs)
        assert offs[0] >= 0.0 and offs[-1] < duration
        gaps.extend(np.diff(offs))
    g = np.array(gaps)
    # Uniform order statistics: mean gap duration/(n+1), i.e. the nominal rate within 1 %.
    assert 1.0 / g.mean() == pytest.approx(rate * 201 / 200, rel=0.02)
    # Exponential-like gaps: CV near 1 and P(gap > mean) near 1/e (fixed spacing: 0 and 0).
    assert g.std() / g.mean() == pytest.approx(1.0, abs=0.05)
    assert (g > g.mean()).mean() == pytest.approx(math.exp(-1), abs=0.02)
    # Different seeds, different schedules; same seed, same schedule.
    a = lt.schedule(rate, duration, poisson=True, rng=np.random.default_rng(5))
    assert a == lt.schedule(rate, duration, poisson=True, rng=np.random.default_rng(5))
    assert a != lt.schedule(rate, duration, poisson=True, rng=np.random.default_rng(6))


@pytest.mark.parametrize("poisson", [False, True])
@pytest.mark.parametrize(("rate", "duration"), [(1.0, 1.0), (3.3, 2.0), (0.4, 2.0), (1000, 0.5)])
def test_schedule_bounded_by_count_and_window(poisson: bool, rate: float, duration: float) -> None:
    offs = lt.schedule(rate, duration, poisson=poisson, rng=np.random.default_rng(2))
    assert len(offs) == math.floor(rate * duration + 1e-9) <= rate * duration + 1e-9
    assert all(0.0 <= t < duration for t in offs)


@pytest.mark.parametrize(("rate", "duration"), [(0, 1), (-1, 1), (1, 0), (math.inf, 1)])
def test_schedule_rejects_bad_arguments(rate: float, duration: float) -> None:
    with pytest.raises(ValueError):
        lt.schedule(rate, duration, poisson=False, rng=np.random.default_rng(0))


def test_geometric_rates() -> None:
    assert lt.geometric_rates(5, 2, 4) == [5, 10, 20, 40]
    with pytest.raises(ValueError):
        lt.geometric_rates(5, 1.0, 3)


# ---------------------------------------------------------------------------
# scenes


def test_scene_is_a_plausible_crowd() -> None:
    rng = np.random.default_rng(3)
    for agents in (1, 6, 32):
        scene = lt.make_scene(rng, agents, dt=0.4, history=8)
        assert [a["id"] for a in scene] == [f"a{i}" for i in range(agents)]
        h = np.array([a["history"] for a in scene])
        assert h.shape == (agents, 8, 2) and np.isfinite(h).all()
        v = np.diff(h, axis=1) / 0.4
        speed = np.linalg.norm(v, axis=-1)
        assert speed.min() >= 0.5 - 0.01 and speed.max() <= 1.8 + 0.01
        heading = np.arctan2(v[..., 1], v[..., 0])
        turn = np.angle(np.exp(1j * np.diff(heading, axis=1)))
        assert np.abs(turn).max() < 0.3  # rad per step: smooth walks
        now = h[:, -1]
        if agents > 1:
            dist = np.linalg.norm(now[:, None] - now[None], axis=-1)
            assert dist.max() <= 2 * (1.0 + 0.8 * math.sqrt(agents)) + 1e-6  # neighbours
            assert dist[np.triu_indices(agents, 1)].min() >= 0.5 - 0.01  # personal space
    a = lt.make_scene(np.random.default_rng(9), 4, history=3)
    assert a == lt.make_scene(np.random.default_rng(9), 4, history=3)
    assert len(a[0]["history"]) == 3


def test_request_targets_the_first_agents() -> None:
    scene = lt.make_scene(np.random.default_rng(0), 5)
    spec = lt.RequestSpec(agents=5, targets=2, num_samples=7, steps=4, model="ped")
    body = lt.make_request(scene, spec)
    assert body == {
        "agents": scene,
        "targets": ["a0", "a1"],
        "num_samples": 7,
        "steps": 4,
        "model": "ped",
        "dt": 0.4,  # the scenes' spacing, stated: a model of another rate refuses them
    }
    assert "steps" not in lt.make_request(scene, replace(spec, steps=None, model=None))
    assert lt.make_request(scene, replace(spec, dt=0.5))["dt"] == 0.5
    with pytest.raises(ValueError):
        lt.RequestSpec(agents=2, targets=3)


# ---------------------------------------------------------------------------
# server metrics and knee rules (no server)


def test_server_figures_are_deltas_of_the_scrape() -> None:
    m = Metrics(CollectorRegistry())
    m.requests.labels("rest", "ped", "2", "ok").inc(3)
    m.requests.labels("grpc", "ped", "2", "ok").inc(5)
    m.queue_duration.labels("ped", "2").observe(1.0)
    before = lt.parse_metrics(generate_latest(m.registry).decode())
    m.requests.labels("rest", "ped", "2", "ok").inc(4)
    m.requests.labels("rest", "unknown", "default", "not_found").inc(1)
    m.requests.labels("grpc", "ped", "2", "ok").inc(100)
    m.request_duration.labels("rest", "ped", "2").observe(0.02)
    m.request_duration.labels("rest", "ped", "2").observe(0.04)
    m.queue_duration.labels("ped", "2").observe(0.002)
    m.queue_duration.labels("ped", "4").observe(0.004)
    m.inference_duration.labels("ped", "2").observe(0.01)
    m.batch_agents.labels("ped", "2").observe(3)
    m.batch_agents.labels("ped", "4").observe(5)
    after = lt.parse_metrics(generate_latest(m.registry).decode())
    f = lt.server_figures(before, after, "rest")
    assert (f.requests, f.ok, f.batches) == (5, 4, 2)
    assert f.mean_request_ms == pytest.approx(30.0)
    assert f.mean_queue_ms == pytest.approx(3.0)
    assert f.mean_inference_ms == pytest.approx(10.0)
    assert f.mean_batch_agents == pytest.approx(4.0)
    assert lt.server_figures(after, after, "grpc").mean_queue_ms is None


def _report(**kw: Any) -> lt.StepReport:
    base: dict[str, Any] = dict(
        protocol="rest",
        rate_per_s=10.0,
        duration_s=2.0,
        poisson=False,
        targets=1,
        scheduled=20,
        sent=20,
        ok=20,
        offered_per_s=10.0,
        achieved_per_s=10.0,
        agent_predictions_per_s=10.0,
        wall_s=2.0,
        p50_ms=5.0,
        p90_ms=6.0,
        p99_ms=8.0,
        p999_ms=9.0,
        max_ms=9.0,
        mean_ms=5.0,
        errors={},
        shed=0,
        failed_fraction=0.0,
        late_threshold_ms=10.0,
        late_sends=0,
        late_max_ms=0.0,
        last_send_s=1.9,
    )
    base.update(kw)
    return lt.StepReport(**base)


def test_knee_rules() -> None:
    assert lt.knee_reasons(_report(), 50.0) == []
    assert "achieved" in lt.knee_reasons(_report(achieved_per_s=8.9), 50.0)[0]
    assert lt.knee_reasons(_report(achieved_per_s=9.0), 50.0) == []
    assert "p99" in lt.knee_reasons(_report(p99_ms=51.0), 50.0)[0]
    assert lt.knee_reasons(_report(p99_ms=51.0), None) == []
    shed = _report(ok=19, errors={"429": 1}, shed=1, failed_fraction=0.05)
    assert "errors+shed" in lt.knee_reasons(shed, 50.0)[0]
    assert lt.knee_reasons(_report(failed_fraction=0.01), 50.0) == []
    table = lt.markdown_table(lt.SweepResult(steps=[_report()], p99_bound_ms=50.0))
    assert table.splitlines()[0].count("|") == table.splitlines()[2].count("|")
    assert "No knee" in table


# ---------------------------------------------------------------------------
# against the real service


def test_rest_step_counts_latency_and_server_figures(live: LiveService) -> None:
    r = step(rest, live, 10.0, 2.0)
    check_consistent(r)
    assert r.protocol == "rest" and r.scheduled == 20 and r.ok == 20 and r.errors == {}
    assert r.offered_per_s == pytest.approx(10.0)
    assert 0.8 * 10.0 <= r.achieved_per_s <= 10.0 and r.agent_predictions_per_s == r.achieved_per_s
    assert r.p50_ms is not None and r.max_ms is not None and r.p50_ms > 0
    assert r.p50_ms <= r.p90_ms <= r.p99_ms <= r.p999_ms <= r.max_ms  # type: ignore[operator]
    s = r.server
    assert s is not None and r.server_error is None
    assert s.requests == s.ok == r.ok
    assert s.mean_request_ms is not None and 0 < s.mean_request_ms <= r.max_ms
    assert s.mean_queue_ms is not None and s.mean_inference_ms is not None and s.batches >= 1
    assert s.mean_batch_agents is not None and s.mean_batch_agents >= 1


def test_grpc_step_counts_latency_and_server_figures(live: LiveService) -> None:
    spec = lt.RequestSpec(agents=4, targets=2, num_samples=5, steps=4)
    r = step(grpc_t, live, 10.0, 2.0, spec=spec, poisson=True, seed=4)
    check_consistent(r)
    assert r.protocol == "grpc" and r.scheduled == 20 and r.ok == 20
    assert r.agent_predictions_per_s == pytest.approx(2 * r.achieved_per_s)
    assert r.p50_ms is not None and r.p50_ms > 0
    s = r.server
    assert s is not None and s.requests == s.ok == r.ok  # gRPC requests only
    assert s.mean_batch_agents is not None and s.mean_batch_agents >= 2


def test_rejected_requests_are_classified(live: LiveService) -> None:
    bad = lt.RequestSpec(steps=3)  # the registry serves steps 4 and 2
    r = step(rest, live, 10.0, 1.0, spec=bad)
    check_consistent(r)
    assert r.ok == 0 and r.errors == {"422": 10} and r.shed == 0 and r.failed_fraction == 1.0
    assert r.p50_ms is None and r.achieved_per_s == 0
    assert r.server is not None and (r.server.requests, r.server.ok) == (10, 0)
    g = step(grpc_t, live, 10.0, 1.0, spec=replace(bad, model="cars"))
    check_consistent(g)
    assert g.errors == {"NOT_FOUND": 10}
    g = step(grpc_t, live, 10.0, 1.0, spec=bad)
    assert g.errors == {"INVALID_ARGUMENT": 10} and g.server is not None
    assert g.server.requests == 10


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_unreachable_server_is_a_transport_error() -> None:
    async def go() -> lt.StepReport:
        t = lt.RestTransport(f"http://127.0.0.1:{_closed_port()}", timeout_s=2.0)
        try:
            return await lt.run_step(t, 20.0, 0.5, metrics_url=t.base_url, timeout_s=2.0)
        finally:
            await t.aclose()

    r = asyncio.run(go())
    check_consistent(r)
    assert r.errors == {"transport_error": 10} and r.server is None
    assert r.server_error is not None and "before" in r.server_error


def test_only_http_urls_are_accepted() -> None:
    with pytest.raises(ValueError):
        lt.RestTransport("ftp://127.0.0.1:21")


# ---------------------------------------------------------------------------
# against a deliberately slow server


@pytest.fixture(scope="module")
def slow(tiny_registry: Path) -> Iterator[LiveService]:
    """Every batch sleeps SERVER_DELAY_S and holds one request: capacity 10 req/s (whole
    requests, no shedding by estimated wait: the queue bound alone, as these tests set)."""
    svc = LiveService(
        settings_for(
            tiny_registry,
            batch_window_ms=0.0,
            max_batch_agents=1,
            chunk_above_ms=1e9,
            max_queue_wait_s=1e9,
        )
    )
    svc.wait_ready()
    batcher = svc.running.plane.batcher
    real = batcher.compute

    def compute(works: list[Any]) -> Any:
        time.sleep(SERVER_DELAY_S)
        return real(works)

    batcher.compute = compute
    yield svc
    svc.stop()


def test_slow_server_does_not_lower_the_offered_rate(slow: LiveService) -> None:
    rate, duration = 20.0, 1.5  # twice the server's capacity
    r = step(rest, slow, rate, duration)
    check_consistent(r)
    assert r.sent == r.scheduled == 30 and r.ok == 30
    assert r.last_send_s < duration + 0.25  # all sent on schedule, not after the responses
    assert r.offered_per_s == pytest.approx(20.0)
    # Latency from the intended send includes the queue: 30 x 0.1 s of work, the last
    # request intended at 1.45 s is answered at >= 3.0 s. A closed-loop client would
    # have seen about 0.1 s for every request.
    assert r.p50_ms is not None and r.p50_ms >= 1000 * SERVER_DELAY_S
    assert r.p99_ms is not None and r.p99_ms >= 1000 * SERVER_DELAY_S
    assert r.max_ms is not None and r.max_ms >= 1000 * (30 * SERVER_DELAY_S - 1.45) - 50
    assert r.achieved_per_s < 0.9 * r.offered_per_s
    assert r.server is not None and r.server.mean_queue_ms is not None
    assert r.server.mean_queue_ms > 100  # the server saw the queue too


def test_sweep_stops_at_the_knee(slow: LiveService) -> None:
    async def go() -> lt.SweepResult:
        t = rest(slow)
        try:
            return await lt.sweep(
                t,
                [20.0, 2.0, 40.0],  # sorted; 40/s is never run
                duration_s=1.0,
                metrics_url=metrics_url(slow),
                pause_s=0.1,
                warmup=1,
            )
        finally:
            await t.aclose()

    res = asyncio.run(go())
    assert [s.rate_per_s for s in res.steps] == [2.0, 20.0]
    assert res.knee_index == 1 and res.max_sustained_per_s == 2.0
    assert any("achieved" in why for why in res.stop_reasons)
    first = res.steps[0]
    assert first.p50_ms is not None and res.p99_bound_ms == pytest.approx(10 * first.p50_ms)
    out = json.loads(lt.to_json(res, {"rates": [2, 20, 40]}))
    assert out["knee_index"] == 1 and len(out["steps"]) == 2 and out["config"]["rates"]
    assert "Knee at 20.0/s" in lt.markdown_table(res)


@pytest.mark.parametrize("make", [rest, grpc_t], ids=["rest", "grpc"])
def test_shed_and_client_timeouts_are_reported(slow: LiveService, make: Any) -> None:
    batcher = slow.running.plane.batcher
    bound = batcher.queue_bound
    batcher.queue_bound = 2
    try:
        r = step(make, slow, 20.0, 0.5)
    finally:
        batcher.queue_bound = bound
    check_consistent(r)
    code = "429" if make is rest else "RESOURCE_EXHAUSTED"
    assert r.shed == r.errors[code] > 0 and r.ok >= 1 and set(r.errors) == {code}
    assert r.server is not None and r.server.requests == 10 and r.server.ok == r.ok
    time.sleep(0.2)  # let the server finish what it accepted
    t = step(make, slow, 10.0, 0.3, timeout_s=0.03)
    check_consistent(t)
    assert t.errors == {"timeout": 3} and t.ok == 0
    time.sleep(0.3)


def test_request_deadline_gives_server_side_timeouts(slow: LiveService) -> None:
    for make, code in ((rest, "504"), (grpc_t, "DEADLINE_EXCEEDED")):

        async def go(make: Any = make) -> lt.StepReport:
            t = make(slow, request_timeout_ms=50.0)
            try:
                return await lt.run_step(t, 20.0, 0.5, metrics_url=metrics_url(slow))
            finally:
                await t.aclose()

        r = asyncio.run(go())
        check_consistent(r)
        assert r.errors.get(code, 0) >= 5 and set(r.errors) == {code}
        time.sleep(0.3)


# ---------------------------------------------------------------------------
# CLI


def test_main_runs_a_sweep_and_writes_json(
    live: LiveService, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "load.json"
    rc = lt.main(
        [
            "--url",
            metrics_url(live),
            "--rates",
            "5,10",
            "--duration",
            "1",
            "--agents",
            "3",
            "--targets",
            "2",
            "--num-samples",
            "4",
            "--max-p99-ms",
            "5000",
            "--warmup",
            "1",
            "--pause",
            "0.1",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    data = json.loads(out.read_text())
    assert [s["scheduled"] for s in data["steps"]] == [5, 10]
    assert all(s["ok"] == s["scheduled"] and s["server"]["ok"] == s["ok"] for s in data["steps"])
    assert data["config"]["protocol"] == "rest" and data["config"]["spec"]["targets"] == 2
    table = capsys.readouterr().out
    assert table.startswith("| proto |") and "No knee" in table


def test_main_grpc(live: LiveService, capsys: pytest.CaptureFixture[str]) -> None:
    rc = lt.main(
        [
            "--grpc",
            f"127.0.0.1:{live.running.grpc_port}",
            "--url",
            metrics_url(live),
            "--protocol",
            "grpc",
            "--rate",
            "10",
            "--duration",
            "0.5",
            "--warmup",
            "0",
        ]
    )
    assert rc == 0 and "| grpc |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [
        ["--protocol", "grpc"],
        ["--rates", "5,x"],
        ["--rate", "0.5", "--duration", "1"],
        ["--rate", "1000", "--duration", "1000"],
        ["--targets", "9", "--agents", "2"],
        ["--url", "ftp://127.0.0.1"],
        ["--sweep-start", "5", "--sweep-factor", "1"],
    ],
)
def test_main_rejects_bad_arguments(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as e:
        lt.main(argv)
    assert e.value.code == 2
