"""gRPC contract against a real grpc.aio server on an ephemeral port, with a
client built from the .proto."""

from __future__ import annotations

import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service.proto import load
from tests.service.conftest import LiveService
from tests.service.test_rest import SCENE, walker

pb2, pb2_grpc = load()


@pytest.fixture(scope="module")
def channel(live: LiveService):
    with grpc.insecure_channel(f"127.0.0.1:{live.running.grpc_port}") as ch:
        yield ch


def agents(scene=SCENE):
    return [pb2.Agent(id=a["id"], history=[v for p in a["history"] for v in p]) for a in scene]


def test_predict_defaults_and_shapes(channel) -> None:
    stub = pb2_grpc.TrajectoryPredictorStub(channel)
    res = stub.Predict(pb2.PredictRequest(agents=agents()), timeout=30)
    assert res.model == "ped" and res.steps == 4 and res.num_samples == 20 and res.horizon == 12
    assert [p.id for p in res.predictions] == ["a", "b", "c"]
    s = np.array(res.predictions[0].samples).reshape(20, 12, 2)
    assert np.isfinite(s).all()


def test_same_seed_same_samples_across_protocols(channel, live: LiveService) -> None:
    import httpx

    stub = pb2_grpc.TrajectoryPredictorStub(channel)
    req = pb2.PredictRequest(agents=agents(), steps=2, num_samples=4, seed=11, targets=["a"])
    g1, g2 = stub.Predict(req, timeout=30), stub.Predict(req, timeout=30)
    assert list(g1.predictions[0].samples) == list(g2.predictions[0].samples)
    rest = httpx.post(
        f"http://127.0.0.1:{live.running.http_port}/v1/predict",
        timeout=30,
        json={"agents": SCENE, "steps": 2, "num_samples": 4, "seed": 11, "targets": ["a"]},
    ).json()
    r = np.array(rest["predictions"][0]["samples"], dtype=np.float32).ravel()
    assert np.array_equal(r, np.array(g1.predictions[0].samples, dtype=np.float32))


@pytest.mark.parametrize(
    ("kwargs", "code", "field"),
    [
        ({"agents": []}, grpc.StatusCode.INVALID_ARGUMENT, "agents"),
        (
            {"agents": [pb2.Agent(id="a", history=[0, 0, 1])]},
            grpc.StatusCode.INVALID_ARGUMENT,
            "agents[0].history",
        ),
        (
            {"agents": [pb2.Agent(id="a", history=[0, 0, float("nan"), 1])]},
            grpc.StatusCode.INVALID_ARGUMENT,
            "agents[0].history",
        ),
        ({"targets": ["nobody"]}, grpc.StatusCode.INVALID_ARGUMENT, "targets[0]"),
        ({"num_samples": 1000}, grpc.StatusCode.INVALID_ARGUMENT, "num_samples"),
        ({"steps": 16}, grpc.StatusCode.INVALID_ARGUMENT, "steps"),
        ({"model": "cars"}, grpc.StatusCode.NOT_FOUND, "model"),
        (
            {
                "agents": [
                    pb2.Agent(id="a", history=[0, 0, 1, 1]),
                    pb2.Agent(id="a", history=[1, 1, 2, 2]),
                ]
            },
            grpc.StatusCode.INVALID_ARGUMENT,
            "agents[1].id",
        ),
        (
            {"agents": [pb2.Agent(id="", history=[0, 0, 1, 1])]},
            grpc.StatusCode.INVALID_ARGUMENT,
            "agents[0].id",
        ),
        (
            {"agents": [pb2.Agent(id="a", history=[0, 0])]},
            grpc.StatusCode.INVALID_ARGUMENT,
            "agents[0].history",
        ),
        (
            {"agents": [pb2.Agent(id=f"x{i}", history=[i, 0, i, 1]) for i in range(65)]},
            grpc.StatusCode.INVALID_ARGUMENT,
            "agents",
        ),
    ],
)
def test_errors(channel, kwargs, code, field) -> None:
    stub = pb2_grpc.TrajectoryPredictorStub(channel)
    req = pb2.PredictRequest(**({"agents": agents()} | kwargs))
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(req, timeout=30)
    assert info.value.code() == code
    assert dict(info.value.trailing_metadata() or ()).get("field") == field
    assert info.value.details()


def test_same_messages_as_rest(channel, live: LiveService) -> None:
    import httpx

    stub = pb2_grpc.TrajectoryPredictorStub(channel)
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(pb2.PredictRequest(agents=agents(), steps=16), timeout=30)
    rest = httpx.post(
        f"http://127.0.0.1:{live.running.http_port}/v1/predict",
        timeout=30,
        json={"agents": SCENE, "steps": 16},
    ).json()
    assert info.value.details() == rest["error"]["message"]


def test_list_models_health_reflection(channel) -> None:
    stub = pb2_grpc.TrajectoryPredictorStub(channel)
    models = stub.ListModels(pb2.ListModelsRequest(), timeout=30).models
    assert models[0].name == "ped" and models[0].default_steps == 4
    assert [(s.steps, s.version) for s in models[0].servable] == [
        (4, "r01-student-k4"),
        (2, "r02-student-k2"),
    ]
    health = health_pb2_grpc.HealthStub(channel)
    for name in ("", "cddm.v1.TrajectoryPredictor"):
        resp = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=10)
        assert resp.status == health_pb2.HealthCheckResponse.SERVING
    refl = reflection_pb2_grpc.ServerReflectionStub(channel)
    out = list(
        refl.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=10
        )
    )
    names = {s.name for s in out[0].list_services_response.service}
    assert "cddm.v1.TrajectoryPredictor" in names and "grpc.health.v1.Health" in names


def test_deadline_is_honoured(channel) -> None:
    stub = pb2_grpc.TrajectoryPredictorStub(channel)
    big = [
        pb2.Agent(id=f"x{i}", history=[v for p in walker(i, 0, 1, 0) for v in p]) for i in range(64)
    ]
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(pb2.PredictRequest(agents=big, num_samples=256, steps=4), timeout=0.001)
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED


def test_unavailable_before_ready_and_while_draining(tiny_registry, monkeypatch) -> None:
    import threading

    from service.models import ModelStore
    from tests.service.conftest import settings_for

    gate = threading.Event()
    real = ModelStore.load_all

    def held(self, **kw):
        gate.wait(30)
        return real(self, **kw)

    monkeypatch.setattr(ModelStore, "load_all", held)
    svc = LiveService(settings_for(tiny_registry))
    try:
        with grpc.insecure_channel(f"127.0.0.1:{svc.running.grpc_port}") as ch:
            stub, health = pb2_grpc.TrajectoryPredictorStub(ch), health_pb2_grpc.HealthStub(ch)
            check = health_pb2.HealthCheckRequest(service="")
            with pytest.raises(grpc.RpcError) as info:
                stub.Predict(pb2.PredictRequest(agents=agents()), timeout=10)
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE
            assert (
                health.Check(check, timeout=5).status == health_pb2.HealthCheckResponse.NOT_SERVING
            )
            gate.set()
            svc.wait_ready()
            deadline = time.monotonic() + 10
            while health.Check(check, timeout=5).status != health_pb2.HealthCheckResponse.SERVING:
                assert time.monotonic() < deadline
            assert stub.Predict(pb2.PredictRequest(agents=agents()), timeout=30).predictions
            svc.running.plane.draining = True  # what SIGTERM sets first
            with pytest.raises(grpc.RpcError) as info:
                stub.Predict(pb2.PredictRequest(agents=agents()), timeout=10)
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE
            assert "shutting down" in info.value.details()
    finally:
        gate.set()
        svc.stop()


def test_undecodable_messages_are_invalid_argument_and_counted(channel, live, caplog) -> None:
    raw = channel.unary_unary("/cddm.v1.TrajectoryPredictor/Predict")  # bytes in, bytes out

    def rejected() -> float:
        c = live.running.plane.metrics.requests
        return c.labels("grpc", "unknown", "invalid", "invalid_argument")._value.get()

    before = rejected()
    with caplog.at_level("WARNING", logger="cddm.service"):
        for _ in range(3):
            with pytest.raises(grpc.RpcError) as info:
                raw(b"\xff\xff\xff\xff", timeout=10)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "not a cddm.v1.PredictRequest" in info.value.details()
    assert rejected() - before == 3
    # logged once per interval, not once per message
    assert sum("undecodable" in r.getMessage() for r in caplog.records) <= 1


def test_the_port_is_not_shared_and_messages_are_bounded(channel, live) -> None:
    import asyncio

    from service.grpc_server import build_server

    async def second() -> None:  # grpc.aio servers are made inside an event loop
        build_server(live.running.plane, f"127.0.0.1:{live.running.grpc_port}")

    with pytest.raises(RuntimeError, match="could not bind gRPC"):
        asyncio.run(second())
    stub = pb2_grpc.TrajectoryPredictorStub(channel)
    huge = pb2.PredictRequest(agents=[pb2.Agent(id="a", history=[0.0] * 1_200_000)])
    assert huge.ByteSize() > live.settings.grpc_max_receive_bytes
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(huge, timeout=30)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert stub.Predict(pb2.PredictRequest(agents=agents()), timeout=30).predictions


def test_the_direct_encoding_is_the_protobuf_message() -> None:
    from service.grpc_server import encode_response
    from service.schemas import PredictResult

    rng = np.random.default_rng(0)
    for agents, n in ((1, 20), (3, 1), (64, 20), (2, 300)):  # lengths past one varint byte
        samples = rng.normal(0, 50, (agents, n, 12, 2)).astype(np.float32)
        ids = [f"agent-{i}" * (i % 3 + 1) for i in range(agents)]
        res = PredictResult("ped", "r02-student-k2", 2, n, 0.4, 12, ids, samples)
        want = pb2.PredictResponse(
            model="ped", version="r02-student-k2", steps=2, num_samples=n, dt=0.4, horizon=12,
            predictions=[
                pb2.Prediction(id=i, samples=s.ravel().tolist())
                for i, s in zip(ids, samples, strict=True)
            ],
        )  # fmt: skip
        got = pb2.PredictResponse.FromString(encode_response(res))
        assert got == want
