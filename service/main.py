"""One process, one event loop: REST (uvicorn) and gRPC (grpc.aio) over one
DataPlane, one copy of each model and one batch queue.

Start-up: both servers bind first (liveness answers at once), models load and
warm up off the loop one by one, then readiness turns true once the default
model is served (a model that fails to load is logged and left out).
SIGTERM/SIGINT: readiness goes false, new requests get 503 / UNAVAILABLE,
in-flight ones finish, and the process exits within ``drain_seconds``.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import importlib.util
import logging
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
import uvicorn
from prometheus_client import CollectorRegistry

from cddm.store.registry import Registry
from service.auth import ApiKeys
from service.dataplane import DataPlane
from service.grpc_server import build_server, set_serving
from service.metrics import Metrics
from service.models import ModelStore
from service.rest import asgi_app
from service.settings import Settings

log = logging.getLogger("cddm.service")
QUIET_S = 0.25  # seconds without a request before a draining server stops listening


@dataclass
class Running:
    """Handles of a started service (tests use the bound ports)."""

    plane: DataPlane
    http_port: int
    grpc_port: int
    stop: asyncio.Event


class _HTTPServer(uvicorn.Server):
    """uvicorn without its own signal capture: SIGTERM drives our drain instead."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


def build_plane(settings: Settings) -> DataPlane:
    torch.set_num_threads(settings.torch_threads)
    store = ModelStore(
        Registry(settings.registry),
        default_model=settings.default_model,
        sampler=settings.sampler,
    )
    return DataPlane(store, settings, Metrics(CollectorRegistry()))


async def serve(settings: Settings, started: asyncio.Future[Running] | None = None) -> None:
    plane = build_plane(settings)
    keys = ApiKeys.from_settings(settings)  # before binding: a bad keys file stops here
    app = asgi_app(
        plane,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_s=settings.body_timeout_s,
        keys=keys,
        protect_metrics=settings.auth_metrics,
        docs=settings.docs,
    )
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.http_port,
        lifespan="off",
        log_level="warning",
        access_log=False,
        # reset to what is left of the grace period when the drain ends (below)
        timeout_graceful_shutdown=max(1, int(settings.drain_seconds)),
        http=http_parser(settings),
        ssl_certfile=settings.tls_cert_file or None,  # HTTPS with a certificate
        ssl_keyfile=settings.tls_key_file or None,
    )
    http = _HTTPServer(config)
    grpc_server, grpc_port, health = build_server(
        plane, f"{settings.host}:{settings.grpc_port}", settings, keys
    )
    await set_serving(health, False)
    await grpc_server.start()
    http_task = asyncio.create_task(http.serve())
    while not http.started:
        if http_task.done():
            await http_task  # re-raise a bind failure
        await asyncio.sleep(0.01)
    http_port = http.servers[0].sockets[0].getsockname()[1]
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread
            loop.add_signal_handler(sig, stop.set)
    reloads: set[asyncio.Task[Any]] = set()

    def on_hup() -> None:  # SIGHUP: pick up the registry's changes
        task = asyncio.ensure_future(plane.reload())
        reloads.add(task)
        task.add_done_callback(reloads.discard)

    with contextlib.suppress(NotImplementedError, RuntimeError):
        loop.add_signal_handler(signal.SIGHUP, on_hup)
    if started is not None:
        started.set_result(Running(plane, http_port, grpc_port, stop))
    log.info(
        "listening: http %s, grpc %s; loading models from %s",
        http_port,
        grpc_port,
        settings.registry,
    )

    # Load and warm up on the compute thread itself (its torch thread settings, its caches).
    loading: asyncio.Future[None] = asyncio.ensure_future(
        loop.run_in_executor(plane.executor, plane.store.load_all)
    )
    stopping = asyncio.create_task(stop.wait())
    waiting: set[asyncio.Future[Any]] = {loading, stopping}
    await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
    if loading.done() and not stop.is_set():
        loading.result()  # re-raise a failure of the pass itself (one model's is recorded)
        plane.publish_model_info()
        freeze_heap()
        if plane.store.ready:
            await set_serving(health, True)
            log.info("ready: %s", sorted(plane.store.models))
        else:
            status = plane.store.status.get(settings.default_model)
            log.error(
                "not ready: default model %s is not served (%s); serving %s",
                settings.default_model,
                status.reason if status is not None else "not in the registry",
                sorted(plane.store.models),
            )
    await stopping
    log.info("draining (grace %.1f s)", settings.drain_seconds)
    plane.draining = True
    await set_serving(health, False)
    deadline = time.monotonic() + settings.drain_seconds
    # Wait for the requests in flight, and for the clients to go quiet: a request whose
    # bytes are on a connection the listener accepted but uvicorn has not read yet is
    # reset when the servers stop, so they stop only once nothing has arrived for
    # QUIET_S (clients that got their 503 have moved on), or when the grace period ends.
    while time.monotonic() < deadline and (
        plane.inflight > 0 or time.monotonic() - plane.last_request < QUIET_S
    ):
        await asyncio.sleep(0.02)
    plane.batcher.fail_all("server is shutting down")  # whatever the grace period left
    await grpc_server.stop(max(0.0, deadline - time.monotonic()))
    # uvicorn's own wait for open connections gets what is left of the grace period,
    # but at least 1 s: a request counts as done when its answer is computed, and
    # uvicorn still has to send it. Shutdown is bounded by drain_seconds + 1 s.
    config.timeout_graceful_shutdown = max(1.0, deadline - time.monotonic())  # type: ignore[assignment]
    http.should_exit = True
    await http_task
    plane.executor.shutdown(wait=False, cancel_futures=True)
    log.info("stopped")


def freeze_heap() -> None:
    """Move every object alive after start-up (torch, the models, the modules: about
    200,000) out of the garbage collector's reach. Without this each full collection
    walks them all: 10 collections of up to 88 ms in 8 s at saturation, the whole p99
    (92 ms against 28 ms frozen, wrk with 32 connections; docs/benchmarks.md)."""
    gc.collect()
    gc.freeze()


def http_parser(settings: Settings) -> str:
    """uvicorn's HTTP/1.1 implementation: httptools (C, llhttp) where installed, else h11."""
    if settings.http_parser != "auto":
        return settings.http_parser
    return "httptools" if importlib.util.find_spec("httptools") else "h11"


def loop_factory(settings: Settings) -> Callable[[], asyncio.AbstractEventLoop] | None:
    """uvloop's event loop (libuv) where installed, else asyncio's (None)."""
    want = settings.event_loop
    if want == "asyncio" or (want == "auto" and not importlib.util.find_spec("uvloop")):
        return None
    import uvloop

    return uvloop.new_event_loop


def run(settings: Settings | None = None) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    settings = settings or Settings()
    sys.setswitchinterval(settings.switch_interval_ms / 1000.0)
    factory = loop_factory(settings)
    log.info(
        "event loop %s, HTTP parser %s",
        "uvloop" if factory else "asyncio",
        http_parser(settings),
    )
    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(serve(settings))


if __name__ == "__main__":
    run()
