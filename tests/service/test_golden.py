"""The served registries keep serving the same seeded answers.

Each case is a registry model, a request and its pinned answers at K = 4 and 2,
recorded with ``python -m tools.golden`` (which serves the registry and posts the
request over REST) and re-recorded only when that registry itself is rebuilt:

* the shipped ``registry/``: ``pedestrian`` with ``golden/request.json`` (three
  agents, one with a short history, N = 5, seed 7; recorded before the package
  layout changed) and ``vehicle`` with ``golden/request_vehicle.json`` (the same at
  2 Hz, vehicle speeds);
* ``registry-benchmark/`` (issue 11 and 14's models, one per benchmark scene): every
  ``golden/benchmark/<model>.json`` there is, with the pedestrian request (nuScenes:
  the vehicle request); ``CDDM_REGISTRY=registry-benchmark cddm serve`` serves them.

REST and gRPC, on the PyTorch and the fused sampler, must all reproduce them.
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
ROOT = Path(__file__).resolve().parents[2]
PED, VEH = GOLDEN / "request.json", GOLDEN / "request_vehicle.json"
# (registry, model, request, pinned answers)
CASES = [
    ("registry", "pedestrian", PED, GOLDEN / "shipped_answers.json"),
    ("registry", "vehicle", VEH, GOLDEN / "vehicle_answers.json"),
] + [
    ("registry-benchmark", p.stem, VEH if p.stem == "nuscenes" else PED, p)
    for p in sorted((GOLDEN / "benchmark").glob("*.json"))
]
# On the machine that recorded them the answers are bit for bit the same; another CPU
# (other kernels, other summation order) may differ in the last float32 digits of
# positions up to ~100 m. 0.1 mm still pins every sample.
ATOL_M = 1e-4
FUSED_BUILT = pytest.mark.skipif(not fused.available(), reason="cddm.model._fused not built")
SAMPLERS = ["torch", pytest.param("fused", marks=FUSED_BUILT)]
HEAD = ("model", "version", "steps", "num_samples", "dt", "horizon")


@pytest.fixture(scope="module", params=SAMPLERS)
def sampler(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture(scope="module")
def services(sampler: str) -> Iterator[dict[str, LiveService]]:
    """Each registry the cases name, served by ``sampler`` (started once, when asked)."""
    running: dict[str, LiveService] = {}

    class Lazy(dict[str, LiveService]):
        def __missing__(self, registry: str) -> LiveService:
            root = ROOT / registry
            assert root.is_dir(), f"{registry}/ has pinned answers but is not in the repository"
            default = next(m for reg, m, _, _ in CASES if reg == registry)
            svc = LiveService(settings_for(root, default_model=default, sampler=sampler))
            svc.wait_ready()
            r = httpx.get(f"http://127.0.0.1:{svc.running.http_port}/v1/models", timeout=10)
            assert {m["sampler"] for m in r.json()["models"]} == {sampler}
            running[registry] = self[registry] = svc
            return svc

    yield Lazy()
    for svc in running.values():
        svc.stop()


def _samples(answer: dict) -> dict[str, np.ndarray]:
    return {p["id"]: np.asarray(p["samples"], np.float32) for p in answer["predictions"]}


def _cases() -> list[pytest.param]:
    out = []
    for registry, model, request, answers in CASES:
        for k in json.loads(answers.read_text()):
            out.append(pytest.param(registry, model, request, answers, k, id=f"{model}-k{k}"))
    return out


def _case(
    services: dict[str, LiveService], registry: str, request_file: Path, answers: Path, steps: str
) -> tuple[LiveService, dict, dict]:
    """The service of a case's registry, its request and its pinned answer at ``steps``."""
    request, want = json.loads(request_file.read_text()), json.loads(answers.read_text())[steps]
    return services[registry], request, want


@pytest.mark.parametrize(("registry", "model", "request_file", "answers", "steps"), _cases())
def test_rest_answer_is_pinned(
    services: dict[str, LiveService],
    registry: str,
    model: str,
    request_file: Path,
    answers: Path,
    steps: str,
) -> None:
    svc, request, want = _case(services, registry, request_file, answers, steps)
    r = httpx.post(
        f"http://127.0.0.1:{svc.running.http_port}/v1/predict",
        json={**request, "model": model, "steps": int(steps)},
        timeout=30,
    )
    assert r.status_code == 200, r.text
    got = r.json()
    assert {k: got[k] for k in HEAD} == {k: want[k] for k in HEAD}
    g, w = _samples(got), _samples(want)
    assert list(g) == list(w) == [a["id"] for a in request["agents"]]
    for aid in w:
        assert g[aid].shape == (request["num_samples"], want["horizon"], 2)
        np.testing.assert_allclose(g[aid], w[aid], rtol=0, atol=ATOL_M)


@pytest.mark.parametrize(("registry", "model", "request_file", "answers", "steps"), _cases())
def test_grpc_answer_is_pinned(
    services: dict[str, LiveService],
    registry: str,
    model: str,
    request_file: Path,
    answers: Path,
    steps: str,
) -> None:
    svc, request, want = _case(services, registry, request_file, answers, steps)
    pb2, pb2_grpc = load()
    agents = [
        pb2.Agent(id=a["id"], history=[v for p in a["history"] for v in p])
        for a in request["agents"]
    ]
    req = pb2.PredictRequest(
        model=model,
        agents=agents,
        steps=int(steps),
        num_samples=request["num_samples"],
        seed=request["seed"],
        dt=request.get("dt"),
    )
    with grpc.insecure_channel(f"127.0.0.1:{svc.running.grpc_port}") as ch:
        res = pb2_grpc.TrajectoryPredictorStub(ch).Predict(req, timeout=30)
    assert res.version == want["version"]
    w = _samples(want)
    shape = (request["num_samples"], want["horizon"], 2)
    assert [p.id for p in res.predictions] == list(w)
    for p in res.predictions:
        np.testing.assert_allclose(
            np.asarray(p.samples, np.float32).reshape(shape), w[p.id], rtol=0, atol=ATOL_M
        )
