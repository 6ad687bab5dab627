"""Open-loop load generator for the prediction service (REST or gRPC).

Every request has an intended send time taken from a schedule (fixed spacing or
Poisson arrivals) and is sent at that time whatever the server does: one asyncio
task per request, never waiting for earlier responses. Its latency is measured
from the *intended* send time, so a server that stalls is charged for the
requests queued behind the stall (no coordinated omission). How far the client
itself fell behind its schedule is reported as "late sends".

A step runs one rate for a fixed duration and reports offered and achieved
rates, latency percentiles over successful requests, outcomes by code, shed
load and the server's own figures (deltas of its ``/metrics``). A sweep runs
increasing rates and stops at the knee: when the server no longer keeps up,
its p99 blows past a bound, or more than 1 % of requests fail.

Safety: the generator only talks to the addresses it is given (HTTP proxies from
the environment are ignored), sends at most ``rate x duration`` requests per
step, bounds every step in time, and stops by itself.

Units: times in seconds unless a name ends in ``_ms``; rates in requests per
second; positions in metres.
"""

from __future__ import annotations

import abc
import argparse
import asyncio
import json
import math
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

SHED_CODES = frozenset({"429", "RESOURCE_EXHAUSTED"})
"""Outcome codes that mean the server refused work to protect itself."""
OK = "ok"
TIMEOUT = "timeout"
TRANSPORT_ERROR = "transport_error"
NOT_SENT = "not_sent"
"""A request whose intended time fell after the step's hard time limit."""

# Knee criteria of a sweep.
MIN_ACHIEVED_FRACTION = 0.9
MAX_FAILED_FRACTION = 0.01
P99_BOUND_FACTOR = 10.0

_START_LEAD_S = 0.02  # time between building a step's tasks and its first intended send
_DRAIN_GRACE_S = 1.0  # slack of the hard limit past the last send + the request timeout

# ---------------------------------------------------------------------------
# Scenes and requests


def make_scene(
    rng: np.random.Generator, agents: int, *, dt: float = 0.4, history: int = 8
) -> list[dict[str, Any]]:
    """A plausible pedestrian scene: ``agents`` walkers, ids ``"a0"``, ``"a1"``, ...

    Each walker has a history of ``history`` points ``[x, y]`` in metres, oldest
    first, spaced by ``dt`` seconds; the last point is "now". Current positions
    lie in a disc of a few metres (radius 1 + 0.8 sqrt(agents) m, at least 0.5 m
    apart where possible) so that walkers are neighbours. Walkers follow a
    two-way flow along a random axis (heading noise 0.3 rad between walkers),
    speeds 0.5-1.8 m/s, with small per-step heading (0.05 rad) and speed (3 %)
    noise. Coordinates are rounded to millimetres.
    """
    if agents < 1:
        raise ValueError("agents must be >= 1")
    if history < 2:
        raise ValueError("history must be >= 2 points")
    if not dt > 0:
        raise ValueError("dt must be > 0 seconds")
    radius = 1.0 + 0.8 * math.sqrt(agents)
    origin = rng.uniform(-10.0, 10.0, size=2)
    now = np.empty((agents, 2))
    for i in range(agents):
        for _ in range(100):  # rejection sampling for personal space, best effort
            r, a = radius * math.sqrt(rng.random()), rng.uniform(0.0, 2 * math.pi)
            p = origin + r * np.array([math.cos(a), math.sin(a)])
            if i == 0 or np.min(np.linalg.norm(now[:i] - p, axis=1)) >= 0.5:
                break
        now[i] = p
    axis = rng.uniform(0.0, 2 * math.pi)
    base = axis + np.where(rng.random(agents) < 0.5, 0.0, math.pi) + rng.normal(0, 0.3, agents)
    moves = history - 1
    heading = base[:, None] + np.cumsum(rng.normal(0.0, 0.05, (agents, moves)), axis=1)
    speed = rng.uniform(0.5, 1.8, agents)[:, None] * np.cumprod(
        1.0 + rng.normal(0.0, 0.03, (agents, moves)), axis=1
    )
    speed = np.clip(speed, 0.5, 1.8)
    disp = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * (speed * dt)[..., None]
    behind = np.cumsum(disp[:, ::-1], axis=1)[:, ::-1]  # metres from point k to now
    points = np.concatenate([now[:, None] - behind, now[:, None]], axis=1)
    points = np.round(points, 3)
    return [{"id": f"a{i}", "history": points[i].tolist()} for i in range(agents)]


@dataclass(frozen=True)
class RequestSpec:
    """What each request asks for.

    ``targets`` are the first k agents of the scene; ``steps`` / ``model`` of
    None leave the server's defaults. ``dt`` (seconds) and ``history`` (points)
    shape the generated scenes; ``scenes`` distinct scenes are generated per
    step and cycled through (they are encoded before the step starts, so
    encoding costs nothing during it).
    """

    agents: int = 6
    targets: int = 1
    num_samples: int = 20
    steps: int | None = 2
    model: str | None = None
    dt: float = 0.4
    history: int = 8
    scenes: int = 32

    def __post_init__(self) -> None:
        if self.agents < 1:
            raise ValueError("agents must be >= 1")
        if not 1 <= self.targets <= self.agents:
            raise ValueError("targets must be between 1 and agents")
        if self.num_samples < 1:
            raise ValueError("num_samples must be >= 1")
        if self.scenes < 1:
            raise ValueError("scenes must be >= 1")


def make_request(scene: list[dict[str, Any]], spec: RequestSpec) -> dict[str, Any]:
    """The JSON body of ``POST /v1/predict`` for ``scene`` (see ``service/rest.py``)."""
    body: dict[str, Any] = {
        "agents": scene,
        "targets": [a["id"] for a in scene[: spec.targets]],
        "num_samples": spec.num_samples,
    }
    if spec.steps is not None:
        body["steps"] = spec.steps
    if spec.model is not None:
        body["model"] = spec.model
    body["dt"] = spec.dt  # the generated histories' spacing: the server checks it
    return body


def make_requests(rng: np.random.Generator, spec: RequestSpec) -> list[dict[str, Any]]:
    """``spec.scenes`` request bodies, each on a fresh scene."""
    return [
        make_request(make_scene(rng, spec.agents, dt=spec.dt, history=spec.history), spec)
        for _ in range(spec.scenes)
    ]


# ---------------------------------------------------------------------------
# Schedule


def schedule(
    rate_per_s: float, duration_s: float, *, poisson: bool, rng: np.random.Generator
) -> list[float]:
    """Intended send offsets in seconds from the start of a step, ascending, in
    ``[0, duration_s)``; exactly ``floor(rate_per_s * duration_s)`` of them.

    Fixed spacing: ``i / rate_per_s``. Poisson: a Poisson process of rate
    ``rate_per_s`` conditioned on its count, i.e. the sorted order statistics of
    that many uniform times in the window (exponential-like gaps, bursts
    included, and the offered rate is exactly the nominal one).
    """
    if not (rate_per_s > 0 and math.isfinite(rate_per_s)):
        raise ValueError("rate_per_s must be a positive number")
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError("duration_s must be a positive number of seconds")
    n = math.floor(rate_per_s * duration_s + 1e-9)
    if poisson:
        return sorted(float(t) for t in rng.uniform(0.0, duration_s, n))
    return [i / rate_per_s for i in range(n)]


def geometric_rates(start_per_s: float, factor: float, steps: int) -> list[float]:
    """``steps`` rates from ``start_per_s``, each ``factor`` times the previous."""
    if not start_per_s > 0 or not factor > 1 or steps < 1:
        raise ValueError("need start > 0, factor > 1 and steps >= 1")
    return [start_per_s * factor**i for i in range(steps)]


# ---------------------------------------------------------------------------
# Transports


class Transport(abc.ABC):
    """One protocol's client: bodies are prepared once, then sent many times.

    ``send`` returns the outcome code: ``"ok"``, an HTTP status as a string, a
    gRPC status code name, ``"timeout"`` (the client gave up after
    ``timeout_s``) or ``"transport_error"`` (no answer: connection refused,
    reset, ...). It never raises except for cancellation.
    """

    protocol: str

    @abc.abstractmethod
    def prepare(self, body: dict[str, Any]) -> Any:
        """The wire form of a ``/v1/predict`` JSON body."""

    @abc.abstractmethod
    async def send(self, prepared: Any) -> str:
        """Send one request and classify its outcome."""

    @abc.abstractmethod
    async def aclose(self) -> None:
        """Release connections."""


class RestTransport(Transport):
    """``POST {base_url}/v1/predict`` over one shared keep-alive ``httpx.AsyncClient``.

    ``timeout_s`` bounds each request client side (connection-pool wait
    included); ``request_timeout_ms`` is sent as ``X-Request-Timeout-Ms`` (the
    server answers 504 when it passes). ``max_connections`` should exceed the
    expected concurrency, else requests queue in the client's pool (still
    charged to latency, since latency runs from the intended send time).
    """

    protocol = "rest"

    def __init__(
        self,
        base_url: str,
        *,
        timeout_s: float = 10.0,
        request_timeout_ms: float | None = None,
        max_connections: int = 512,
    ) -> None:
        self.base_url = _check_url(base_url)
        self.headers = {"content-type": "application/json"}
        if request_timeout_ms is not None:
            self.headers["x-request-timeout-ms"] = f"{request_timeout_ms:g}"
        self.client = httpx.AsyncClient(
            base_url=self.base_url,
            timeout=httpx.Timeout(timeout_s),
            limits=httpx.Limits(
                max_connections=max_connections, max_keepalive_connections=max_connections
            ),
            trust_env=False,  # never route through a proxy from the environment
        )

    def prepare(self, body: dict[str, Any]) -> bytes:
        return json.dumps(body, separators=(",", ":")).encode()

    async def send(self, prepared: Any) -> str:
        try:
            r = await self.client.post("/v1/predict", content=prepared, headers=self.headers)
        except httpx.TimeoutException:
            return TIMEOUT
        except (httpx.HTTPError, OSError):
            return TRANSPORT_ERROR
        return OK if r.status_code == 200 else str(r.status_code)

    async def aclose(self) -> None:
        await self.client.aclose()


class GrpcTransport(Transport):
    """``cddm.v1.TrajectoryPredictor/Predict`` over one ``grpc.aio`` channel.

    ``timeout_s`` bounds each call client side (outcome ``"timeout"``);
    ``request_timeout_ms`` is sent as the call's gRPC deadline (outcome
    ``"DEADLINE_EXCEEDED"`` when it passes). Must be built inside a running
    event loop.
    """

    protocol = "grpc"

    def __init__(
        self, target: str, *, timeout_s: float = 10.0, request_timeout_ms: float | None = None
    ) -> None:
        import grpc

        from service.proto import load

        self._grpc = grpc
        self.pb2, pb2_grpc = load()
        self.target = target
        self.timeout_s = timeout_s
        self.deadline_s = None if request_timeout_ms is None else request_timeout_ms / 1000.0
        self.channel = grpc.aio.insecure_channel(target, options=[("grpc.enable_http_proxy", 0)])
        self.stub = pb2_grpc.TrajectoryPredictorStub(self.channel)

    def prepare(self, body: dict[str, Any]) -> Any:
        pb2 = self.pb2
        return pb2.PredictRequest(
            model=body.get("model") or "",
            steps=body.get("steps") or 0,
            num_samples=body.get("num_samples") or 0,
            agents=[
                pb2.Agent(id=a["id"], history=[v for p in a["history"] for v in p])
                for a in body["agents"]
            ],
            targets=body.get("targets") or [],
            dt=body.get("dt"),
        )

    async def send(self, prepared: Any) -> str:
        try:
            await asyncio.wait_for(
                self.stub.Predict(prepared, timeout=self.deadline_s), self.timeout_s
            )
        except TimeoutError:
            return TIMEOUT
        except self._grpc.aio.AioRpcError as exc:
            return str(exc.code().name)
        except Exception:
            return TRANSPORT_ERROR
        return OK

    async def aclose(self) -> None:
        await self.channel.close()


def _check_url(url: str) -> str:
    parsed = httpx.URL(url)
    if parsed.scheme not in ("http", "https") or not parsed.host:
        raise ValueError(f"expected an http(s)://host[:port] base URL, got {url!r}")
    return url.rstrip("/")


# ---------------------------------------------------------------------------
# Server metrics

_Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


async def scrape_metrics(base_url: str, *, timeout_s: float = 5.0) -> _Samples:
    """``GET {base_url}/metrics`` parsed into {(sample name, sorted labels): value}."""
    async with httpx.AsyncClient(timeout=timeout_s, trust_env=False) as c:
        r = await c.get(_check_url(base_url) + "/metrics")
        r.raise_for_status()
    return parse_metrics(r.text)


def parse_metrics(text: str) -> _Samples:
    """Prometheus text exposition into {(sample name, sorted labels): value}."""
    out: _Samples = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = float(s.value)
    return out


def _total(samples: _Samples, name: str, **match: str) -> float:
    return sum(
        v
        for (n, labels), v in samples.items()
        if n == name and all(dict(labels).get(k) == want for k, want in match.items())
    )


@dataclass
class ServerFigures:
    """Deltas of the server's ``/metrics`` over one step.

    ``requests`` / ``ok`` count this protocol's predict requests (all codes /
    code ok); the means are sum/count deltas of the histograms, in ms or agents,
    None when the histogram did not move. Queue, inference and batch figures
    are server-wide (all protocols and models).
    """

    requests: int
    ok: int
    mean_request_ms: float | None
    mean_queue_ms: float | None
    mean_inference_ms: float | None
    batches: int
    mean_batch_agents: float | None


def server_figures(before: _Samples, after: _Samples, protocol: str) -> ServerFigures:
    """The difference ``after - before`` of the figures in ``ServerFigures``."""

    def delta(name: str, **match: str) -> float:
        return _total(after, name, **match) - _total(before, name, **match)

    def mean(hist: str, scale: float, **match: str) -> float | None:
        count = delta(f"{hist}_count", **match)
        return None if count <= 0 else delta(f"{hist}_sum", **match) / count * scale

    return ServerFigures(
        requests=round(delta("cddm_requests_total", protocol=protocol)),
        ok=round(delta("cddm_requests_total", protocol=protocol, code=OK)),
        mean_request_ms=mean("cddm_request_duration_seconds", 1000.0, protocol=protocol),
        mean_queue_ms=mean("cddm_queue_duration_seconds", 1000.0),
        mean_inference_ms=mean("cddm_inference_duration_seconds", 1000.0),
        batches=round(delta("cddm_batch_agents_count")),
        mean_batch_agents=mean("cddm_batch_agents", 1.0),
    )


# ---------------------------------------------------------------------------
# One step


@dataclass
class StepReport:
    """Result of one rate step (JSON-serialisable with ``dataclasses.asdict``).

    Rates are per second over ``wall_s`` = max(duration, last completion) from
    the first intended send; latencies (ms) run from each request's intended
    send time to its response, over ok requests only (None when there are
    none). ``late_*``: actual send minus intended send, i.e. how far the client
    fell behind its own schedule. ``last_send_s``: offset of the last actual
    send from the start of the step.
    """

    protocol: str
    rate_per_s: float
    duration_s: float
    poisson: bool
    targets: int
    scheduled: int
    sent: int
    ok: int
    offered_per_s: float
    achieved_per_s: float
    agent_predictions_per_s: float
    wall_s: float
    p50_ms: float | None
    p90_ms: float | None
    p99_ms: float | None
    p999_ms: float | None
    max_ms: float | None
    mean_ms: float | None
    errors: dict[str, int]
    shed: int
    failed_fraction: float
    late_threshold_ms: float
    late_sends: int
    late_max_ms: float
    last_send_s: float
    server: ServerFigures | None = None
    server_error: str | None = None


@dataclass
class _Sends:
    """What happened to each request of a step, by index (loop times in seconds)."""

    t0: float  # the step's start: intended send times are t0 + offset
    end: float  # when the step stopped waiting for answers
    codes: list[str | None]
    sent_at: list[float | None]
    done_at: list[float | None]


@dataclass
class _Tally:
    """A step's outcomes by code and its latency and lateness samples (ms)."""

    outcomes: Counter[str]
    latencies_ms: list[float]
    lateness_ms: list[float]
    last_done: float


async def _scrape(metrics_url: str | None, when: str) -> tuple[_Samples | None, str | None]:
    """The server's ``/metrics`` (None without a URL), or why it could not be read."""
    if metrics_url is None:
        return None, None
    try:
        return await scrape_metrics(metrics_url), None
    except (httpx.HTTPError, OSError, ValueError) as exc:
        return None, f"scrape {when}: {exc!r}"


async def _send_all(
    transport: Transport, bodies: list[Any], offsets: list[float], hard_after_s: float
) -> _Sends:
    """One task per request at its intended time; wait for all until the hard limit
    (``hard_after_s`` after the start), then cancel what is still open."""
    loop = asyncio.get_running_loop()
    n = len(offsets)
    sends = _Sends(0.0, 0.0, [None] * n, [None] * n, [None] * n)

    async def one(i: int) -> None:
        sends.sent_at[i] = loop.time()
        code = await transport.send(bodies[i % len(bodies)])
        sends.done_at[i] = loop.time()
        sends.codes[i] = code

    sends.t0 = t0 = loop.time() + _START_LEAD_S
    hard_limit = t0 + hard_after_s
    tasks: list[asyncio.Task[None]] = []
    for i, off in enumerate(offsets):
        wait = t0 + off - loop.time()
        if wait > 0:
            await asyncio.sleep(wait)
        if loop.time() > hard_limit:  # the client itself is hopelessly behind
            break
        tasks.append(asyncio.create_task(one(i)))
    if tasks:
        _, pending = await asyncio.wait(tasks, timeout=max(0.0, hard_limit - loop.time()))
        for t in pending:
            t.cancel()
        await asyncio.gather(*pending, return_exceptions=True)
    sends.end = loop.time()
    return sends


def _tally(offsets: list[float], sends: _Sends) -> _Tally:
    """Classify every request (never sent, timed out, answered) and measure it."""
    tally = _Tally(Counter(), [], [], sends.t0)
    for i, off in enumerate(offsets):
        intended = sends.t0 + off
        sent = sends.sent_at[i]
        if sent is not None:
            tally.lateness_ms.append(max(0.0, sent - intended) * 1000.0)
        code = sends.codes[i] or (NOT_SENT if sent is None else TIMEOUT)
        answered = sends.done_at[i]
        finished = sends.end if answered is None else answered
        tally.last_done = max(tally.last_done, finished if sent is not None else sends.t0)
        tally.outcomes[code] += 1
        if code == OK:
            tally.latencies_ms.append((finished - intended) * 1000.0)
    return tally


async def run_step(
    transport: Transport,
    rate_per_s: float,
    duration_s: float,
    *,
    spec: RequestSpec | None = None,
    poisson: bool = False,
    seed: int = 0,
    metrics_url: str | None = None,
    late_threshold_ms: float = 10.0,
    timeout_s: float = 10.0,
) -> StepReport:
    """Offer ``rate_per_s`` requests per second for ``duration_s`` seconds, open loop.

    Sends ``floor(rate x duration)`` requests, each in its own task at its
    intended time. The step ends when every request is answered or at the hard
    limit ``duration_s + timeout_s + 1`` s, whichever is first (requests still
    open then count as ``"timeout"``). ``timeout_s`` should match the
    transport's own per-request timeout. With ``metrics_url`` (the REST base
    URL), the server's ``/metrics`` is scraped before and after.
    """
    spec = spec or RequestSpec()
    rng = np.random.default_rng(seed)
    offsets = schedule(rate_per_s, duration_s, poisson=poisson, rng=rng)
    bodies = [transport.prepare(b) for b in make_requests(rng, spec)]
    before, server_error = await _scrape(metrics_url, "before")
    sends = await _send_all(transport, bodies, offsets, duration_s + timeout_s + _DRAIN_GRACE_S)
    tally = _tally(offsets, sends)
    figures: ServerFigures | None = None
    if before is not None:
        after, error = await _scrape(metrics_url, "after")
        if after is not None:
            figures = server_figures(before, after, transport.protocol)
        else:
            server_error = error
    return _step_report(
        transport.protocol,
        rate_per_s,
        duration_s,
        poisson=poisson,
        spec=spec,
        late_threshold_ms=late_threshold_ms,
        sends=sends,
        tally=tally,
        figures=figures,
        server_error=server_error,
    )


def _step_report(
    protocol: str,
    rate_per_s: float,
    duration_s: float,
    *,
    poisson: bool,
    spec: RequestSpec,
    late_threshold_ms: float,
    sends: _Sends,
    tally: _Tally,
    figures: ServerFigures | None,
    server_error: str | None,
) -> StepReport:
    """The rates, percentiles and counts of one step from its tally."""
    n = len(sends.codes)
    outcomes = Counter(tally.outcomes)
    ok = outcomes.pop(OK, 0)
    wall = max(duration_s, tally.last_done - sends.t0)
    latencies_ms, lateness_ms = tally.latencies_ms, tally.lateness_ms
    pct = _percentiles(latencies_ms)
    sent = [s for s in sends.sent_at if s is not None]
    return StepReport(
        protocol=protocol,
        rate_per_s=float(rate_per_s),
        duration_s=float(duration_s),
        poisson=poisson,
        targets=spec.targets,
        scheduled=n,
        sent=len(sent),
        ok=ok,
        offered_per_s=n / duration_s,
        achieved_per_s=ok / wall,
        agent_predictions_per_s=ok * spec.targets / wall,
        wall_s=wall,
        p50_ms=pct[0],
        p90_ms=pct[1],
        p99_ms=pct[2],
        p999_ms=pct[3],
        max_ms=max(latencies_ms) if latencies_ms else None,
        mean_ms=sum(latencies_ms) / len(latencies_ms) if latencies_ms else None,
        errors=dict(sorted(outcomes.items())),
        shed=sum(v for k, v in outcomes.items() if k in SHED_CODES),
        failed_fraction=(n - ok) / n if n else 0.0,
        late_threshold_ms=late_threshold_ms,
        late_sends=sum(1 for x in lateness_ms if x > late_threshold_ms),
        late_max_ms=max(lateness_ms, default=0.0),
        last_send_s=max(sent) - sends.t0 if sent else 0.0,
        server=figures,
        server_error=server_error,
    )


def _percentiles(values_ms: Sequence[float]) -> list[float | None]:
    """p50, p90, p99, p99.9 (linear interpolation) in the unit of the values."""
    if not values_ms:
        return [None] * 4
    return [float(v) for v in np.percentile(np.asarray(values_ms), [50, 90, 99, 99.9])]


async def warm_up(transport: Transport, spec: RequestSpec, count: int, *, seed: int = 0) -> None:
    """``count`` sequential requests (outcomes ignored) to open connections and
    let the server settle before measuring."""
    if count <= 0:
        return
    bodies = [transport.prepare(b) for b in make_requests(np.random.default_rng(seed), spec)]
    for i in range(count):
        await transport.send(bodies[i % len(bodies)])


# ---------------------------------------------------------------------------
# Sweep


def knee_reasons(
    step: StepReport,
    p99_bound_ms: float | None,
    *,
    min_achieved_fraction: float = MIN_ACHIEVED_FRACTION,
    max_failed_fraction: float = MAX_FAILED_FRACTION,
) -> list[str]:
    """Why ``step`` is past the knee (empty: it is not)."""
    why = []
    if step.achieved_per_s < min_achieved_fraction * step.offered_per_s:
        why.append(
            f"achieved {step.achieved_per_s:.1f}/s < {min_achieved_fraction:.0%} "
            f"of offered {step.offered_per_s:.1f}/s"
        )
    if p99_bound_ms is not None and step.p99_ms is not None and step.p99_ms > p99_bound_ms:
        why.append(f"p99 {step.p99_ms:.1f} ms > {p99_bound_ms:.1f} ms")
    if step.failed_fraction > max_failed_fraction:
        why.append(
            f"errors+shed {step.failed_fraction:.1%} > {max_failed_fraction:.0%} ({step.shed} shed)"
        )
    return why


@dataclass
class SweepResult:
    """All steps run, in increasing rate, and where the sweep stopped.

    ``knee_index``: the first step past the knee (None: no knee within the
    rates); ``max_sustained_per_s``: the offered rate of the last step before
    it (of the last step when there is no knee; None when the first step is
    already past it). ``p99_bound_ms``: the p99 bound used.
    """

    steps: list[StepReport] = field(default_factory=list)
    knee_index: int | None = None
    stop_reasons: list[str] = field(default_factory=list)
    p99_bound_ms: float | None = None
    max_sustained_per_s: float | None = None


async def sweep(
    transport: Transport,
    rates: Sequence[float],
    *,
    duration_s: float,
    spec: RequestSpec | None = None,
    poisson: bool = False,
    seed: int = 0,
    metrics_url: str | None = None,
    max_p99_ms: float | None = None,
    late_threshold_ms: float = 10.0,
    timeout_s: float = 10.0,
    pause_s: float = 0.5,
    warmup: int = 2,
    on_step: Callable[[StepReport], None] | None = None,
) -> SweepResult:
    """Run ``run_step`` at each rate in increasing order; stop at the knee.

    Past the knee means: achieved < 90 % of offered, or p99 above
    ``max_p99_ms`` (default 10 x the lowest step's p50), or more than 1 % of
    requests failed or shed. ``pause_s`` seconds separate steps; ``warmup``
    sequential requests precede the first step. ``on_step`` sees each report
    as it is made.
    """
    spec = spec or RequestSpec()
    result = SweepResult(p99_bound_ms=max_p99_ms)
    await warm_up(transport, spec, warmup, seed=seed)
    for i, rate in enumerate(sorted(rates)):
        if i:
            await asyncio.sleep(pause_s)
        step = await run_step(
            transport,
            rate,
            duration_s,
            spec=spec,
            poisson=poisson,
            seed=seed + i,
            metrics_url=metrics_url,
            late_threshold_ms=late_threshold_ms,
            timeout_s=timeout_s,
        )
        result.steps.append(step)
        if on_step is not None:
            on_step(step)
        if i == 0 and max_p99_ms is None and step.p50_ms is not None:
            result.p99_bound_ms = P99_BOUND_FACTOR * step.p50_ms
        why = knee_reasons(step, result.p99_bound_ms)
        if why:
            result.knee_index, result.stop_reasons = i, why
            result.max_sustained_per_s = result.steps[i - 1].offered_per_s if i else None
            return result
    result.max_sustained_per_s = result.steps[-1].offered_per_s if result.steps else None
    return result


# ---------------------------------------------------------------------------
# Output


def _f(v: float | None, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def markdown_table(result: SweepResult) -> str:
    """The steps of ``result`` as a markdown table, then the knee."""
    head = (
        "| proto | offered/s | achieved/s | agent-pred/s | p50 ms | p90 ms | p99 ms | "
        "p99.9 ms | max ms | errors | shed | late>thr (max ms) | srv req | srv queue ms | "
        "srv infer ms | srv batch agents |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for s in result.steps:
        errors = ", ".join(f"{k}:{v}" for k, v in s.errors.items()) or "0"
        srv = s.server
        lines.append(
            f"| {s.protocol} | {s.offered_per_s:.1f} | {s.achieved_per_s:.1f} | "
            f"{s.agent_predictions_per_s:.1f} | {_f(s.p50_ms)} | {_f(s.p90_ms)} | "
            f"{_f(s.p99_ms)} | {_f(s.p999_ms)} | {_f(s.max_ms)} | {errors} | {s.shed} | "
            f"{s.late_sends} ({s.late_max_ms:.1f}) | {srv.requests if srv else '-'} | "
            f"{_f(srv.mean_queue_ms if srv else None, 2)} | "
            f"{_f(srv.mean_inference_ms if srv else None, 2)} | "
            f"{_f(srv.mean_batch_agents if srv else None, 1)} |"
        )
    if result.knee_index is None:
        lines.append(f"\nNo knee up to {_f(result.max_sustained_per_s)}/s offered.")
    else:
        knee = result.steps[result.knee_index]
        lines.append(
            f"\nKnee at {knee.offered_per_s:.1f}/s offered: {'; '.join(result.stop_reasons)}. "
            f"Max sustained: {_f(result.max_sustained_per_s)}/s."
        )
    if result.p99_bound_ms is not None:
        lines.append(f"p99 bound: {result.p99_bound_ms:.1f} ms.")
    return "\n".join(lines)


def to_json(result: SweepResult, config: dict[str, Any] | None = None) -> str:
    """``result`` (and the run's ``config``) as indented JSON."""
    return json.dumps({"config": config or {}, **asdict(result)}, indent=2)


# ---------------------------------------------------------------------------
# CLI


def _rates(text: str) -> list[float]:
    try:
        rates = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    if not rates or any(not (r > 0 and math.isfinite(r)) for r in rates):
        raise argparse.ArgumentTypeError("rates must be positive numbers")
    return rates


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.loadtest",
        description="Open-loop load test of the prediction service (latency from the "
        "intended send time; stops at the knee of a rate sweep).",
    )
    p.add_argument("--url", help="REST base URL, e.g. http://127.0.0.1:8000 (also /metrics)")
    p.add_argument("--grpc", help="gRPC target host:port, e.g. 127.0.0.1:50051")
    p.add_argument("--protocol", choices=("rest", "grpc"), help="default: rest if --url")
    rates = p.add_mutually_exclusive_group()
    rates.add_argument("--rate", type=float, help="one step at this rate (requests/s; default 10)")
    rates.add_argument("--rates", type=_rates, help="steps at these rates, e.g. 5,10,20")
    rates.add_argument("--sweep-start", type=float, help="geometric sweep: first rate (req/s)")
    p.add_argument("--sweep-factor", type=float, default=2.0, help="geometric sweep factor")
    p.add_argument("--sweep-steps", type=int, default=6, help="geometric sweep: number of steps")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per step")
    p.add_argument("--poisson", action="store_true", help="Poisson arrivals (default: fixed)")
    p.add_argument("--agents", type=int, default=6, help="agents per scene")
    p.add_argument("--targets", type=int, default=1, help="predicted agents per request")
    p.add_argument("--num-samples", type=int, default=20, help="futures per target")
    p.add_argument("--steps", type=int, default=2, help="sampling steps (0: model default)")
    p.add_argument("--model", help="model name (default: the server's)")
    p.add_argument(
        "--dt",
        type=float,
        default=0.4,
        help="seconds between the generated history points, sent as the request's dt "
        "(default 0.4, the pedestrian model's; 0.5 for the vehicle model)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of schedules and scenes")
    p.add_argument("--max-p99-ms", type=float, help="knee bound on p99 (default 10x first p50)")
    p.add_argument("--timeout", type=float, default=10.0, help="client timeout per request (s)")
    p.add_argument("--request-timeout-ms", type=float, help="server-side deadline per request")
    p.add_argument("--late-ms", type=float, default=10.0, help="late-send threshold (ms)")
    p.add_argument("--pause", type=float, default=0.5, help="seconds between steps")
    p.add_argument("--warmup", type=int, default=2, help="sequential requests before the sweep")
    p.add_argument("--max-connections", type=int, default=512, help="REST connection pool")
    p.add_argument(
        "--max-requests", type=int, default=200_000, help="refuse steps larger than this"
    )
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON here")
    return p


def _rates_of(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[float]:
    """The step rates: --rates, a geometric sweep, or one --rate (default 10/s)."""
    if args.rates:
        rates: list[float] = args.rates
    elif args.sweep_start is not None:
        try:
            rates = geometric_rates(args.sweep_start, args.sweep_factor, args.sweep_steps)
        except ValueError as exc:
            parser.error(str(exc))
    else:
        rates = [args.rate if args.rate is not None else 10.0]
    if not (args.duration > 0 and math.isfinite(args.duration)) or not args.timeout > 0:
        parser.error("--duration and --timeout must be > 0 seconds")
    if any(r <= 0 for r in rates):
        parser.error("rates must be > 0")
    biggest = max(rates) * args.duration
    if biggest < 1:
        parser.error("rate x duration must be at least one request")
    if biggest > args.max_requests:
        parser.error(f"a step of {biggest:.0f} requests exceeds --max-requests")
    return rates


def _spec_of(
    args: argparse.Namespace, parser: argparse.ArgumentParser, url: str | None
) -> RequestSpec:
    """The request shape from the arguments (and a check of the REST URL)."""
    try:
        spec = RequestSpec(
            agents=args.agents,
            targets=args.targets,
            num_samples=args.num_samples,
            steps=args.steps or None,
            model=args.model,
            dt=args.dt,
        )
        if url is not None:
            _check_url(url)
    except ValueError as exc:
        parser.error(str(exc))
    return spec


def _progress(s: StepReport) -> None:
    print(
        f"{s.protocol} {s.offered_per_s:.1f}/s: ok {s.ok}/{s.scheduled}, "
        f"achieved {s.achieved_per_s:.1f}/s, p99 {_f(s.p99_ms)} ms",
        file=sys.stderr,
    )


async def _run_sweep(
    args: argparse.Namespace,
    protocol: str,
    url: str | None,
    rates: list[float],
    spec: RequestSpec,
) -> SweepResult:
    """The sweep on a transport of ``protocol``, closed afterwards."""
    transport: Transport
    if protocol == "grpc":
        transport = GrpcTransport(
            args.grpc, timeout_s=args.timeout, request_timeout_ms=args.request_timeout_ms
        )
    else:
        assert url is not None
        transport = RestTransport(
            url,
            timeout_s=args.timeout,
            request_timeout_ms=args.request_timeout_ms,
            max_connections=args.max_connections,
        )
    try:
        return await sweep(
            transport,
            rates,
            duration_s=args.duration,
            spec=spec,
            poisson=args.poisson,
            seed=args.seed,
            metrics_url=url,
            max_p99_ms=args.max_p99_ms,
            late_threshold_ms=args.late_ms,
            timeout_s=args.timeout,
            pause_s=args.pause,
            warmup=args.warmup,
            on_step=_progress,
        )
    finally:
        await transport.aclose()


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns 0 when at least one request succeeded, 1 when
    none did, 2 on bad arguments."""
    parser = build_parser()
    args = parser.parse_args(argv)
    protocol = args.protocol or ("grpc" if args.grpc and not args.url else "rest")
    if protocol == "grpc" and not args.grpc:
        parser.error("--protocol grpc needs --grpc host:port")
    url = args.url or (None if protocol == "grpc" else "http://127.0.0.1:8000")
    rates = _rates_of(args, parser)
    spec = _spec_of(args, parser, url)
    config = {
        "url": url,
        "grpc": args.grpc,
        "protocol": protocol,
        "rates": rates,
        "duration_s": args.duration,
        "poisson": args.poisson,
        "spec": asdict(spec),
        "seed": args.seed,
        "max_p99_ms": args.max_p99_ms,
        "timeout_s": args.timeout,
        "request_timeout_ms": args.request_timeout_ms,
    }
    result = asyncio.run(_run_sweep(args, protocol, url, rates, spec))
    print(markdown_table(result))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            fh.write(to_json(result, config) + "\n")
    return 0 if any(s.ok for s in result.steps) else 1


if __name__ == "__main__":
    sys.exit(main())
