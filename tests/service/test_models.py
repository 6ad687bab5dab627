"""Per-model lifecycle of the ModelStore and the request accounting of the DataPlane."""

from __future__ import annotations

import asyncio
import shutil
import threading
from pathlib import Path
from typing import Any

import httpx
import pytest

from cddm.store.registry import Registry
from service.errors import ServiceError
from service.main import build_plane
from service.models import ModelState, ModelStore
from service.rest import asgi_app
from service.schemas import PredictRequest
from tests.service.conftest import settings_for
from tests.service.test_rest import SCENE


@pytest.fixture()
def two_models(tiny_registry: Path, tmp_path: Path) -> Path:
    """``ped`` (good), ``broken`` (its student weights do not match their card) and
    ``teachers`` (no student version: nothing to serve)."""
    root = tmp_path / "registry"
    shutil.copytree(tiny_registry, root)
    shutil.copytree(root / "ped" / "r02-teacher-k2", root / "teachers" / "r02-teacher-k2")
    shutil.copytree(root / "ped", root / "broken")
    for weights in (root / "broken").glob("*-student-*/weights.safetensors"):
        data = bytearray(weights.read_bytes())
        data[-1] ^= 0xFF
        weights.write_bytes(bytes(data))
    return root


def _requests(plane: Any, *labels: str) -> float:
    return float(plane.metrics.requests.labels(*labels)._value.get())


def test_one_failing_model_does_not_stop_the_others(two_models: Path) -> None:
    store = ModelStore(Registry(two_models), default_model="ped")
    assert not store.ready
    with pytest.raises(ServiceError, match="models are still loading") as info:
        store.check_available("ped")
    assert info.value.code == "unavailable" and info.value.retry_after_s == 1.0
    store.load_all(warmup=False)
    assert store.ready and sorted(store.models) == ["ped"]
    assert store.state("ped") is ModelState.READY
    broken = store.status["broken"]
    assert broken.state is ModelState.FAILED and "sha256" in (broken.reason or "")
    with pytest.raises(ServiceError, match="'broken' failed to load") as info:
        store.check_available("broken")
    assert info.value.code == "unavailable"
    for name in ("nope", "teachers"):
        assert name not in store.status
        store.check_available(name)  # unknown after the pass: validation answers not_found
        with pytest.raises(ServiceError) as info:
            store.get(name)
        assert info.value.code == "not_found"


def test_a_failed_default_model_is_not_ready(two_models: Path) -> None:
    plane = build_plane(settings_for(two_models, default_model="broken"))
    plane.store.load_all(warmup=False)
    assert not plane.ready and plane.status == "failed"
    app = asgi_app(plane, max_body_bytes=1 << 20)

    async def go() -> tuple[httpx.Response, httpx.Response, httpx.Response, httpx.Response]:
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://t"
        ) as c:
            return (
                await c.get("/readyz"),
                await c.post("/v1/predict", json={"agents": SCENE}),
                await c.post("/v1/predict", json={"agents": SCENE, "model": "ped"}),
                await c.get("/v1/models"),
            )

    ready, default, ped, models = asyncio.run(go())
    assert ready.status_code == 503 and ready.json() == {"status": "failed"}
    assert default.status_code == 503 and "failed to load" in default.json()["error"]["message"]
    assert ped.status_code == 200  # the other model is served regardless
    assert [(m["name"], m["state"]) for m in models.json()["models"]] == [("ped", "ready")]


def test_a_missing_default_model_is_failed_not_loading_forever(tiny_registry: Path) -> None:
    plane = build_plane(settings_for(tiny_registry, default_model="typo"))
    assert plane.status == "loading"
    plane.store.load_all(warmup=False)
    assert not plane.ready and plane.status == "failed"


def test_reload_keeps_serving_the_old_versions_until_the_new_are_warm(tiny_registry: Path) -> None:
    store = ModelStore(Registry(tiny_registry), default_model="ped")
    store.load_all(warmup=False)
    old = store.get("ped")
    loading, release = threading.Event(), threading.Event()
    real = store.registry.load_servable

    def slow_load(name: str) -> Any:
        loading.set()
        release.wait(30)
        return real(name)

    store.registry.load_servable = slow_load  # type: ignore[method-assign]
    t = threading.Thread(target=store.load_model, args=("ped",), kwargs={"warmup": True})
    t.start()
    try:
        assert loading.wait(30)
        assert store.state("ped") is ModelState.LOADING
        assert store.get("ped") is old and store.ready  # still served while the new loads
        store.check_available("ped")
    finally:
        release.set()
        t.join(60)
    assert store.state("ped") is ModelState.READY and store.get("ped") is not old

    def failing(name: str) -> Any:
        raise RuntimeError("disk on fire")

    new = store.get("ped")
    store.registry.load_servable = failing  # type: ignore[method-assign]
    with pytest.raises(RuntimeError):
        store.load_model("ped")
    assert store.get("ped") is new and store.ready  # a failed reload drops nothing
    assert store.status["ped"].state is ModelState.FAILED
    assert "disk on fire" in (store.status["ped"].reason or "")


def test_the_core_counts_and_times_requests_by_protocol(tiny_registry: Path) -> None:
    plane = build_plane(settings_for(tiny_registry, batch_window_ms=0.0))
    plane.store.load_all(warmup=False)
    req = PredictRequest(agents=[(a["id"], a["history"]) for a in SCENE], steps=2)

    async def go() -> None:
        await plane.predict(req, protocol="grpc")
        with pytest.raises(ServiceError):
            await plane.predict(PredictRequest(agents=[], steps=2), protocol="grpc")
        with pytest.raises(ServiceError):
            await plane.predict(PredictRequest(agents=[], model="nope"), protocol="rest")

    asyncio.run(go())
    assert _requests(plane, "grpc", "ped", "2", "ok") == 1
    assert _requests(plane, "grpc", "ped", "2", "invalid_argument") == 1
    assert _requests(plane, "rest", "unknown", "default", "not_found") == 1
    duration = plane.metrics.request_duration.labels("grpc", "ped", "2")
    assert duration._sum.get() > 0
    plane.record_rejection("rest", "payload_too_large")
    plane.record_rejection("rest", "bad_request", PredictRequest(agents=[], steps=4))
    assert _requests(plane, "rest", "unknown", "invalid", "payload_too_large") == 1
    assert _requests(plane, "rest", "ped", "4", "bad_request") == 1
    assert plane.inflight == 0


def test_nothing_is_served_before_the_first_load_pass_ends(tiny_registry: Path) -> None:
    """The loading holds the one compute thread: a model already warm would still wait."""
    store = ModelStore(Registry(tiny_registry), default_model="ped")
    store.load_model("ped", warmup=False)  # warm, but the pass (load_all) is not over
    with pytest.raises(ServiceError, match="still loading") as info:
        store.check_available("ped")
    assert info.value.retry_after_s == 1.0
    store.load_all(warmup=False)
    store.check_available("ped")
