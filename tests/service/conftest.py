"""A temporary registry of tiny models and a service running on ephemeral ports."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from cddm.model.trajectory import TrajectoryModel
from cddm.store.card import Card
from cddm.store.registry import Registry
from cddm.training.config import model_config
from service.main import Running, serve
from service.settings import Settings
from tests.conftest import TINY
from tools.serving import free_port, wait_ready


@pytest.fixture(scope="session")
def tiny_registry(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("registry")
    reg = Registry(root)
    for steps, seed in ((4, 1), (2, 2)):
        torch.manual_seed(seed)
        model = TrajectoryModel(model_config(TINY)).eval()
        reg.publish(
            "ped",
            f"r0{seed}-student-k{steps}",
            model,
            Card(
                role="student", steps=steps, method="cpd", round=seed, metrics={"val_min_ade": 0.5}
            ),
        )
    torch.manual_seed(3)
    reg.publish(
        "ped",
        "r02-teacher-k2",
        TrajectoryModel(model_config(TINY)).eval(),
        Card(role="teacher", steps=2, method="cpd", round=2),
    )
    return root


def settings_for(registry: Path, **kw: object) -> Settings:
    base = dict(
        registry=str(registry),
        host="127.0.0.1",
        http_port=0,
        grpc_port=0,
        default_model="ped",
        torch_threads=1,
        batch_window_ms=2.0,
        drain_seconds=2.0,
    )
    base.update(kw)
    return Settings(**base)  # type: ignore[arg-type]


class LiveService:
    """serve() on its own event loop in a thread; stopped at teardown."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.loop = asyncio.new_event_loop()
        self.started: asyncio.Future[Running] = self.loop.create_future()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        self.running = asyncio.run_coroutine_threadsafe(self._wait(), self.loop).result(30)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(serve(self.settings, self.started))

    async def _wait(self) -> Running:
        return await self.started

    def wait_ready(self, timeout: float = 30.0) -> None:

        t0 = time.monotonic()
        while not self.running.plane.ready:
            if time.monotonic() - t0 > timeout:
                raise TimeoutError("service did not become ready")
            time.sleep(0.02)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.running.stop.set)
        self.thread.join(15)


@pytest.fixture(scope="module")
def live(tiny_registry: Path) -> Iterator[LiveService]:
    svc = LiveService(settings_for(tiny_registry))
    svc.wait_ready()
    yield svc
    svc.stop()


def start_process(env: dict[str, str], *, ready: bool = True) -> tuple[subprocess.Popen, str]:
    """``python -m service.main`` in a process of its own on free ports, with ``env``
    (CDDM_* settings) over this environment; waits for /readyz unless ``ready`` is
    False. Returns the process (output piped) and its REST base URL."""
    http = free_port()
    full = {
        **os.environ,
        "CDDM_HOST": "127.0.0.1",
        "CDDM_HTTP_PORT": str(http),
        "CDDM_GRPC_PORT": str(free_port()),
        **env,
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.main"],
        env=full,
        cwd=Path(__file__).resolve().parents[2],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{http}"
    if ready and not wait_ready(url, proc, 60):
        proc.kill()
        raise AssertionError("service never became ready")
    return proc, url
