"""The protocol-free core: validation -> registry lookup -> batcher ->
sampler -> response types. REST and gRPC only translate and delegate here."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from cddm.data.features import batch_from_positions
from service.batching import Batcher
from service.errors import ServiceError
from service.metrics import Metrics
from service.models import ModelStore
from service.schemas import ModelSummary, PredictRequest, PredictResult, Work
from service.settings import Settings
from service.validation import validate

log = logging.getLogger("cddm.service")


class DataPlane:
    def __init__(self, store: ModelStore, settings: Settings, metrics: Metrics) -> None:
        self.store, self.settings, self.metrics = store, settings, metrics
        # torch's intra-op thread count is per thread: set it in the worker too.
        self.executor = ThreadPoolExecutor(
            max_workers=1,
            thread_name_prefix="cddm-infer",
            initializer=torch.set_num_threads,
            initargs=(settings.torch_threads,),
        )
        self.batcher = Batcher(
            self._compute,
            self.executor,
            window_s=settings.batch_window_ms / 1000.0,
            max_agents=settings.max_batch_agents,
            queue_bound=settings.queue_bound,
            on_queue_change=metrics.queue_depth.set,
            on_batch=self._observe_batch,
        )
        self.draining = False
        self.inflight = 0

    @contextlib.contextmanager
    def tracking(self) -> Iterator[None]:
        """Count a request as in flight (the drain waits for these)."""
        self.inflight += 1
        self.metrics.inflight.inc()
        try:
            yield
        finally:
            self.inflight -= 1
            self.metrics.inflight.dec()

    def publish_model_info(self) -> None:
        for s in self.store.summaries():
            for steps, version in s.servable.items():
                self.metrics.model_info.labels(s.name, version, str(steps)).set(1)

    def steps_label(self, model: str, steps: object) -> str:
        """A bounded Prometheus label for a requested step count."""
        loaded = self.store.models.get(model)
        if steps in (None, 0):  # the default, labelled as the step count it resolves to
            return str(loaded.summary.default_steps) if loaded is not None else "default"
        return str(steps) if loaded is not None and steps in loaded.by_steps else "invalid"

    @property
    def ready(self) -> bool:
        return self.store.ready and not self.draining

    def models(self) -> list[ModelSummary]:
        return self.store.summaries()

    async def predict(self, req: PredictRequest) -> PredictResult:
        """Validate, queue and answer ``req``; every failure is a ServiceError."""
        try:
            return await self._predict(req)
        except ServiceError:
            raise
        except Exception as exc:  # a bug, never the client's input: log it, answer "internal"
            log.exception("predict failed")
            raise ServiceError("internal", f"internal error ({type(exc).__name__})") from exc

    async def _predict(self, req: PredictRequest) -> PredictResult:
        if not self.store.ready:
            raise ServiceError("unavailable", "models are still loading", retry_after_s=1.0)
        if self.draining:
            raise ServiceError("unavailable", "server is shutting down", retry_after_s=1.0)
        work = validate(req, self.store, self.settings)
        samples = await self.batcher.submit(work)
        s = self.store.get(work.model).summary
        return PredictResult(
            model=work.model,
            version=work.version,
            steps=work.steps,
            num_samples=work.num_samples,
            dt=s.dt,
            horizon=s.horizon,
            ids=work.target_ids,
            samples=samples,
        )

    def _observe_batch(self, works: list[Work], seconds: float) -> None:
        w0 = works[0]
        labels = (w0.model, str(w0.steps))
        now = time.monotonic()
        agents = sum(w.agents for w in works)
        self.metrics.inference_duration.labels(*labels).observe(seconds)
        self.metrics.batch_agents.labels(*labels).observe(agents)
        self.metrics.predicted_agents.labels(*labels).inc(agents)
        self.metrics.samples.labels(*labels).inc(agents * w0.num_samples)
        for w in works:
            waited = max(0.0, now - seconds - w.enqueued)
            self.metrics.queue_duration.labels(*labels).observe(waited)

    def _compute(self, works: list[Work]) -> list[np.ndarray]:
        """One sampler call for all target agents x samples of ``works`` (worker thread)."""
        w0 = works[0]
        _, plan = self.store.get(w0.model).by_steps[w0.steps]
        m = max(w.nbr.shape[1] for w in works)

        def pad(a: np.ndarray) -> np.ndarray:
            extra = m - a.shape[1]
            return (
                a
                if extra == 0
                else np.concatenate(
                    [a, np.zeros((a.shape[0], extra, *a.shape[2:]), a.dtype)], axis=1
                )
            )

        ego = torch.from_numpy(np.concatenate([w.ego for w in works]))
        ego_mask = torch.from_numpy(np.concatenate([w.ego_mask for w in works]))
        nbr = torch.from_numpy(np.concatenate([pad(w.nbr) for w in works]))
        nbr_mask = torch.from_numpy(np.concatenate([pad(w.nbr_mask) for w in works]))
        # Noise per request from its own seed, drawn here so that every torch op of
        # a request runs on the compute thread (none on the event loop's).
        horizon = plan.config.horizon
        noise = torch.cat(
            [
                torch.randn(
                    (w.agents, w.num_samples, horizon, 2),
                    generator=torch.Generator().manual_seed(w.seed),
                )
                for w in works
            ]
        )
        batch = batch_from_positions(ego, ego_mask, nbr, nbr_mask, dt=plan.config.dt)
        out = plan.sample(batch, steps=w0.steps, noise=noise)
        arr = np.ascontiguousarray(out.numpy(), dtype=np.float32)
        bounds = np.cumsum([0] + [w.agents for w in works])
        return [arr[bounds[i] : bounds[i + 1]] for i in range(len(works))]
