"""A pedestrian and a vehicle model served side by side: each answers by its own card
(dt, history, horizon, neighbour radius), and a history declared at another rate than
the model's is refused naming ``dt`` (REST, gRPC and the client), as is one that names
the vehicle model without saying its rate (taken at the default model's)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import torch

from cddm.client import Client, InvalidArgument
from cddm.data.features import Standardisation
from cddm.model.trajectory import TrajectoryModel
from cddm.store.card import Card
from cddm.store.registry import Registry
from cddm.training.config import model_config
from service.proto import load
from tests.conftest import TINY
from tests.service.conftest import LiveService, settings_for

pb2, pb2_grpc = load()
VEHICLE = {
    "dt": 0.5,
    "history": 8,
    "horizon": 6,
    "standardisation": Standardisation(17.0, 4.9, 1.4, 0.1, 5.0),
    "neighbour_radius": 40.0,
}


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveService]:
    root = tmp_path_factory.mktemp("two_models")
    reg = Registry(root)
    for name, data in (("ped", {}), ("veh", VEHICLE)):
        torch.manual_seed(1)
        model = TrajectoryModel(model_config(TINY, data)).eval()
        dataset = {"dataset": "nuscenes"} if name == "veh" else {}
        card = Card(role="student", steps=2, method="cpd", data=dataset)
        reg.publish(name, "r01-student-k2", model, card)
    svc = LiveService(settings_for(root))
    svc.wait_ready()
    yield svc
    svc.stop()


@pytest.fixture(scope="module")
def rest(live: LiveService) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=f"http://127.0.0.1:{live.running.http_port}", timeout=30) as c:
        yield c


def lane(x0: float, y0: float, v: float, dt: float, n: int = 8) -> list[list[float]]:
    return [[x0 + v * dt * k, y0] for k in range(n)]


def test_both_models_listed_with_their_own_contract(rest: httpx.Client) -> None:
    models = {m["name"]: m for m in rest.get("/v1/models").json()["models"]}
    assert (models["ped"]["dt"], models["ped"]["horizon"]) == (pytest.approx(0.4), 12)
    assert (models["veh"]["dt"], models["veh"]["horizon"]) == (pytest.approx(0.5), 6)
    # the terms each model's weights carry from its training data, from its card
    assert "CC BY-NC-SA 4.0" in models["veh"]["data_terms"]
    assert "non-commercial" in models["veh"]["data_terms"]
    assert (
        "ETH" in models["ped"]["data_terms"] and "non-commercial" not in models["ped"]["data_terms"]
    )


def test_the_data_terms_reach_grpc_and_the_client(live: LiveService) -> None:
    url = f"http://127.0.0.1:{live.running.http_port}"
    for target in ({"url": url}, {"grpc": f"127.0.0.1:{live.running.grpc_port}"}):
        with Client(**target) as client:
            terms = {m.name: m.data_terms for m in client.models()}
        assert "CC BY-NC-SA 4.0" in terms["veh"] and "ETH" in terms["ped"], target


def test_each_model_answers_by_its_card(rest: httpx.Client) -> None:
    car = {"id": "car", "history": lane(0, 0, 10.0, 0.5)}
    body = {"model": "veh", "agents": [car], "num_samples": 4, "seed": 3, "dt": 0.5}
    r = rest.post("/v1/predict", json=body)
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["horizon"] == 6 and got["dt"] == pytest.approx(0.5)
    samples = np.array(got["predictions"][0]["samples"])
    assert samples.shape == (4, 6, 2)
    ped = rest.post(
        "/v1/predict", json={"model": "ped", "agents": [car], "num_samples": 4, "dt": 0.4}
    )
    assert np.array(ped.json()["predictions"][0]["samples"]).shape == (4, 12, 2)


def test_the_neighbour_radius_is_the_models(rest: httpx.Client) -> None:
    """Another agent 20 m away is a neighbour for vehicles (40 m), not for pedestrians
    (3 m): it changes the seeded answer of the one and not of the other."""
    ego = {"id": "ego", "history": lane(0, 0, 8.0, 0.5)}
    far = {"id": "far", "history": lane(0, 20, 8.0, 0.5)}
    for model, changes, dt in (("veh", True, 0.5), ("ped", False, 0.4)):
        req = {"model": model, "num_samples": 3, "seed": 5, "targets": ["ego"], "dt": dt}
        alone = rest.post("/v1/predict", json={**req, "agents": [ego]}).json()
        beside = rest.post("/v1/predict", json={**req, "agents": [ego, far]}).json()
        same = alone["predictions"] == beside["predictions"]
        assert same is not changes, model


def test_a_history_of_another_rate_is_refused_naming_dt(
    live: LiveService, rest: httpx.Client
) -> None:
    walker = {"id": "p", "history": lane(0, 0, 1.2, 0.4)}
    r = rest.post("/v1/predict", json={"model": "veh", "agents": [walker], "dt": 0.4})
    assert r.status_code == 422
    err = r.json()["error"]
    assert err["field"] == "dt"
    assert "spaced 0.5 s" in err["message"] and "says 0.4 s" in err["message"]
    assert "ped" in err["message"]  # the model that takes that rate
    assert rest.post("/v1/predict", json={"agents": [walker], "dt": 0.4}).status_code == 200
    bad = rest.post("/v1/predict", json={"agents": [walker], "dt": "0.4"})
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "dt"
    with grpc.insecure_channel(f"127.0.0.1:{live.running.grpc_port}") as ch:
        stub = pb2_grpc.TrajectoryPredictorStub(ch)
        hist = [v for p in walker["history"] for v in p]
        req = pb2.PredictRequest(model="veh", dt=0.4, agents=[pb2.Agent(id="p", history=hist)])
        with pytest.raises(grpc.RpcError) as info:
            stub.Predict(req, timeout=10)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "spaced 0.5 s" in info.value.details()
        assert dict(info.value.trailing_metadata())["field"] == "dt"
        ok = stub.Predict(pb2.PredictRequest(model="veh", dt=0.5, agents=req.agents), timeout=10)
        assert ok.horizon == 6
    url = f"http://127.0.0.1:{live.running.http_port}"
    for target in ({"url": url}, {"grpc": f"127.0.0.1:{live.running.grpc_port}"}):
        with Client(**target) as client:
            with pytest.raises(InvalidArgument) as exc:
                client.predict({"p": walker["history"]}, model="veh", dt=0.4)
            assert exc.value.field == "dt"
            out = client.predict({"p": walker["history"]}, model="veh", dt=0.5, num_samples=2)
            assert out["p"].shape == (2, 6, 2)


def test_a_history_without_dt_is_taken_at_the_default_models_rate(
    live: LiveService, rest: httpx.Client
) -> None:
    """Pedestrian and vehicle histories are both 8 points: without ``dt`` nothing tells a
    pedestrian client's history (0.4 s apart) from a vehicle's, so a request without it
    is taken at the default model's rate (``ped`` here) and one that names ``veh``
    without it is refused, naming ``dt`` and the rate to say."""
    walker = {"id": "p", "history": lane(0, 0, 1.2, 0.4)}
    ok = rest.post("/v1/predict", json={"agents": [walker], "num_samples": 2})
    assert ok.status_code == 200 and ok.json()["model"] == "ped"
    assert rest.post("/v1/predict", json={"model": "ped", "agents": [walker]}).status_code == 200
    r = rest.post("/v1/predict", json={"model": "veh", "agents": [walker]})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == "dt"
    assert "spaced 0.5 s" in err["message"] and "send dt=0.5" in err["message"]
    assert "'ped'" in err["message"] and "0.4 s" in err["message"]
    with grpc.insecure_channel(f"127.0.0.1:{live.running.grpc_port}") as ch:
        stub = pb2_grpc.TrajectoryPredictorStub(ch)
        hist = [v for p in walker["history"] for v in p]
        req = pb2.PredictRequest(model="veh", agents=[pb2.Agent(id="p", history=hist)])
        with pytest.raises(grpc.RpcError) as info:
            stub.Predict(req, timeout=10)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert dict(info.value.trailing_metadata())["field"] == "dt"
    url = f"http://127.0.0.1:{live.running.http_port}"
    for target in ({"url": url}, {"grpc": f"127.0.0.1:{live.running.grpc_port}"}):
        with Client(**target) as client:
            with pytest.raises(InvalidArgument) as exc:
                client.predict({"p": walker["history"]}, model="veh")
            assert exc.value.field == "dt"
    # the V2 (KServe) protocol, through the same validation
    flat = [v for p in walker["history"] for v in p]
    tensor = {"name": "history", "datatype": "FP32", "shape": [1, 8, 2], "data": flat}
    v2 = rest.post("/v2/models/veh/infer", json={"inputs": [tensor]})
    assert v2.status_code == 400 and "dt" in v2.json()["error"], v2.text
    said = {"inputs": [tensor], "parameters": {"dt": 0.5, "num_samples": 2}}
    assert rest.post("/v2/models/veh/infer", json=said).status_code == 200


def test_the_default_models_rate_holds_while_it_is_down(tmp_path: Path) -> None:
    """The pedestrian default fails to load (its weights damaged): a vehicle request
    without dt is still refused, by the rate on the default's card, not accepted because
    the only model served is a vehicle model."""
    reg = Registry(tmp_path)
    for name, data in (("ped", {}), ("veh", VEHICLE)):
        torch.manual_seed(1)
        model = TrajectoryModel(model_config(TINY, data)).eval()
        reg.publish(name, "r01-student-k2", model, Card(role="student", steps=2, method="cpd"))
    weights = tmp_path / "ped" / "r01-student-k2" / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8] + b"\0" * 8)
    svc = LiveService(settings_for(tmp_path))
    try:
        t0 = time.monotonic()
        while not svc.running.plane.store.loaded:  # never ready: the default failed
            assert time.monotonic() - t0 < 30, "the load pass did not end"
            time.sleep(0.02)
        url = f"http://127.0.0.1:{svc.running.http_port}"
        with httpx.Client(base_url=url, timeout=30) as rest:
            store = svc.running.plane.store
            assert store.state("ped").value == "failed" and set(store.models) == {"veh"}
            car = {"id": "car", "history": lane(0, 0, 10.0, 0.5)}
            r = rest.post("/v1/predict", json={"model": "veh", "agents": [car]})
            assert r.status_code == 422 and r.json()["error"]["field"] == "dt", r.text
            assert "'ped' (0.4 s)" in r.json()["error"]["message"]
            ok = rest.post("/v1/predict", json={"model": "veh", "agents": [car], "dt": 0.5})
            assert ok.status_code == 200, ok.text
    finally:
        svc.stop()
