"""The protocol-free core: validation -> registry lookup -> batcher ->
sampler -> response types. REST and gRPC only translate and delegate here;
the core also counts and times every request (by protocol, model, steps and
outcome), including those a front end rejects before they get here."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cddm.data.features import Batch, Placement, batch_from_positions
from cddm.model.fused import FusedPlan
from cddm.model.inference import InferencePlan
from cddm.model.trajectory import ModelConfig
from service.batching import Batcher
from service.errors import ServiceError
from service.metrics import Metrics
from service.models import ModelStore
from service.schemas import ModelSummary, Piece, PredictRequest, PredictResult, Work
from service.settings import Settings
from service.validation import validate

log = logging.getLogger("cddm.service")


def work_positions(works: list[Work]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The positions and masks of ``works`` merged (neighbour slots padded to the
    largest request's): ego ``[A, T, 2]``, ego_mask, nbr ``[A, M, T, 2]``, nbr_mask."""
    if len(works) == 1:
        w = works[0]
        return w.ego, w.ego_mask, w.nbr, w.nbr_mask
    m = max(w.nbr.shape[1] for w in works)

    def pad(a: np.ndarray) -> np.ndarray:
        extra = m - a.shape[1]
        if extra == 0:
            return a
        return np.concatenate([a, np.zeros((a.shape[0], extra, *a.shape[2:]), a.dtype)], axis=1)

    return (
        np.concatenate([w.ego for w in works]),
        np.concatenate([w.ego_mask for w in works]),
        np.concatenate([pad(w.nbr) for w in works]),
        np.concatenate([pad(w.nbr_mask) for w in works]),
    )


def work_batch(works: list[Work], config: ModelConfig) -> Batch:
    """The encoder inputs of ``works`` merged into one batch (the PyTorch plan's), by
    the model's dt, history, horizon and standardisation."""
    return positions_batch(*work_positions(works), config)


def positions_batch(
    ego: np.ndarray,
    ego_mask: np.ndarray,
    nbr: np.ndarray,
    nbr_mask: np.ndarray,
    config: ModelConfig,
) -> Batch:
    return batch_from_positions(
        ego,
        ego_mask,
        nbr,
        nbr_mask,
        dt=config.dt,
        history=config.history,
        horizon=config.horizon,
        std=config.standardisation,
        frame=config.frame,
        cv_residual=config.cv_residual,
    )


@dataclass
class _PieceState:
    """A large request between its pieces (touched by the compute thread only)."""

    plan: InferencePlan
    noise: Tensor
    context: dict[int, tuple[Tensor, Placement]] = field(default_factory=dict)  # by first row
    state: dict[int, Tensor] = field(default_factory=dict)  # z after the last piece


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
            compute_piece=self._compute_piece,
            max_wait_s=settings.max_queue_wait_s,
            chunk_s=settings.chunk_ms / 1000.0,
            chunk_above_s=settings.chunk_above_ms / 1000.0,
            on_queue_change=metrics.queue_depth.set,
            on_batch=self._observe_batch,
            inline_s=settings.inline_max_ms / 1000.0,
            can_inline=self._native,
        )
        # reloads load and warm up beside the compute thread, never on it
        self.reloader = ThreadPoolExecutor(
            max_workers=1,
            thread_name_prefix="cddm-reload",
            initializer=torch.set_num_threads,
            initargs=(settings.torch_threads,),
        )
        self._reload_lock = asyncio.Lock()
        self.draining = False
        self.inflight = 0
        self.last_request = float("-inf")  # time.monotonic() of the latest predict call
        # the noise of unseeded requests: drawn by whoever runs the sampler call, the compute
        # thread or (Batcher._inline) the event loop while the compute thread is idle,
        # never both at once (Batcher.busy)
        self._stream = torch.Generator().manual_seed(int.from_bytes(os.urandom(8), "little"))
        # Metric children by label values (labels() takes a lock and checks per call).
        self._counted: dict[tuple[str, str, str, str], Any] = {}
        self._timed: dict[tuple[str, str, str], Any] = {}
        self._batch_children: dict[tuple[str, str], tuple[Any, ...]] = {}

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

    async def reload(self) -> dict[str, str]:
        """:meth:`ModelStore.reload` on a thread of its own (compute goes on meanwhile),
        one at a time; then the model gauges are published afresh."""
        async with self._reload_lock:
            loop = asyncio.get_running_loop()
            changes = await loop.run_in_executor(self.reloader, self.store.reload)
            self.metrics.model_info.clear()
            self.metrics.refused_versions.clear()
            self.publish_model_info()
        log.info("reload: %s", changes or "nothing changed")
        return changes

    def publish_model_info(self) -> None:
        for s in self.store.summaries():
            for steps, version in s.servable.items():
                self.metrics.model_info.labels(s.name, version, str(steps)).set(1)
        for model, versions in self.store.refused.items():
            for version in versions:
                self.metrics.refused_versions.labels(model, version).set(1)

    def steps_label(self, model: str, steps: object) -> str:
        """A bounded Prometheus label for a requested step count."""
        loaded = self.store.models.get(model)
        if steps in (None, 0):  # the default, labelled as the step count it resolves to
            return str(loaded.summary.default_steps) if loaded is not None else "default"
        return str(steps) if loaded is not None and steps in loaded.by_steps else "invalid"

    @property
    def ready(self) -> bool:
        return self.store.ready and not self.draining

    def admit(self) -> None:
        """The front ends' first check of a predict call, before any parsing: a draining
        server refuses it as unavailable (503 / UNAVAILABLE: go to another replica),
        whatever its load; else the batcher sheds it if overloaded (429 /
        RESOURCE_EXHAUSTED: retry here shortly)."""
        if self.draining:
            raise ServiceError("unavailable", "server is shutting down", retry_after_s=1.0)
        self.batcher.check_admission()

    @property
    def status(self) -> str:
        """/readyz says: ready, draining, loading, or failed (the load pass is over and the
        default model is not served: it failed to load, or the registry has no such model)."""
        if self.draining:
            return "draining"
        if self.store.ready:
            return "ready"
        return "failed" if self.store.loaded else "loading"

    def models(self) -> list[ModelSummary]:
        return self.store.summaries()

    # -- request accounting --------------------------------------------------
    def _count(self, protocol: str, model: str, steps: str, code: str) -> None:
        key = (protocol, model, steps, code)
        child = self._counted.get(key)
        if child is None:
            child = self._counted[key] = self.metrics.requests.labels(*key)
        child.inc()

    def _count_failure(self, protocol: str, req: PredictRequest, code: str) -> None:
        model = req.model or self.settings.default_model
        # a registry model (served, loading or failed) keeps its name; anything else is
        # "unknown", so a client cannot create label values
        known = model in self.store.models or model in self.store.status
        steps = self.steps_label(model, req.steps)
        self._count(protocol, model if known else "unknown", steps, code)

    def _count_success(self, protocol: str, res: PredictResult, seconds: float) -> None:
        key = (protocol, res.model, str(res.steps))
        self._count(*key, "ok")
        child = self._timed.get(key)
        if child is None:
            child = self._timed[key] = self.metrics.request_duration.labels(*key)
        child.observe(seconds)

    def record_rejection(self, protocol: str, code: str, req: PredictRequest | None = None) -> None:
        """Count a request a front end refused before it reached :meth:`predict`:
        without ``req`` (the body was too large or could not be parsed) as model
        "unknown", steps "invalid"; with it (e.g. a bad header) like a failed predict."""
        self.last_request = time.monotonic()
        if req is None:
            self._count(protocol, "unknown", "invalid", code)
        else:
            self._count_failure(protocol, req, code)

    # -- predict ---------------------------------------------------------------
    async def predict(
        self,
        req: PredictRequest,
        *,
        protocol: str,
        received: float | None = None,
        alive: Callable[[], bool] | None = None,
    ) -> PredictResult:
        """Validate, queue and answer ``req``; every failure is a ServiceError.

        Tracks it as in flight (the drain waits for it), counts it under
        ``protocol`` by outcome and, on success, times it from ``received``
        (``time.monotonic()`` at arrival; default: now).
        """
        t0 = time.monotonic() if received is None else received
        self.last_request = time.monotonic()
        try:
            with self.tracking():
                res = await self._predict(req, alive)
        except ServiceError as exc:
            self._count_failure(protocol, req, exc.code)
            raise
        except asyncio.CancelledError:  # the caller's task (a cancelled gRPC call)
            self._count_failure(protocol, req, "cancelled")
            raise
        except Exception as exc:  # a bug, never the client's input: log it, answer "internal"
            log.exception("predict failed")
            self._count_failure(protocol, req, "internal")
            raise ServiceError("internal", f"internal error ({type(exc).__name__})") from exc
        self._count_success(protocol, res, time.monotonic() - t0)
        return res

    async def _predict(
        self, req: PredictRequest, alive: Callable[[], bool] | None = None
    ) -> PredictResult:
        self.store.check_available(req.model or self.settings.default_model)
        if self.draining:  # (again: it may have begun while the body was read)
            raise ServiceError("unavailable", "server is shutting down", retry_after_s=1.0)
        work = validate(req, self.store, self.settings)
        work.alive = alive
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
        children = self._batch_children.get(labels)
        if children is None:
            m = self.metrics
            children = self._batch_children[labels] = tuple(
                metric.labels(*labels)
                for metric in (
                    m.inference_duration,
                    m.batch_agents,
                    m.predicted_agents,
                    m.samples,
                    m.queue_duration,
                )
            )
        inference, batch_agents, predicted, sampled, queued = children
        now = time.monotonic()
        agents = sum(w.agents for w in works)
        inference.observe(seconds)
        batch_agents.observe(agents)
        predicted.inc(agents)
        sampled.inc(agents * w0.num_samples)
        for w in works:
            queued.observe(max(0.0, now - seconds - w.enqueued))

    def _noise(self, works: list[Work], horizon: int) -> Tensor:
        """The noise ``[sum A, N, P, 2]`` of ``works``: a seeded request's from its seed
        alone, the others' in one draw from the service's stream (used by the compute thread,
        or by the event loop for a lone small batch while that thread is idle:
        Batcher._inline)."""
        n = works[0].num_samples
        if not any(w.seeded for w in works):
            shape = (sum(w.agents for w in works), n, horizon, 2)
            return torch.randn(shape, generator=self._stream)
        return torch.cat(
            [
                torch.randn(
                    (w.agents, n, horizon, 2),
                    generator=torch.Generator().manual_seed(w.seed)
                    if w.seed is not None
                    else self._stream,
                )
                for w in works
            ]
        )

    def _compute_piece(self, work: Work, piece: Piece) -> np.ndarray | None:
        """One piece of a large request (worker thread): its rows' positions once the
        piece reaches the last step, else None (the state is kept on the work). The
        request's plan, noise and encoder context are taken at its first piece, so it
        finishes on the version it started with."""
        st = work.pieces_state
        if st is None:
            plan = (
                work.plan
                if work.plan is not None
                else self.store.get(work.model).by_steps[work.steps][1]
            )
            st = work.pieces_state = _PieceState(plan, self._noise([work], plan.config.horizon))
        plan = st.plan
        rows = slice(piece.row, piece.stop_row)
        if piece.start == 0:
            if isinstance(plan, FusedPlan):
                cond = plan.context_positions(
                    work.ego[rows], work.ego_mask[rows], work.nbr[rows], work.nbr_mask[rows]
                )
            else:
                sub = positions_batch(
                    work.ego[rows],
                    work.ego_mask[rows],
                    work.nbr[rows],
                    work.nbr_mask[rows],
                    plan.config,
                )
                cond = plan.context(sub)
            st.context[piece.row] = cond
            z = st.noise[rows]
        else:
            z = st.state.pop(piece.row)
        cond_f, placement = st.context[piece.row]
        last = piece.stop == work.steps
        out = plan.advance(
            z,
            cond_f,
            steps=work.steps,
            start=piece.start,
            stop=piece.stop,
            placement=placement if last else None,
        )
        if not last:
            st.state[piece.row] = out
            return None
        del st.context[piece.row]
        return np.ascontiguousarray(out.numpy(), dtype=np.float32)

    def _native(self, works: list[Work]) -> bool:
        """Whether the batch runs on the native sampler, which needs no per-thread torch
        setting and so may run on the event loop (Batcher._inline)."""
        w0 = works[0]
        plan = w0.plan if w0.plan is not None else self.store.get(w0.model).by_steps[w0.steps][1]
        return isinstance(plan, FusedPlan)

    def _compute(self, works: list[Work]) -> list[np.ndarray]:
        """One sampler call for all target agents x samples of ``works`` (worker thread)."""
        w0 = works[0]
        # the version each request was validated against (one per batch: see the lanes)
        plan = w0.plan if w0.plan is not None else self.store.get(w0.model).by_steps[w0.steps][1]
        horizon = plan.config.horizon
        noise = self._noise(works, horizon)
        if isinstance(plan, FusedPlan):  # features computed natively from the positions
            ego, ego_mask, nbr, nbr_mask = work_positions(works)
            out = plan.sample_positions(ego, ego_mask, nbr, nbr_mask, steps=w0.steps, noise=noise)
        else:
            out = plan.sample(work_batch(works, plan.config), steps=w0.steps, noise=noise)
        arr = np.ascontiguousarray(out.numpy(), dtype=np.float32)
        bounds = np.cumsum([0] + [w.agents for w in works])
        return [arr[bounds[i] : bounds[i + 1]] for i in range(len(works))]
