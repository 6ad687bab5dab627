"""The shipped registry keeps serving the same seeded answers.

``golden/shipped_answers.json`` was recorded from the shipped ``registry/`` with
``golden/request.json`` (three agents, one with a short history, N = 5,
seed 7) at K = 4 and K = 2 before the package layout changed; it may only be
re-recorded when the shipped registry itself is rebuilt. REST and gRPC must
both reproduce it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from cddm.model import fused
from service.proto import load
from tests.service.conftest import LiveService, settings_for

GOLDEN = Path(__file__).parent / "golden"
SHIPPED = Path(__file__).resolve().parents[2] / "registry"
REQUEST = json.loads((GOLDEN / "request.json").read_text())
ANSWERS = json.loads((GOLDEN / "shipped_answers.json").read_text())
# On the machine that recorded them the answers are bit for bit the same; another CPU
# (other kernels, other summation order) may differ in the last float32 digits of
# positions up to ~10 m. 0.1 mm still pins every sample.
ATOL_M = 1e-4
FUSED_BUILT = pytest.mark.skipif(not fused.available(), reason="cddm.model._fused not built")


SAMPLERS = ["torch", pytest.param("fused", marks=FUSED_BUILT)]


@pytest.fixture(scope="module", params=SAMPLERS)
def shipped(request: pytest.FixtureRequest) -> Iterator[LiveService]:
    """The shipped registry served by each sampler: the same answers on both paths."""
    svc = LiveService(settings_for(SHIPPED, default_model="pedestrian", sampler=request.param))
    svc.wait_ready()
    r = httpx.get(f"http://127.0.0.1:{svc.running.http_port}/v1/models", timeout=10)
    assert {m["sampler"] for m in r.json()["models"]} == {request.param}
    yield svc
    svc.stop()


def _samples(answer: dict) -> dict[str, np.ndarray]:
    return {p["id"]: np.asarray(p["samples"], np.float32) for p in answer["predictions"]}


@pytest.mark.parametrize("steps", ["4", "2"])
def test_rest_answer_is_pinned(shipped: LiveService, steps: str) -> None:
    r = httpx.post(
        f"http://127.0.0.1:{shipped.running.http_port}/v1/predict",
        json={**REQUEST, "steps": int(steps)},
        timeout=30,
    )
    assert r.status_code == 200, r.text
    got, want = r.json(), ANSWERS[steps]
    assert {k: got[k] for k in ("model", "version", "steps", "num_samples", "dt", "horizon")} == {
        k: want[k] for k in ("model", "version", "steps", "num_samples", "dt", "horizon")
    }
    g, w = _samples(got), _samples(want)
    assert list(g) == list(w) == ["p1", "p2", "p3"]
    for aid in w:
        assert g[aid].shape == (5, 12, 2)
        np.testing.assert_allclose(g[aid], w[aid], rtol=0, atol=ATOL_M)


@pytest.mark.parametrize("steps", ["4", "2"])
def test_grpc_answer_is_pinned(shipped: LiveService, steps: str) -> None:
    pb2, pb2_grpc = load()
    agents = [
        pb2.Agent(id=a["id"], history=[v for p in a["history"] for v in p])
        for a in REQUEST["agents"]
    ]
    req = pb2.PredictRequest(
        agents=agents, steps=int(steps), num_samples=REQUEST["num_samples"], seed=REQUEST["seed"]
    )
    with grpc.insecure_channel(f"127.0.0.1:{shipped.running.grpc_port}") as ch:
        res = pb2_grpc.TrajectoryPredictorStub(ch).Predict(req, timeout=30)
    want = ANSWERS[steps]
    assert res.version == want["version"]
    w = _samples(want)
    for p in res.predictions:
        got = np.asarray(p.samples, np.float32).reshape(5, 12, 2)
        np.testing.assert_allclose(got, w[p.id], rtol=0, atol=ATOL_M)
