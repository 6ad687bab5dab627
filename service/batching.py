"""Dynamic batching: requests for the same (model, steps, num_samples) are
merged into one sampler call until ``max_agents`` target agents or a short
window, then split back. The window is only waited when it can pay: a lane
whose requests arrive further apart than the window (a low rate) dispatches at
once, and requests that arrive while a batch computes are merged into the
next one anyway. Compute runs on one worker thread (torch releases
the GIL), so the event loop keeps accepting while a batch computes.

Seeded requests are computed in sampler calls of their own: batched matmuls
on the CPU are not bit-for-bit independent of the other rows, and a seed
promises identical samples whatever else is in flight.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np

from service.errors import ServiceError
from service.schemas import Work

Compute = Callable[[list[Work]], list[np.ndarray]]


@dataclass
class _Item:
    work: Work
    future: asyncio.Future[np.ndarray]


@dataclass
class _Lane:
    items: deque[_Item] = field(default_factory=deque)
    task: asyncio.Task[None] | None = None
    last_arrival: float = float("-inf")
    gap: float = float("inf")  # seconds between the last two arrivals


class Batcher:
    """A bounded set of per-key queues drained by one compute executor."""

    def __init__(
        self,
        compute: Compute,
        executor: Executor,
        *,
        window_s: float,
        max_agents: int,
        queue_bound: int,
        on_queue_change: Callable[[int], None] | None = None,
        on_batch: Callable[[list[Work], float], None] | None = None,
    ) -> None:
        self.compute, self.executor = compute, executor
        self.window_s, self.max_agents, self.queue_bound = window_s, max_agents, queue_bound
        self.on_queue_change, self.on_batch = on_queue_change, on_batch
        self.lanes: dict[tuple[str, int, int], _Lane] = {}
        self.queued = 0

    def _changed(self, delta: int) -> None:
        self.queued += delta
        if self.on_queue_change is not None:
            self.on_queue_change(self.queued)

    async def submit(self, work: Work) -> np.ndarray:
        """Queue ``work``; returns its samples [A, N, P, 2] or raises ServiceError."""
        if self.queued >= self.queue_bound:
            raise ServiceError(
                "resource_exhausted",
                f"queue full ({self.queue_bound} requests); retry shortly",
                retry_after_s=1.0,
            )
        key = (work.model, work.steps, work.num_samples)
        lane = self.lanes.get(key)
        if lane is None:
            lane = self.lanes[key] = _Lane()
        work.enqueued = time.monotonic()
        lane.gap, lane.last_arrival = work.enqueued - lane.last_arrival, work.enqueued
        fut: asyncio.Future[np.ndarray] = asyncio.get_running_loop().create_future()
        lane.items.append(_Item(work, fut))
        self._changed(+1)
        if lane.task is None or lane.task.done():
            lane.task = asyncio.create_task(self._drain(lane))
        if work.deadline is None:
            return await fut
        try:  # answer at the deadline even if compute is stuck behind a long batch
            return await asyncio.wait_for(
                asyncio.shield(fut), max(0.0, work.deadline - time.monotonic())
            )
        except TimeoutError:
            fut.cancel()  # _take skips it if it is still queued
            raise ServiceError(
                "deadline_exceeded", "the request's deadline passed before its result"
            ) from None

    def fail_all(self, message: str) -> None:
        """Fail every queued request (used when the drain period ends)."""
        for lane in self.lanes.values():
            while lane.items:
                item = lane.items.popleft()
                self._changed(-1)
                if not item.future.done():
                    item.future.set_exception(ServiceError("unavailable", message))

    def _take(self, lane: _Lane) -> list[_Item]:
        """The next batch: expired requests fail, a seeded one goes alone."""
        batch: list[_Item] = []
        agents = 0
        now = time.monotonic()
        while lane.items:
            item = lane.items[0]
            if item.future.done():  # cancelled by its caller
                lane.items.popleft()
                self._changed(-1)
                continue
            if item.work.deadline is not None and now > item.work.deadline:
                lane.items.popleft()
                self._changed(-1)
                item.future.set_exception(
                    ServiceError(
                        "deadline_exceeded", "the request's deadline passed before compute"
                    )
                )
                continue
            if batch and (
                item.work.seeded
                or batch[0].work.seeded
                or agents + item.work.agents > self.max_agents
            ):
                break
            lane.items.popleft()
            self._changed(-1)
            batch.append(item)
            agents += item.work.agents
        return batch

    async def _drain(self, lane: _Lane) -> None:
        loop = asyncio.get_running_loop()
        while lane.items:
            pending = sum(i.work.agents for i in lane.items)
            if (
                self.window_s > 0
                and lane.gap <= self.window_s  # companions are likely within the window
                and pending < self.max_agents
                and not lane.items[0].work.seeded
            ):
                # The window counts from the oldest request's arrival: requests that
                # queued while the previous batch computed have waited already.
                wait = lane.items[0].work.enqueued + self.window_s - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
            batch = self._take(lane)
            if not batch:
                continue
            works = [i.work for i in batch]
            t0 = time.monotonic()
            try:
                outs = await loop.run_in_executor(self.executor, self.compute, works)
                if self.on_batch is not None:
                    self.on_batch(works, time.monotonic() - t0)
                for i, out in zip(batch, outs, strict=True):
                    if not i.future.done():
                        i.future.set_result(out)
            except BaseException as exc:  # never leave a caller hanging
                for i in batch:
                    if not i.future.done():
                        i.future.set_exception(ServiceError("internal", f"inference failed: {exc}"))
                if not isinstance(exc, Exception):
                    raise
