"""Strict REST inputs: JSON numbers only, no 0 or boolean for the counts, valid text,
bounded echoes, no encodings the service cannot read, and a body read timeout. Every
refusal is a 4xx inside the error envelope, naming the field where there is one."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.errors import SHOWN_CHARS, shown
from tests.service.conftest import LiveService, settings_for
from tests.service.test_rest import SCENE, walker

JSON = {"content-type": "application/json"}


@pytest.fixture(scope="module")
def strict(tiny_registry: Path) -> Iterator[LiveService]:
    svc = LiveService(settings_for(tiny_registry, body_timeout_s=0.5))
    svc.wait_ready()
    yield svc
    svc.stop()


@pytest.fixture(scope="module")
def client(strict: LiveService) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=f"http://127.0.0.1:{strict.running.http_port}", timeout=30) as c:
        yield c


def _one(history: object) -> dict:
    return {"agents": [{"id": "a", "history": history}]}


STRICT = [
    (_one([["1.5", 0.0], *walker(0, 0, 1, 0, n=7)]), "agents[0].history[0][0]"),
    (_one([[0.0, True], *walker(0, 0, 1, 0, n=7)]), "agents[0].history[0][1]"),
    (_one("0,0,1,1"), "agents[0].history"),
    ({"agents": SCENE, "num_samples": 0}, "num_samples"),
    ({"agents": SCENE, "num_samples": True}, "num_samples"),
    ({"agents": SCENE, "num_samples": 2.0}, "num_samples"),
    ({"agents": SCENE, "steps": 0}, "steps"),
    ({"agents": SCENE, "steps": False}, "steps"),
    ({"agents": SCENE, "seed": "7"}, "seed"),
]


@pytest.mark.parametrize(("body", "field"), STRICT)
def test_numbers_must_be_json_numbers_and_counts_positive(
    client: httpx.Client, body: dict, field: str
) -> None:
    r = client.post("/v1/predict", json=body)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_argument" and err["field"] == field


def test_integers_are_numbers_too(client: httpx.Client) -> None:
    hist = [[int(x), int(y)] for x, y in walker(0, 0, 5, 0)]
    r = client.post("/v1/predict", json={**_one(hist), "num_samples": 2})
    assert r.status_code == 200, r.text


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('{"agents": [{"id": "\\ud800", "history": %s}]}', "agents[0].id"),
        ('{"agents": [{"id": "a", "history": %s}], "targets": ["\\udfff"]}', "targets[0]"),
    ],
)
def test_a_lone_surrogate_is_a_422_not_a_500(client: httpx.Client, text: str, field: str) -> None:
    body = (text % walker(0, 0, 1, 0)).encode()
    # pydantic-core's parser (application/json) refuses the escape itself; FastAPI's
    # route (any other JSON type) parses it with the stdlib, and validation refuses it
    r = client.post("/v1/predict", content=body, headers=JSON)
    assert r.status_code == 422 and r.json()["error"]["field"] == "body", r.text
    r = client.post("/v1/predict", content=body, headers={"content-type": "application/x+json"})
    assert r.status_code == 422 and r.json()["error"]["field"] == field, r.text
    assert 'code="internal"' not in client.get("/metrics").text


def test_undecodable_bodies_get_the_envelope(client: httpx.Client) -> None:
    for body in (b"\xff\xfe{}", b"[" * 100_000 + b"]" * 100_000, b'{"agents": [}'):
        r = client.post("/v1/predict", content=body, headers=JSON)
        assert 400 <= r.status_code < 500, r.text
        assert r.json()["error"]["code"] == "invalid_argument"
    gz = client.post(
        "/v1/predict", content=b"\x1f\x8b\x08", headers={**JSON, "content-encoding": "gzip"}
    )
    assert gz.status_code == 415
    assert gz.json()["error"] == {
        "code": "unsupported_media_type",
        "message": "Content-Encoding 'gzip' is not supported: send the body uncompressed",
        "field": "Content-Encoding",
    }


def test_echoed_input_is_cut_short(client: httpx.Client) -> None:
    name = "m" * 1_000_000
    r = client.post("/v1/predict", json={"agents": SCENE, "model": name})
    assert r.status_code == 404
    assert len(r.content) < 1_000 and "mmm..." in r.json()["error"]["message"]
    r = client.post("/v1/predict", json={"agents": SCENE, "targets": ["t" * 5000]})
    assert r.status_code == 422 and len(r.json()["error"]["message"]) < 200
    assert len(shown("x" * 500)) == SHOWN_CHARS and shown("\ud800") == "'\\ud800'"


def test_a_body_that_never_arrives_times_out(strict: LiveService) -> None:
    with socket.create_connection(("127.0.0.1", strict.running.http_port), timeout=10) as s:
        s.sendall(
            b"POST /v1/predict HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
            b'Content-Length: 1000\r\n\r\n{"agents": ['
        )
        t0 = time.monotonic()
        reply = s.recv(65536)
        waited = time.monotonic() - t0
        while b"\r\n\r\n" not in reply or not reply.endswith(b"}"):
            more = s.recv(65536)
            if not more:
                break
            reply += more
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
    assert b'"request_timeout"' in reply and 0.3 < waited < 5.0
