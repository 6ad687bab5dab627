"""Property-based fuzzing of both protocols: whatever a client sends, the answer is a
2xx or a 4xx in the error envelope (REST), never a 5xx; a status other than UNKNOWN or
INTERNAL (gRPC).

Bounded for CI (``CDDM_FUZZ_EXAMPLES``, default 100 per test); the measured run of
issue 13 sets it to 1000 (docs/operations.md).
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.main import build_plane
from service.proto import load
from service.rest import asgi_app
from tests.service.conftest import LiveService, settings_for
from tests.service.test_rest import SCENE

pb2, pb2_grpc = load()
EXAMPLES = int(os.environ.get("CDDM_FUZZ_EXAMPLES", "100"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    database=None,
)
ERROR_CODES = {
    "invalid_argument", "bad_request", "not_found", "payload_too_large", "unauthenticated",
    "resource_exhausted", "unsupported_media_type", "request_timeout", "deadline_exceeded",
}  # fmt: skip


@pytest.fixture(scope="module")
def app(tiny_registry: Path) -> Any:
    # small limits so that fuzzed sizes reach them; the cost cap keeps cases quick
    plane = build_plane(settings_for(tiny_registry, max_request_cost=20_000, max_samples=64))
    plane.store.load_all(warmup=False)
    return asgi_app(plane, max_body_bytes=1 << 16)


def _post(app: Any, content: bytes, content_type: str = "application/json") -> httpx.Response:
    async def go() -> httpx.Response:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://t", timeout=30) as c:
            return await c.post(
                "/v1/predict", content=content, headers={"content-type": content_type}
            )

    return asyncio.run(go())


def _check(r: httpx.Response) -> None:
    assert r.status_code < 500, r.text[:300]
    if r.status_code >= 400:
        err = r.json()["error"]
        assert err["code"] in ERROR_CODES and err["message"], err


JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=10), children, max_size=6)
    ),
    max_leaves=40,
)
FIELDS = ("model", "steps", "num_samples", "seed", "agents", "targets")
NUMBER = (
    st.floats(allow_nan=True, allow_infinity=True)
    | st.integers(min_value=-(2**70), max_value=2**70)
    | JSON
)


@st.composite
def mutated(draw: st.DrawFn) -> dict[str, Any]:
    """A valid request with fields replaced, dropped or added, or points changed."""
    body: dict[str, Any] = {
        "agents": [{"id": a["id"], "history": [list(p) for p in a["history"]]} for a in SCENE],
        "num_samples": 3,
        "steps": 2,
    }
    for name in draw(st.lists(st.sampled_from(FIELDS), max_size=3)):
        if draw(st.booleans()):
            body[name] = draw(JSON)
        else:
            body.pop(name, None)
    agents = body.get("agents")
    if isinstance(agents, list) and agents and isinstance(agents[0], dict):
        hist = agents[0].get("history")
        if isinstance(hist, list) and hist and isinstance(hist[0], list) and hist[0]:
            hist[0][0] = draw(NUMBER)
        if draw(st.booleans()):
            agents[0]["id"] = draw(JSON | st.text(max_size=300))
    return body


def _dumps(body: Any) -> bytes:
    import json

    return json.dumps(body, allow_nan=True).encode()


@FUZZ
@given(body=mutated())
def test_rest_mutated_requests_never_give_a_5xx(app: Any, body: dict[str, Any]) -> None:
    _check(_post(app, _dumps(body)))


@FUZZ
@given(body=JSON)
def test_rest_any_json_never_gives_a_5xx(app: Any, body: Any) -> None:
    _check(_post(app, _dumps(body)))


@FUZZ
@given(
    raw=st.binary(max_size=300),
    content_type=st.sampled_from(["application/json", "text/plain", "application/x+json"]),
)
def test_rest_any_bytes_never_give_a_5xx(app: Any, raw: bytes, content_type: str) -> None:
    r = _post(app, raw, content_type)
    assert r.status_code < 500, r.text[:300]


def test_rest_openapi_cases_never_give_a_5xx(app: Any) -> None:
    """schemathesis: cases from the OpenAPI document, valid and invalid (in-process)."""
    import schemathesis
    from schemathesis import GenerationMode

    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    op = schema["/v1/predict"]["POST"]
    for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

        @FUZZ
        @given(case=op.as_strategy(generation_mode=mode))
        def run(case: Any) -> None:
            r = case.call()
            assert r.status_code < 500, r.text[:300]

        run()


# -- gRPC --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stub(tiny_registry: Path) -> Iterator[Any]:
    svc = LiveService(settings_for(tiny_registry, max_request_cost=20_000, max_samples=64))
    svc.wait_ready()
    with grpc.insecure_channel(f"127.0.0.1:{svc.running.grpc_port}") as ch:
        yield pb2_grpc.TrajectoryPredictorStub(ch), ch
    svc.stop()


FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
AGENT = st.builds(
    lambda i, h: pb2.Agent(id=i, history=h),
    st.text(max_size=12),
    st.lists(FLOAT | st.sampled_from([0.0, 1.0, 1e5, 1e6, -1e300]), max_size=40),
)
REQUEST = st.builds(
    lambda agents, steps, n, seed, targets, model: pb2.PredictRequest(
        agents=agents,
        steps=steps,
        num_samples=n,
        targets=targets,
        model=model,
        **({} if seed is None else {"seed": seed}),
    ),
    st.lists(AGENT, max_size=8),
    st.integers(min_value=0, max_value=2**32 - 1) | st.sampled_from([0, 2, 4, 3]),
    st.integers(min_value=0, max_value=2**32 - 1) | st.sampled_from([0, 1, 20, 65]),
    st.none() | st.integers(min_value=0, max_value=2**64 - 1),
    st.lists(st.text(max_size=4), max_size=3),
    st.sampled_from(["", "ped", "nope", "x" * 5000]),
)
BAD = {grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL}


@FUZZ
@given(req=REQUEST)
def test_grpc_any_request_never_unknown_or_internal(stub: Any, req: Any) -> None:
    s, _ = stub
    try:
        s.Predict(req, timeout=30)
    except grpc.RpcError as exc:
        assert exc.code() not in BAD, exc.details()
        assert len(exc.details() or "") < 1000  # no unbounded echo


@FUZZ
@given(raw=st.binary(max_size=300))
def test_grpc_any_bytes_never_unknown_or_internal(stub: Any, raw: bytes) -> None:
    _, ch = stub
    call = ch.unary_unary("/cddm.v1.TrajectoryPredictor/Predict")
    try:
        call(raw, timeout=30)
    except grpc.RpcError as exc:
        assert exc.code() not in BAD, exc.details()
