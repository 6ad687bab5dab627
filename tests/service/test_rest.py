"""REST contract against a real uvicorn on an ephemeral port, and through ASGI."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.service.conftest import LiveService, settings_for


def walker(x0: float, y0: float, vx: float, vy: float, n: int = 8) -> list[list[float]]:
    return [[x0 + vx * 0.4 * k, y0 + vy * 0.4 * k] for k in range(n)]


SCENE = [
    {"id": "a", "history": walker(0, 0, 1.0, 0.0)},
    {"id": "b", "history": walker(1, 1, 0.8, 0.1)},
    {"id": "c", "history": walker(2, -1, -0.5, 0.5, n=3)},
]


@pytest.fixture(scope="module")
def client(live: LiveService):
    with httpx.Client(base_url=f"http://127.0.0.1:{live.running.http_port}", timeout=30) as c:
        yield c


def test_predict_shapes_and_defaults(client: httpx.Client) -> None:
    r = client.post("/v1/predict", json={"agents": SCENE})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model"] == "ped" and body["steps"] == 4 and body["version"] == "r01-student-k4"
    assert body["num_samples"] == 20 and body["horizon"] == 12 and body["dt"] == pytest.approx(0.4)
    assert [p["id"] for p in body["predictions"]] == ["a", "b", "c"]
    samples = np.array(body["predictions"][0]["samples"])
    assert samples.shape == (20, 12, 2) and np.isfinite(samples).all()
    # World frame: futures start near the agent's current position (8 m/s would be absurd).
    assert np.linalg.norm(samples[:, 0] - np.array(SCENE[0]["history"][-1]), axis=-1).max() < 4.0


def test_step_selection_targets_and_seed(client: httpx.Client) -> None:
    req = {"agents": SCENE, "steps": 2, "num_samples": 5, "seed": 7, "targets": ["b"]}
    a, b = client.post("/v1/predict", json=req).json(), client.post("/v1/predict", json=req).json()
    assert a["version"] == "r02-student-k2" and a["steps"] == 2
    assert [p["id"] for p in a["predictions"]] == ["b"]
    assert a["predictions"] == b["predictions"]  # bit for bit
    other = client.post("/v1/predict", json={**req, "seed": 8}).json()
    assert other["predictions"] != a["predictions"]


ERRORS = [
    ({"agents": []}, 422, "agents"),
    ({"agents": [{"id": "a", "history": [[0, 0]]}]}, 422, "agents[0].history"),
    ({"agents": [{"id": "a", "history": walker(0, 0, 1, 0, n=9)}]}, 422, "agents[0].history"),
    ({"agents": [{"id": "a", "history": [[0, 0], [1, 2, 3]]}]}, 422, "agents[0].history"),
    ({"agents": [SCENE[0], SCENE[0]]}, 422, "agents[1].id"),
    ({"agents": SCENE, "targets": ["zz"]}, 422, "targets[0]"),
    ({"agents": SCENE, "num_samples": 257}, 422, "num_samples"),
    ({"agents": SCENE, "num_samples": -1}, 422, "num_samples"),
    ({"agents": SCENE, "steps": 3}, 422, "steps"),
    ({"agents": SCENE, "model": "cars"}, 404, "model"),
    ({"agents": [{"id": 5, "history": walker(0, 0, 1, 0)}]}, 422, "agents[0].id"),
    ({"agents": "nope"}, 422, "agents"),
    ({}, 422, "agents"),
    (
        {"agents": [{"id": f"x{i}", "history": walker(i, 0, 1, 0)} for i in range(65)]},
        422,
        "agents",
    ),
    ({"agents": [{"id": "", "history": walker(0, 0, 1, 0)}]}, 422, "agents[0].id"),
    ({"agents": SCENE, "targets": ["a", "a"]}, 422, "targets[1]"),
    ({"agents": SCENE, "seed": -3}, 422, "seed"),
]


@pytest.mark.parametrize(("body", "status", "field"), ERRORS)
def test_bad_input_names_the_field(
    client: httpx.Client, body: dict, status: int, field: str
) -> None:
    r = client.post("/v1/predict", json=body)
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["field"] == field and err["message"]


def test_nan_inf_and_malformed_json(client: httpx.Client) -> None:
    hist = walker(0, 0, 1, 0)
    hist[3][1] = math.nan
    text = json.dumps({"agents": [{"id": "a", "history": hist}]})  # json writes NaN
    r = client.post("/v1/predict", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "agents[0].history"
    assert "NaN" in r.json()["error"]["message"]
    r = client.post(
        "/v1/predict", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422 and "error" in r.json()


def test_steps_message_lists_served_steps(client: httpx.Client) -> None:
    r = client.post("/v1/predict", json={"agents": SCENE, "steps": 8})
    assert "serves 4, 2" in r.json()["error"]["message"]


def test_body_limit_and_timeout_header(client: httpx.Client) -> None:
    big = b"{" + b" " * (1_048_576 + 10) + b"}"
    r = client.post("/v1/predict", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"
    r = client.post("/v1/predict", json={"agents": SCENE}, headers={"X-Request-Timeout-Ms": "x"})
    assert r.status_code == 400 and r.json()["error"]["field"] == "X-Request-Timeout-Ms"


def test_models_health_and_metrics(client: httpx.Client) -> None:
    models = client.get("/v1/models").json()["models"]
    assert models[0]["name"] == "ped"
    assert models[0]["servable"] == [
        {"steps": 4, "version": "r01-student-k4"},
        {"steps": 2, "version": "r02-student-k2"},
    ]
    assert models[0]["default_steps"] == 4 and models[0]["history"] == 8
    assert models[0]["metrics"] == {"val_min_ade": 0.5}
    assert client.get("/healthz").status_code == 200
    assert client.get("/readyz").json() == {"status": "ready"}
    client.post("/v1/predict", json={"agents": SCENE, "steps": 2})
    text = client.get("/metrics").text
    assert 'cddm_requests_total{code="ok",model="ped",protocol="rest",steps="2"}' in text
    assert "cddm_request_duration_seconds_bucket" in text
    assert 'cddm_model_info{model="ped",steps="4",version="r01-student-k4"} 1.0' in text
    assert 'cddm_requests_total{code="invalid_argument"' in text
    assert "cddm_batch_agents_bucket" in text and "cddm_queue_depth" in text


def test_batching_merges_concurrent_requests(live: LiveService) -> None:
    url = f"http://127.0.0.1:{live.running.http_port}"

    async def burst() -> list[dict]:
        async with httpx.AsyncClient(base_url=url, timeout=30) as c:
            reqs = [
                {
                    "agents": [
                        {"id": f"p{i}", "history": walker(i, 0, 1, 0)},
                        {"id": f"q{i}", "history": walker(i, 1, 1, 0)},
                    ],
                    "targets": [f"p{i}"],
                    "num_samples": 3,
                }
                for i in range(12)
            ]
            rs = await asyncio.gather(*(c.post("/v1/predict", json=r) for r in reqs))
            return [r.json() for r in rs]

    before = live.running.plane.metrics.batch_agents.labels("ped", "4")._sum.get()
    calls_before = _count(live)
    out = asyncio.run(burst())
    for i, body in enumerate(out):
        assert [p["id"] for p in body["predictions"]] == [f"p{i}"]  # each caller its own agent
        first = np.array(body["predictions"][0]["samples"])[:, 0]
        assert np.abs(first[:, 0] - (i + 2.8)).max() < 3.0  # near its own agent, not another's
    calls = _count(live) - calls_before
    agents = live.running.plane.metrics.batch_agents.labels("ped", "4")._sum.get() - before
    assert agents == 12 and calls < 12  # merged into fewer sampler calls


def _count(live: LiveService) -> float:
    for metric in live.running.plane.metrics.batch_agents.collect():
        for s in metric.samples:
            if s.name.endswith("_count") and s.labels == {"model": "ped", "steps": "4"}:
                return s.value
    return 0.0


def test_asgi_app_without_a_server(tiny_registry: Path) -> None:
    from service.main import build_plane
    from service.rest import asgi_app

    plane = build_plane(settings_for(tiny_registry))
    app = asgi_app(plane, max_body_bytes=1 << 20)

    async def go() -> tuple[int, int, int]:
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://t"
        ) as c:
            not_ready = (await c.post("/v1/predict", json={"agents": SCENE})).status_code
            ready_before = (await c.get("/readyz")).status_code
            plane.store.load_all(warmup=False)
            ok = (await c.post("/v1/predict", json={"agents": SCENE})).status_code
            return not_ready, ready_before, ok

    assert asyncio.run(go()) == (503, 503, 200)


def test_huge_coordinates_and_boolean_seed_are_rejected(client: httpx.Client) -> None:
    hist = walker(0, 0, 1, 0)
    hist[0][0] = 1e39  # finite in float64, inf in float32
    r = client.post("/v1/predict", json={"agents": [{"id": "a", "history": hist}]})
    assert r.status_code == 422 and r.json()["error"]["field"] == "agents[0].history"
    r = client.post("/v1/predict", json={"agents": SCENE, "seed": True})
    assert r.status_code == 422 and r.json()["error"]["field"] == "seed"


def test_chunked_body_over_the_limit_gives_413(client: httpx.Client) -> None:
    def chunks():
        yield b'{"agents": ['
        for _ in range(2000):
            yield b'{"id": "x", "history": [[0, 0], [1, 1]]},' * 20
        yield b"]}"

    r = client.post("/v1/predict", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"


def test_integer_beyond_float64_is_a_422_and_rejections_are_counted(
    client: httpx.Client, live: LiveService
) -> None:
    hist = walker(0, 0, 1, 0)
    hist[0][0] = 10**400  # valid JSON, no float64 holds it
    r = client.post("/v1/predict", json={"agents": [{"id": "a", "history": hist}]})
    assert r.status_code == 422 and r.json()["error"]["field"] == "agents[0].history"
    requests = live.running.plane.metrics.requests
    parse = requests.labels("rest", "unknown", "invalid", "invalid_argument")
    big = requests.labels("rest", "unknown", "invalid", "payload_too_large")
    before = (parse._value.get(), big._value.get())
    assert client.post("/v1/predict", json={"agents": "nope"}).status_code == 422
    assert client.post("/v1/predict", content=b"x" * 2_000_000).status_code == 413
    assert (parse._value.get(), big._value.get()) == (before[0] + 1, before[1] + 1)


def test_a_bug_gives_the_error_envelope_not_a_bare_500(
    client: httpx.Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.dataplane

    def broken(*_: object) -> None:
        raise RuntimeError("boom")

    monkeypatch.setattr(service.dataplane, "validate", broken)
    r = client.post("/v1/predict", json={"agents": SCENE})
    assert r.status_code == 500
    assert (
        r.json()["error"]["code"] == "internal" and "RuntimeError" in r.json()["error"]["message"]
    )


def test_json_with_a_charset_and_other_content_types(client: httpx.Client) -> None:
    """JSON bodies take the fast path (charset parameters too); other content types
    still get FastAPI's answer (a 422 naming the body), never a 500."""
    text = json.dumps({"agents": SCENE, "num_samples": 2, "seed": 1})
    a = client.post("/v1/predict", content=text, headers={"content-type": "application/json"})
    b = client.post(
        "/v1/predict", content=text, headers={"content-type": "application/json; charset=utf-8"}
    )
    assert a.status_code == b.status_code == 200 and a.json() == b.json()
    c = client.post("/v1/predict", content=text, headers={"content-type": "text/plain"})
    assert c.status_code == 422 and c.json()["error"]["field"] == "body"
