"""Hot reload: new versions picked up (admin call, SIGHUP), removed ones dropped,
nothing lost under load, in-flight requests on the version they started with."""

from __future__ import annotations

import shutil
import signal
import threading
import time
from pathlib import Path

import httpx
import pytest
import torch

from cddm.model.trajectory import TrajectoryModel
from cddm.store.card import Card
from cddm.store.registry import Registry
from cddm.training.config import model_config
from service.main import build_plane
from tests.conftest import TINY
from tests.service.conftest import LiveService, settings_for, start_process
from tests.service.test_rest import SCENE

KEY = "reload-key-0123456789"


def _copy_registry(src: Path, dst: Path) -> Registry:
    shutil.copytree(src, dst)
    return Registry(dst)


def _publish(reg: Registry, name: str, version: str, steps: int, seed: int) -> None:
    torch.manual_seed(seed)
    reg.publish(
        name, version, TrajectoryModel(model_config(TINY)).eval(), Card("student", steps, "cpd")
    )


def test_reload_picks_up_new_and_removed_versions(tiny_registry: Path, tmp_path: Path) -> None:
    reg = _copy_registry(tiny_registry, tmp_path / "reg")
    plane = build_plane(settings_for(reg.root))
    plane.store.load_all(warmup=False)
    assert plane.store.reload() == {}  # nothing changed: nothing reloaded
    _publish(reg, "ped", "r09-student-k2", 2, seed=9)
    _publish(reg, "car", "r01-student-k4", 4, seed=4)
    changes = plane.store.reload()
    assert changes == {"ped": "loaded", "car": "loaded"}
    assert plane.store.get("ped").summary.servable[2] == "r09-student-k2"
    shutil.rmtree(reg.root / "car")
    assert plane.store.reload() == {"car": "removed"} and "car" not in plane.store.models


def test_reload_under_load_loses_nothing(tiny_registry: Path, tmp_path: Path) -> None:
    reg = _copy_registry(tiny_registry, tmp_path / "reg")
    svc = LiveService(settings_for(reg.root, api_keys=KEY))
    try:
        svc.wait_ready()
        url = f"http://127.0.0.1:{svc.running.http_port}"
        auth = {"X-API-Key": KEY}
        stop = threading.Event()
        answers: list[tuple[int, str]] = []

        def load() -> None:
            with httpx.Client(base_url=url, timeout=30, headers=auth) as c:
                while not stop.is_set():
                    r = c.post("/v1/predict", json={"agents": SCENE, "steps": 2, "num_samples": 4})
                    answers.append((r.status_code, r.json().get("version", r.text[:100])))

        threads = [threading.Thread(target=load) for _ in range(4)]
        for t in threads:
            t.start()
        time.sleep(0.5)
        _publish(reg, "ped", "r09-student-k2", 2, seed=9)
        with httpx.Client(base_url=url, timeout=60) as c:
            assert c.post("/v1/admin/reload").status_code == 401  # admin needs the key
            r = c.post("/v1/admin/reload", headers=auth)
            assert r.status_code == 200 and r.json()["changes"] == {"ped": "loaded"}
        time.sleep(0.5)
        stop.set()
        for t in threads:
            t.join(30)
        assert answers and all(code == 200 for code, _ in answers), answers[:5]
        versions = [v for _, v in answers]
        assert versions[0] == "r02-student-k2" and versions[-1] == "r09-student-k2"
        switched = versions.index("r09-student-k2")
        # once the new version answered, the old one answers only what was validated before
        assert versions[switched:].count("r02-student-k2") <= len(threads)
    finally:
        svc.stop()


def test_admin_reload_is_refused_without_api_keys(live: LiveService) -> None:
    r = httpx.post(f"http://127.0.0.1:{live.running.http_port}/v1/admin/reload", timeout=30)
    assert r.status_code == 403 and r.json()["error"]["code"] == "permission_denied"


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="no SIGHUP here")
def test_sighup_reloads(tiny_registry: Path, tmp_path: Path) -> None:
    reg = _copy_registry(tiny_registry, tmp_path / "reg")
    proc, url = start_process(
        {"CDDM_REGISTRY": str(reg.root), "CDDM_DEFAULT_MODEL": "ped"}, ready=False
    )

    def k2() -> str | None:
        try:
            models = httpx.get(f"{url}/v1/models", timeout=2).json()["models"]
        except (httpx.HTTPError, ValueError, KeyError):
            return None
        if not models:  # still loading
            return None
        return {s["steps"]: s["version"] for s in models[0]["servable"]}.get(2)

    try:
        t0 = time.monotonic()
        while k2() is None:
            assert time.monotonic() - t0 < 60, "never ready"
            time.sleep(0.1)
        assert k2() == "r02-student-k2"
        _publish(reg, "ped", "r09-student-k2", 2, seed=9)
        proc.send_signal(signal.SIGHUP)
        t0 = time.monotonic()
        while k2() != "r09-student-k2":
            assert time.monotonic() - t0 < 30, "SIGHUP did not reload"
            time.sleep(0.1)
    finally:
        proc.terminate()
        proc.wait(30)
