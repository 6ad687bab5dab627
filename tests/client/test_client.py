"""cddm.client against a real ``cddm serve`` (the shipped registry, ephemeral ports, API
keys on), sync and asyncio, REST and gRPC; retries against httpx.MockTransport and a
small fake gRPC server."""

from __future__ import annotations

import asyncio
import http.server
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from pathlib import Path
from typing import Any, ClassVar

import grpc
import httpx
import numpy as np
import pytest

from cddm.client import (
    AsyncClient,
    CddmError,
    Client,
    ConnectionFailed,
    DeadlineExceeded,
    InternalError,
    InvalidArgument,
    NotFound,
    Overloaded,
    Prediction,
    ResourceExhausted,
    RetryPolicy,
    Unauthenticated,
    Unavailable,
    _proto,
)
from tools.readme_examples import NUMBER, shown

ROOT = Path(__file__).resolve().parents[2]
KEY = "client-test-key-0123456789"

# The README's seeded examples (the shipped registry): REST, K = 2, N = 3, seed 7, target
# p1 with p2 beside it ...
README_SCENE = {
    "p1": [[0.0, 0.0], [0.5, 0.02], [1.0, 0.03], [1.5, 0.05]],
    "p2": [[2.0, 1.0], [2.4, 1.0], [2.8, 1.1], [3.2, 1.1]],
}
# the first two points of each sample, as the README's `client` example prints them ...
_out = shown("client")  # its shape line, then the [3, 2, 2] array, ending in "]]]"
_rest = _out[1 : next(i for i, line in enumerate(_out) if line.endswith("]]]")) + 1]
README_REST = np.array([float(v) for v in NUMBER.findall(" ".join(_rest))]).reshape(3, 2, 2)
# ... and gRPC, K = 4, N = 20, seed 7, p1 alone: the first six values, rounded (`grpc`)
README_GRPC = json.loads(shown("grpc")[1])
# the golden tests' tolerance: another CPU may differ in the last float32 digits
ATOL_M = 1e-4


# --- a real server ---------------------------------------------------------------------


class Server:
    def __init__(self, proc: subprocess.Popen[bytes], log: Path, http: int, grpc_port: int):
        self.proc, self.log, self.http, self.grpc_port = proc, log, http, grpc_port
        self.url = f"http://127.0.0.1:{http}"
        self.grpc = f"127.0.0.1:{grpc_port}"


def start_server(log: Path, env: dict[str, str]) -> Server:
    """``cddm serve`` on ephemeral ports (both 0; the bound ones are read from its log),
    serving the shipped registry; returns once /readyz is 200."""
    out = log.open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "cddm.cli", "serve", "--http-port", "0", "--grpc-port", "0"],
        cwd=ROOT,
        env={**os.environ, "CDDM_HOST": "127.0.0.1", "CDDM_TORCH_THREADS": "1", **env},
        stdout=out,
        stderr=subprocess.STDOUT,
    )
    out.close()
    t0 = time.monotonic()
    ports = None
    while time.monotonic() - t0 < 120 and proc.poll() is None:
        if ports is None:
            m = re.search(r"listening: http (\d+), grpc (\d+)", log.read_text(errors="replace"))
            ports = (int(m.group(1)), int(m.group(2))) if m else None
        elif httpx.get(f"http://127.0.0.1:{ports[0]}/readyz", timeout=2).status_code == 200:
            return Server(proc, log, *ports)
        time.sleep(0.1)
    proc.kill()
    proc.wait()
    raise AssertionError(f"cddm serve never became ready:\n{log.read_text()[-3000:]}")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(tmp_path_factory.mktemp("serve") / "serve.log", {"CDDM_API_KEYS": KEY})
    yield srv
    srv.proc.send_signal(signal.SIGTERM)
    try:
        srv.proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        srv.proc.kill()
        srv.proc.wait()


class Blocking:
    """An AsyncClient driven from a test through one event loop of its own, so the same
    test body runs both clients."""

    def __init__(self, client: AsyncClient) -> None:
        self.client = client
        self.loop = asyncio.new_event_loop()

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self.client, name)
        if not callable(attr):
            return attr
        return lambda *a, **kw: self.loop.run_until_complete(attr(*a, **kw))

    def close(self) -> None:
        self.loop.run_until_complete(self.client.close())
        self.loop.close()


KINDS = ["rest-sync", "rest-async", "grpc-sync", "grpc-async"]


def make(kind: str, server: Server, **kw: Any) -> Any:
    protocol, mode = kind.split("-")
    where: dict[str, Any] = {"url": server.url} if protocol == "rest" else {"grpc": server.grpc}
    if mode == "sync":
        return Client(**where, **kw)
    return Blocking(AsyncClient(**where, **kw))


@pytest.fixture(params=KINDS)
def client(request: pytest.FixtureRequest, server: Server) -> Iterator[Any]:
    c = make(request.param, server, api_key=KEY, timeout=30)
    yield c
    c.close()


# --- no server -------------------------------------------------------------------------


def test_importing_the_client_does_not_import_torch_or_the_service() -> None:
    code = (
        "import sys\n"
        "import cddm.client as c\n"
        "c.Client(url='http://127.0.0.1:1').close()\n"
        "c.Client(grpc='127.0.0.1:1').close()\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'service'))\n"
        "print('loaded:', bad)\n"
        "import cddm.model\n"  # the check itself: the model code does load torch
        "print('torch after cddm.model:', 'torch' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "loaded: []" in out.stdout, out.stdout
    assert "torch after cddm.model: True" in out.stdout


def test_the_client_messages_are_the_generated_ones() -> None:
    from google.protobuf import descriptor_pb2

    from service.proto import load

    pb2, _ = load()
    generated = descriptor_pb2.FileDescriptorProto()
    pb2.DESCRIPTOR.CopyToProto(generated)
    mine = _proto.file_descriptor()
    assert generated.package == mine.package
    assert {m.name: m for m in generated.message_type} == {m.name: m for m in mine.message_type}
    methods = {m.name for m in generated.service[0].method}
    assert {_proto.PREDICT, _proto.LIST_MODELS} == {
        f"/{generated.package}.{generated.service[0].name}/{m}" for m in methods
    }


def test_local_validation_names_the_agent_and_sends_nothing() -> None:
    # nothing listens on port 1: an error other than ConnectionFailed was raised locally
    with Client(url="http://127.0.0.1:1") as c:
        cases: list[tuple[dict[Any, Any], dict[str, Any], str, str]] = [
            ({"a": [[0, 0], [1, 1]], "bob": [0.0, 1.0, 2.0, 3.0]}, {}, "agents[1].history", "bob"),
            ({"a": [[0, 0]]}, {}, "agents[0].history", "at least 2"),
            ({7: [[0, 0], [np.nan, 1]]}, {}, "agents[0].history", "NaN"),
            ({"a": [["x", 0], [1, 1]]}, {}, "agents[0].history", "numbers"),
            ({1: [[0, 0], [1, 1]], "1": [[0, 0], [1, 1]]}, {}, "agents[1].id", "both sent"),
            ({"a": [[0, 0], [1, 1]]}, {"targets": ["b"]}, "targets[0]", "'b'"),
            ({"a": [[0, 0], [1, 1]]}, {"steps": 0}, "steps", "steps"),
            ({"a": [[0, 0], [1, 1]]}, {"seed": -1}, "seed", "seed"),
            ({}, {}, "agents", "empty"),
        ]
        for histories, kw, field, text in cases:
            with pytest.raises(InvalidArgument) as info:
                c.predict(histories, **kw)
            assert info.value.field == field, (histories, kw)
            assert text in info.value.message, info.value.message
            assert info.value.attempts == 0 and not info.value.from_server
        with pytest.raises(InvalidArgument) as info:
            c.predict({"bob": np.zeros((5, 3))})
        assert info.value.agent_id == "bob" and "(5, 3)" in info.value.message


@pytest.mark.parametrize("kind", ["rest", "grpc"])
def test_connection_refused_is_a_typed_error(kind: str) -> None:
    where = "http://127.0.0.1:1" if kind == "rest" else "grpc://127.0.0.1:1"
    with Client(where, timeout=5) as c, pytest.raises(ConnectionFailed) as info:
        c.models()
    assert isinstance(info.value, Unavailable) and not info.value.from_server
    assert info.value.attempts == 1  # not retried unless the policy says so
    retrying = RetryPolicy(retry_connection_failures=True, initial_backoff_s=0.01, jitter=0)
    with Client(where, timeout=5, retry=retrying) as c, pytest.raises(ConnectionFailed) as info:
        c.models()
    assert info.value.attempts == retrying.max_attempts


def test_the_constructor_checks_its_arguments() -> None:
    with pytest.raises(ValueError, match="not both"):
        Client(url="http://a:1", grpc="a:2")
    with pytest.raises(ValueError, match="address"):
        Client()
    with pytest.raises(ValueError, match="protocol"):
        Client(url="http://a:1", protocol="soap")
    with Client(url="grpc://127.0.0.1:1") as c:
        assert c.protocol == "grpc"
    with Client(url="127.0.0.1:1", protocol="grpc") as c:
        assert c.protocol == "grpc"
    with pytest.raises(ValueError, match="timeout"):
        Client(url="http://a:1").models(timeout=0)


# --- against cddm serve ----------------------------------------------------------------


def test_seeded_answers_are_the_readmes_on_every_client(server: Server) -> None:
    rest_answers, grpc_answers = [], []
    for kind in KINDS:
        c = make(kind, server, api_key=KEY, timeout=30)
        try:
            a = c.predict_full(README_SCENE, steps=2, num_samples=3, seed=7, targets=["p1"])
            b = c.predict({"p1": README_SCENE["p1"]}, steps=4, num_samples=20, seed=7)
        finally:
            c.close()
        assert (a.model, a.version, a.steps, a.num_samples, a.dt, a.horizon) == (
            "pedestrian",
            "r06-student-k2",
            2,
            3,
            0.4,
            12,
        ), kind
        assert list(a.samples) == ["p1"]
        np.testing.assert_allclose(a.samples["p1"][:, :2], README_REST, rtol=0, atol=ATOL_M)
        assert [round(float(v), 2) for v in b["p1"].ravel()[:6]] == README_GRPC, kind
        rest_answers.append(a.samples["p1"])
        grpc_answers.append(b["p1"])
    for got in rest_answers[1:]:  # bit for bit whichever protocol and client carried it
        assert np.array_equal(got, rest_answers[0])
    for got in grpc_answers[1:]:
        assert np.array_equal(got, grpc_answers[0])


def test_shapes_ids_and_metadata(client: Any) -> None:
    rng = np.random.default_rng(0)
    histories = {
        10: np.array([[0.0, 0.0], [0.4, 0.0], [0.8, 0.0]], dtype=np.float32),
        "cyclist": [[5.0, 5.0], [5.0, 5.6], [5.0, 6.2], [5.0, 6.8], [5.0, 7.4]],
        12: rng.normal(0, 0.1, (8, 2)).cumsum(axis=0) + np.array([-3.0, 2.0]),
    }
    res = client.predict_full(histories, num_samples=5, targets=["cyclist", 10])
    assert isinstance(res, Prediction)
    assert (res.model, res.steps, res.version, res.dt, res.horizon) == (
        "pedestrian",
        4,
        "r05-student-k4",
        0.4,
        12,
    )
    assert list(res.samples) == ["cyclist", 10]  # the targets, in their order, by the keys given
    for key, s in res.samples.items():
        assert s.shape == (5, 12, 2) and s.dtype == np.float32
        last = np.asarray(histories[key], dtype=np.float64)[-1]
        # world frame: the first predicted point is about one step from now
        assert np.linalg.norm(s[:, 0] - last, axis=1).max() < 2.0, (key, s[:, 0], last)
    every = client.predict(histories, steps=2)
    assert list(every) == [10, "cyclist", 12]
    assert {k: v.shape for k, v in every.items()} == {k: (20, 12, 2) for k in every}


def test_models(client: Any) -> None:
    models = {m.name: m for m in client.models()}
    assert set(models) == {"pedestrian", "vehicle"}  # the shipped registry
    model = models["pedestrian"]
    assert model.default_steps == 4
    assert model.servable[2] == "r06-student-k2" and model.servable[128] == "r00-student-k128"
    assert (model.dt, model.history, model.horizon) == (0.4, 8, 12)
    assert model.parameters > 0 and model.sampler in ("fused", "torch")
    assert set(model.versions) == set(model.servable.values())
    car = models["vehicle"]
    assert (car.dt, car.history, car.horizon) == (0.5, 8, 6) and car.servable[2]


def test_server_validation_errors_are_typed_with_code_and_field(client: Any) -> None:
    p1 = README_SCENE["p1"]
    with pytest.raises(InvalidArgument) as info:
        client.predict({"p1": p1}, steps=3)
    e = info.value
    assert (e.code, e.field) == ("invalid_argument", "steps") and "does not serve 3" in e.message
    assert e.from_server and e.attempts == 1  # a 422 is never retried
    assert (e.http_status, e.grpc_status) in ((422, None), (None, "INVALID_ARGUMENT"))

    too_long = [[0.4 * i, 0.0] for i in range(9)]  # the shipped model takes 2 to 8 points
    with pytest.raises(InvalidArgument) as info:
        client.predict({"p1": p1, "walker": too_long})
    assert info.value.field == "agents[1].history" and info.value.agent_id == "walker"
    assert "9 points" in info.value.message

    with pytest.raises(NotFound) as nf:
        client.predict({"p1": p1}, model="no-such-model")
    assert (nf.value.code, nf.value.field) == ("not_found", "model")
    assert isinstance(nf.value, CddmError) and not isinstance(nf.value, InvalidArgument)


@pytest.mark.parametrize("kind", KINDS)
def test_unauthenticated(server: Server, kind: str) -> None:
    for key in (None, "wrong-key-0123456789abcdef"):
        c = make(kind, server, api_key=key, timeout=30)
        try:
            with pytest.raises(Unauthenticated) as info:
                c.predict({"p1": README_SCENE["p1"]})
            assert info.value.code == "unauthenticated" and info.value.attempts == 1
            with pytest.raises(Unauthenticated):
                c.models()
        finally:
            c.close()


def test_deadlines(client: Any) -> None:
    # 64 agents x 20 samples x 128 steps: seconds of compute; the server knows it cannot
    # make a 0.5 s deadline (X-Request-Timeout-Ms / the gRPC deadline) and says so at once
    big = {f"x{i}": [[0.5 * i, 0.0], [0.5 * i + 0.4, 0.0]] for i in range(64)}
    t0 = time.monotonic()
    with pytest.raises(DeadlineExceeded) as info:
        client.predict(big, steps=128, timeout=0.5)
    assert time.monotonic() - t0 < 0.5 + 0.25
    assert info.value.code == "deadline_exceeded" and info.value.attempts == 1
    # a timeout too short for any answer: raised on the client or by the server, one type
    with pytest.raises(DeadlineExceeded):
        client.predict(big, steps=128, timeout=0.002)
    assert client.predict({"p1": README_SCENE["p1"]}, timeout=30)["p1"].shape == (20, 12, 2)


class FakeRest(http.server.BaseHTTPRequestHandler):
    """GET /v1/models over keep-alive HTTP/1.1, recording the client's port per request."""

    protocol_version = "HTTP/1.1"
    peers: ClassVar[list[int]] = []

    def do_GET(self) -> None:
        self.peers.append(self.client_address[1])
        body = json.dumps({"models": []}).encode()
        self.send_response(200)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: Any) -> None:
        pass


@pytest.mark.parametrize("asynchronous", [False, True])
def test_one_connection_per_rest_client(asynchronous: bool) -> None:
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), FakeRest)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    FakeRest.peers.clear()
    try:
        url = f"http://127.0.0.1:{srv.server_address[1]}"
        c: Any = Blocking(AsyncClient(url=url)) if asynchronous else Client(url=url)
        for _ in range(5):
            assert c.models() == []
        c.close()
        if not asynchronous:
            with pytest.raises(RuntimeError, match="the client is closed"):
                c.models()
        c2 = Client(url=url)
        c2.models()
        c2.close()
    finally:
        srv.shutdown()
        srv.server_close()
    assert len(FakeRest.peers) == 6
    assert len(set(FakeRest.peers[:5])) == 1  # one kept-alive connection for five calls
    assert FakeRest.peers[5] != FakeRest.peers[0]  # another client, another connection


def test_many_concurrent_async_calls_share_one_client(server: Server) -> None:
    async def go(kw: dict[str, Any]) -> list[dict[Any, np.ndarray]]:
        async with AsyncClient(**kw, api_key=KEY, timeout=60) as c:
            return await asyncio.gather(
                *(c.predict({"p1": README_SCENE["p1"]}, seed=s, num_samples=4) for s in range(8))
            )

    rest = asyncio.run(go({"url": server.url}))
    grpc_ = asyncio.run(go({"grpc": server.grpc}))
    for a, b in zip(rest, grpc_, strict=True):
        assert np.array_equal(a["p1"], b["p1"])
    assert not np.array_equal(rest[0]["p1"], rest[1]["p1"])  # seeds differ


# --- retries: REST through httpx.MockTransport -------------------------------------------


def _answer(ids: list[str]) -> dict[str, Any]:
    return {
        "model": "m",
        "version": "v1",
        "steps": 2,
        "num_samples": 1,
        "dt": 0.4,
        "horizon": 1,
        "predictions": [{"id": i, "samples": [[[1.0, 2.0]]]} for i in ids],
    }


def _error(code: str, status: int, field: str | None = None, **headers: str) -> httpx.Response:
    body = {"error": {"code": code, "message": f"{code} here", "field": field}}
    return httpx.Response(status, json=body, headers=headers)


class Script:
    """A MockTransport handler answering from a list, recording each request's time."""

    def __init__(self, *answers: httpx.Response) -> None:
        self.answers = list(answers)
        self.requests: list[httpx.Request] = []
        self.times: list[float] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        self.times.append(time.monotonic())
        a = self.answers.pop(0) if len(self.answers) > 1 else self.answers[0]
        return httpx.Response(a.status_code, headers=a.headers, content=a.content)  # a fresh one

    def gaps(self) -> list[float]:
        return [b - a for a, b in zip(self.times, self.times[1:], strict=False)]


OK = httpx.Response(200, json=_answer(["a"]))
HIST = {"a": [[0.0, 0.0], [0.4, 0.0]]}
FAST = RetryPolicy(initial_backoff_s=0.05, multiplier=2.0, jitter=0.0, max_attempts=4)


def _mock_client(script: Script, asynchronous: bool, **kw: Any) -> Any:
    transport = httpx.MockTransport(script)
    if asynchronous:
        return Blocking(AsyncClient(url="http://svc", http_transport=transport, **kw))
    return Client(url="http://svc", http_transport=transport, **kw)


@pytest.mark.parametrize("asynchronous", [False, True])
def test_rest_retries_503_honouring_retry_after(asynchronous: bool) -> None:
    script = Script(_error("unavailable", 503, **{"Retry-After": "1"}), OK)
    c = _mock_client(script, asynchronous, retry=FAST)
    res = c.predict_full(HIST)
    c.close()
    assert res.samples["a"].shape == (1, 1, 2) and len(script.requests) == 2
    assert script.gaps()[0] >= 1.0  # the server's Retry-After, not the 50 ms backoff


@pytest.mark.parametrize("asynchronous", [False, True])
def test_rest_retries_429_with_exponential_backoff(asynchronous: bool) -> None:
    shed = _error("resource_exhausted", 429)
    script = Script(shed, shed, shed, OK)
    c = _mock_client(script, asynchronous, retry=FAST)
    assert list(c.predict(HIST)) == ["a"]
    c.close()
    gaps = script.gaps()
    assert len(gaps) == 3
    for gap, want in zip(gaps, (0.05, 0.1, 0.2), strict=True):
        assert want <= gap < want + 0.5, gaps


def test_jitter_and_bounds_of_the_policy() -> None:
    import random

    p = RetryPolicy(initial_backoff_s=0.1, multiplier=2.0, max_backoff_s=0.3, jitter=0.5)
    rng = random.Random(1)
    shed = ResourceExhausted("x")
    waits = [p.delay(shed, 3, 0.0, None, rng) for _ in range(200)]
    assert all(w is not None and 0.15 <= w <= 0.3 for w in waits)  # capped, then jittered
    assert len({round(w or 0, 6) for w in waits}) > 50  # spread: no thundering herd
    assert p.delay(shed, p.max_attempts, 0.0, None, rng) is None  # attempts bounded
    assert p.delay(shed, 1, 9.99, None, rng) is None  # total time bounded (max_elapsed_s)
    assert p.delay(shed, 1, 0.0, 0.01, rng) is None  # never past the call's timeout
    late = ResourceExhausted("x", retry_after=2.0)
    assert p.delay(late, 1, 0.0, None, rng) == 2.0  # Retry-After is a minimum
    assert p.delay(InvalidArgument("x"), 1, 0.0, None, rng) is None
    assert p.delay(DeadlineExceeded("x"), 1, 0.0, None, rng) is None
    assert Overloaded is ResourceExhausted


@pytest.mark.parametrize(
    ("answer", "error", "code"),
    [
        (_error("invalid_argument", 422, "agents[0].history"), InvalidArgument, "invalid_argument"),
        (_error("bad_request", 400, "X-Request-Timeout-Ms"), InvalidArgument, "bad_request"),
        (_error("not_found", 404, "model"), NotFound, "not_found"),
        (_error("deadline_exceeded", 504), DeadlineExceeded, "deadline_exceeded"),
        (httpx.Response(500, text="oops"), InternalError, "internal"),
    ],
)
def test_rest_does_not_retry_other_errors(
    answer: httpx.Response, error: type[CddmError], code: str
) -> None:
    script = Script(answer, OK)
    with _mock_client(script, False, retry=FAST) as c, pytest.raises(error) as info:
        c.predict(HIST)
    assert len(script.requests) == 1 and info.value.code == code
    assert info.value.http_status == answer.status_code
    if answer.status_code == 422:
        assert info.value.field == "agents[0].history" and info.value.agent_id == "a"


def test_rest_retries_are_bounded_in_attempts_and_time() -> None:
    script = Script(_error("unavailable", 503))
    with _mock_client(script, False, retry=FAST) as c, pytest.raises(Unavailable) as info:
        c.predict(HIST)
    assert len(script.requests) == FAST.max_attempts == info.value.attempts
    # a Retry-After longer than what is left: raised at once, not slept through
    script = Script(_error("resource_exhausted", 429, **{"Retry-After": "30"}), OK)
    t0 = time.monotonic()
    with _mock_client(script, False, retry=FAST) as c, pytest.raises(ResourceExhausted) as shed:
        c.predict(HIST, timeout=5)
    assert time.monotonic() - t0 < 1.0 and len(script.requests) == 1
    assert shed.value.retry_after == 30.0
    with _mock_client(Script(OK), False, retry=RetryPolicy.none()) as c:
        assert c.retry.max_attempts == 1


def test_rest_sends_the_key_the_deadline_and_json() -> None:
    script = Script(OK)
    with _mock_client(script, False, api_key="k" * 20, timeout=2.5) as c:
        c.predict(HIST, steps=2, num_samples=1, seed=3, model="m")
    req = script.requests[0]
    assert req.url.path == "/v1/predict" and req.headers["authorization"] == "Bearer " + "k" * 20
    assert 2000 <= int(req.headers["x-request-timeout-ms"]) <= 2500
    body = json.loads(req.content)
    assert body == {
        "agents": [{"id": "a", "history": [[0.0, 0.0], [0.4, 0.0]]}],
        "model": "m",
        "steps": 2,
        "num_samples": 1,
        "seed": 3,
    }
    script = Script(OK)
    with _mock_client(script, False, timeout=None) as c:
        c.predict(HIST)
    assert "x-request-timeout-ms" not in script.requests[0].headers


def test_a_malformed_answer_is_an_internal_error() -> None:
    bad = httpx.Response(200, json={**_answer(["a"]), "horizon": 3})  # 2 values, not 3 x 2
    with _mock_client(Script(bad), False) as c, pytest.raises(InternalError, match="values"):
        c.predict(HIST)


# --- retries: gRPC through a small fake server ------------------------------------------


class FakePredictor:
    """``cddm.v1.TrajectoryPredictor/Predict`` answering a scripted list of status codes
    (None: success), on a plain ``grpc.server``."""

    def __init__(self, script: list[tuple[grpc.StatusCode | None, str | None]]) -> None:
        self.script = script
        self.times: list[float] = []
        self.metadata: list[dict[str, str]] = []
        self.peers: list[str] = []
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
        handler = grpc.unary_unary_rpc_method_handler(
            self.predict,
            request_deserializer=_proto.PredictRequest.FromString,
            response_serializer=lambda m: m.SerializeToString(),
        )
        self.server.add_generic_rpc_handlers(
            (grpc.method_handlers_generic_handler(_proto.SERVICE, {"Predict": handler}),)
        )
        self.port = self.server.add_insecure_port("127.0.0.1:0")
        self.server.start()
        self.lock = threading.Lock()

    def predict(self, request: Any, context: grpc.ServicerContext) -> Any:
        with self.lock:
            self.times.append(time.monotonic())
            self.metadata.append(dict(context.invocation_metadata()))
            self.peers.append(context.peer())
            code, field = self.script.pop(0) if len(self.script) > 1 else self.script[0]
        if code is not None:
            if field:
                context.set_trailing_metadata((("field", field),))
            context.abort(code, f"{code.name} here")
        return _proto.PredictResponse(
            model="m",
            version="v1",
            steps=2,
            num_samples=1,
            dt=0.4,
            horizon=1,
            predictions=[{"id": a.id, "samples": [1.0, 2.0]} for a in request.agents],
        )

    def stop(self) -> None:
        self.server.stop(0)


@pytest.fixture
def fake_grpc() -> Iterator[Callable[..., FakePredictor]]:
    made: list[FakePredictor] = []

    def make_fake(*script: tuple[grpc.StatusCode | None, str | None]) -> FakePredictor:
        made.append(FakePredictor(list(script)))
        return made[-1]

    yield make_fake
    for f in made:
        f.stop()


@pytest.mark.parametrize("asynchronous", [False, True])
def test_grpc_retries_resource_exhausted_and_unavailable(
    fake_grpc: Callable[..., FakePredictor], asynchronous: bool
) -> None:
    fake = fake_grpc(
        (grpc.StatusCode.RESOURCE_EXHAUSTED, None),
        (grpc.StatusCode.UNAVAILABLE, None),
        (None, None),
    )
    target = f"127.0.0.1:{fake.port}"
    kw: dict[str, Any] = {"grpc": target, "retry": FAST, "api_key": "k" * 20, "timeout": 10}
    c: Any = Blocking(AsyncClient(**kw)) if asynchronous else Client(**kw)
    res = c.predict_full(HIST)
    c.close()
    assert res.samples["a"].shape == (1, 1, 2) and res.dt == 0.4
    assert len(fake.times) == 3
    gaps = [b - a for a, b in zip(fake.times, fake.times[1:], strict=False)]
    assert gaps[0] >= 0.05 and gaps[1] >= 0.1, gaps
    assert fake.metadata[0]["authorization"] == "Bearer " + "k" * 20
    assert len(set(fake.peers)) == 1  # every attempt on the client's one channel


def test_grpc_does_not_retry_invalid_argument_and_reads_the_field(
    fake_grpc: Callable[..., FakePredictor],
) -> None:
    fake = fake_grpc((grpc.StatusCode.INVALID_ARGUMENT, "agents[0].history"), (None, None))
    with Client(grpc=f"127.0.0.1:{fake.port}", retry=FAST) as c:
        with pytest.raises(InvalidArgument) as info:
            c.predict(HIST)
        assert len(fake.times) == 1
        assert info.value.field == "agents[0].history" and info.value.agent_id == "a"
        assert info.value.grpc_status == "INVALID_ARGUMENT" and info.value.attempts == 1
        assert list(c.predict(HIST)) == ["a"]  # the next call is answered


def test_grpc_message_size_limit_is_not_retried(fake_grpc: Callable[..., FakePredictor]) -> None:
    fake = fake_grpc((None, None))
    huge = {f"a{i}": np.zeros((8, 2)) for i in range(2000)}
    opts = [("grpc.max_send_message_length", 1024)]
    target = f"127.0.0.1:{fake.port}"
    with (
        Client(grpc=target, retry=FAST, grpc_options=opts) as c,
        pytest.raises(CddmError) as info,
    ):
        c.predict(huge)
    assert info.value.code == "payload_too_large" and info.value.attempts == 1
    assert fake.times == []
