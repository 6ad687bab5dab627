"""Dynamic batching, cost-based admission and large requests in pieces.

Requests for the same (model, steps, num_samples) are merged into one sampler call
until ``max_agents`` target agents or a short window, then split back. The window is
only waited when it can pay: a lane whose requests arrive further apart than the
window (a low rate) dispatches at once, and requests that arrive while a batch
computes are merged into the next one anyway. Compute runs on one worker thread
(the samplers release the GIL), so the event loop keeps accepting while a batch
computes.

A request's cost is agents x samples x steps. Its compute time is that times the
model's measured seconds per unit (a moving average over its sampler calls).

* Admission: a request is shed (429 / RESOURCE_EXHAUSTED with Retry-After) when the
  wait before its first turn would pass ``max_wait_s`` or its own deadline, or the
  queue holds ``queue_bound`` requests: admitted requests wait at most about a
  second, however hard the service is pushed.
* Pieces: a request estimated above ``chunk_above_s`` is computed a piece at a time
  (row groups x ranges of the K steps, each about ``chunk_s``), and goes to the back
  of its queue after each piece: requests behind it get their turn within one piece,
  and its deadline, its cancellation and its client's disconnect are checked between
  pieces. Smaller requests run whole (pieces cost a few percent in per-call overhead).

Seeded requests are computed in sampler calls of their own: batched matmuls on the
CPU are not bit-for-bit independent of the other rows, and a seed promises
identical samples whatever else is in flight (pieces are cut the same way each time).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.errors import ServiceError
from service.schemas import Piece, Work

Compute = Callable[[list[Work]], list[np.ndarray]]
ComputePiece = Callable[[Work, Piece], "np.ndarray | None"]

DEFAULT_SECONDS_PER_UNIT = 2e-5  # until a model's first sampler call is timed
RATE_WEIGHT = 0.2  # of the newest call in the moving average


@dataclass
class _Item:
    work: Work
    future: asyncio.Future[np.ndarray]
    pieces: deque[Piece] | None = None  # a large request, computed a piece at a time
    out: np.ndarray | None = None  # its answer, filled piece by piece
    turn_s: float = 0.0  # the estimated compute of its next turn (counted in the wait)
    remaining_s: float = 0.0  # the estimated compute it has left


@dataclass
class _Lane:
    items: deque[_Item] = field(default_factory=deque)
    task: asyncio.Task[None] | None = None
    last_arrival: float = float("-inf")
    gap: float = float("inf")  # seconds between the last two arrivals


def plan_pieces(work: Work, budget_units: float) -> list[Piece]:
    """Row groups x step ranges of about ``budget_units`` each (agents x samples x steps),
    in the order they must run (a row group's steps in order, then the next group)."""
    a, n, k = work.agents, work.num_samples, work.steps
    per_row = n * k
    if per_row <= budget_units:  # whole rows, all steps
        rows = max(1, int(budget_units // per_row))
        return [Piece(r, min(r + rows, a), 0, k) for r in range(0, a, rows)]
    # a few steps at a time, over enough rows to fill the sampler's 8-lane groups where
    # the budget allows (20 samples: 2 rows = 40 sequences, none of them padding)
    rows = 1
    while rows < a and (rows * n) % 8 and (rows + 1) * n <= budget_units:
        rows += 1
    span = max(1, int(budget_units // (rows * n)))
    return [
        Piece(r, min(r + rows, a), s, min(s + span, k))
        for r in range(0, a, rows)
        for s in range(0, k, span)
    ]


def _timed(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """``fn(*args)`` and its duration, measured on the compute thread itself (what the
    loop sees also holds the hand-offs and the loop's own latency under load)."""
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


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
        compute_piece: ComputePiece | None = None,
        max_wait_s: float = math.inf,
        chunk_s: float = 0.002,
        chunk_above_s: float = math.inf,
        on_queue_change: Callable[[int], None] | None = None,
        on_batch: Callable[[list[Work], float], None] | None = None,
        inline_s: float = 0.0,
        can_inline: Callable[[list[Work]], bool] | None = None,
    ) -> None:
        self.compute, self.compute_piece, self.executor = compute, compute_piece, executor
        self.window_s, self.max_agents, self.queue_bound = window_s, max_agents, queue_bound
        self.max_wait_s, self.chunk_s, self.chunk_above_s = max_wait_s, chunk_s, chunk_above_s
        self.on_queue_change, self.on_batch = on_queue_change, on_batch
        self.lanes: dict[tuple[str, str, int, int], _Lane] = {}
        self.queued = 0
        self.wait_s = 0.0  # the estimated compute of every queued request's next turn
        self.rates: dict[str, float] = {}  # seconds per unit, by model
        self.closed = False  # the drain period is over: nothing more is computed
        self.inline_s, self.can_inline = inline_s, can_inline
        self.busy = 0  # sampler calls handed to the executor and not yet back
        self.inlined = 0  # batches computed on the event loop (see _whole)

    def _changed(self, delta: int) -> None:
        self.queued += delta
        if self.on_queue_change is not None:
            self.on_queue_change(self.queued)

    def seconds_per_unit(self, model: str) -> float:
        return self.rates.get(model, DEFAULT_SECONDS_PER_UNIT)

    def _enqueue(self, lane: _Lane, item: _Item) -> None:
        rate = self.seconds_per_unit(item.work.model)
        if item.pieces:
            p = item.pieces[0]
            item.turn_s = rate * (p.stop_row - p.row) * item.work.num_samples * (p.stop - p.start)
        else:
            item.turn_s = rate * item.work.cost
        self.wait_s += item.turn_s
        lane.items.append(item)

    def _dequeued(self, item: _Item) -> None:
        self.wait_s = max(0.0, self.wait_s - item.turn_s)
        item.turn_s = 0.0

    def _shed(self, message: str, wait_s: float) -> ServiceError:
        return ServiceError("resource_exhausted", message, retry_after_s=max(1.0, wait_s))

    def check_admission(self) -> None:
        """Shed (ServiceError "resource_exhausted") when the queue is full or its work
        is past the wait budget, whatever the request: the front ends call this before
        they parse a body, so an overloaded server spends nothing on what it sheds."""
        if self.queued >= self.queue_bound:
            raise self._shed(f"queue full ({self.queue_bound} requests); retry shortly", 1.0)
        wait = self.wait_s
        if wait > self.max_wait_s:
            raise self._shed(
                f"the service is overloaded (about {wait:.1f} s of queued work); retry shortly",
                wait,
            )

    def _ahead(self, key: tuple[str, str, int, int], own: float) -> float:
        """The compute that would run before a new request of ``own`` seconds in lane
        ``key`` is done: the whole requests ahead of it in its lane (first come, first
        served), and of everything else as much as round robin lets pass meanwhile
        (``min(remaining, own)`` each: pieces share the thread turn by turn)."""
        total = 0.0
        for k, lane in self.lanes.items():
            for it in lane.items:
                if k == key and it.pieces is None:
                    total += it.remaining_s
                else:
                    total += min(it.remaining_s, own)
        return total

    async def submit(self, work: Work) -> np.ndarray:
        """Queue ``work``; returns its samples [A, N, P, 2] or raises ServiceError."""
        self.check_admission()
        now = time.monotonic()
        own = self.seconds_per_unit(work.model) * work.cost
        # by version too: a batch never mixes a reload's old and new weights
        key = (work.model, work.version, work.steps, work.num_samples)
        wait = self._ahead(key, own)
        if wait > self.max_wait_s:
            raise self._shed(
                f"the service is overloaded (about {wait:.1f} s of queued work ahead); "
                "retry shortly",
                wait,
            )
        if work.deadline is not None and now + own > work.deadline:
            raise ServiceError(
                "deadline_exceeded",
                f"the request needs about {own:.2f} s of compute, more than its deadline allows",
            )
        if work.deadline is not None and now + wait + own > work.deadline:
            raise self._shed(
                f"the request cannot be answered within its deadline (about {wait:.2f} s "
                f"queued ahead, {own:.2f} s of its own)",
                wait,
            )
        lane = self.lanes.get(key)
        if lane is None:
            lane = self.lanes[key] = _Lane()
        work.enqueued = now
        lane.gap, lane.last_arrival = work.enqueued - lane.last_arrival, work.enqueued
        fut: asyncio.Future[np.ndarray] = asyncio.get_running_loop().create_future()
        item = _Item(work, fut, remaining_s=own)
        if self.compute_piece is not None and own > self.chunk_above_s:
            budget = self.chunk_s / self.seconds_per_unit(work.model)
            item.pieces = deque(plan_pieces(work, budget))
        self._enqueue(lane, item)
        self._changed(+1)
        if lane.task is None or lane.task.done():
            lane.task = asyncio.create_task(self._drain(lane))
        try:
            if work.deadline is None:
                return await asyncio.shield(fut)
            # answer at the deadline even if compute is stuck behind a long batch
            return await asyncio.wait_for(
                asyncio.shield(fut), max(0.0, work.deadline - time.monotonic())
            )
        except TimeoutError:
            fut.cancel()  # _take skips it, or drops its remaining pieces
            raise ServiceError(
                "deadline_exceeded", "the request's deadline passed before its result"
            ) from None
        except asyncio.CancelledError:  # the caller went away (a cancelled gRPC call)
            fut.cancel()
            raise

    def fail_all(self, message: str) -> None:
        """Fail every queued request, and a large one between its pieces (used when the
        drain period ends)."""
        self.closed = True
        for lane in self.lanes.values():
            while lane.items:
                item = lane.items.popleft()
                self._dequeued(item)
                self._changed(-1)
                if not item.future.done():
                    item.future.set_exception(ServiceError("unavailable", message))

    def _gone(self, item: _Item, now: float) -> bool:
        """Whether ``item`` is no longer wanted: cancelled, past its deadline, or its
        client disconnected (then its future is settled here)."""
        if item.future.done():
            return True
        w = item.work
        if w.deadline is not None and now > w.deadline:
            item.future.set_exception(
                ServiceError("deadline_exceeded", "the request's deadline passed before compute")
            )
            return True
        if w.alive is not None and not w.alive():
            item.future.set_exception(ServiceError("cancelled", "the client went away"))
            return True
        return False

    def _take(self, lane: _Lane) -> list[_Item]:
        """The next batch: gone requests dropped, a seeded or pieced one goes alone."""
        batch: list[_Item] = []
        agents = 0
        now = time.monotonic()
        while lane.items:
            item = lane.items[0]
            if self._gone(item, now):
                lane.items.popleft()
                self._dequeued(item)
                self._changed(-1)
                continue
            if batch and (
                item.work.seeded
                or batch[0].work.seeded
                or item.pieces is not None
                or batch[0].pieces is not None
                or agents + item.work.agents > self.max_agents
            ):
                break
            lane.items.popleft()
            self._dequeued(item)
            batch.append(item)
            agents += item.work.agents
            if item.pieces is not None:  # counted as queued until its last piece
                break
            self._changed(-1)
        return batch

    async def _drain(self, lane: _Lane) -> None:
        while lane.items:
            pending = sum(i.work.agents for i in lane.items)
            head = lane.items[0]
            if (
                self.window_s > 0
                and lane.gap <= self.window_s  # companions are likely within the window
                and pending < self.max_agents
                and not head.work.seeded
                and head.pieces is None
            ):
                # The window counts from the oldest request's arrival: requests that
                # queued while the previous batch computed have waited already.
                wait = head.work.enqueued + self.window_s - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
            batch = self._take(lane)
            if not batch:
                continue
            if batch[0].pieces is not None:
                await self._piece(lane, batch[0])
            else:
                await self._whole(batch)

    def _timed(self, works: list[Work], units: int, seconds: float) -> None:
        model = works[0].model
        if units > 0:
            rate = seconds / units
            old = self.rates.get(model)
            self.rates[model] = rate if old is None else old + RATE_WEIGHT * (rate - old)
        if self.on_batch is not None:
            self.on_batch(works, seconds)

    def _inline(self, works: list[Work]) -> bool:
        """Whether to compute ``works`` on the event loop: the compute thread is idle,
        nothing else waits, and the batch is estimated short. Then the loop is blocked for
        at most ``inline_s`` (nothing could run meanwhile but other requests' parsing),
        and the request saves the two thread wake-ups of the hand-off."""
        if self.inline_s <= 0 or self.busy or self.queued:
            return False
        own = self.seconds_per_unit(works[0].model) * sum(w.cost for w in works)
        return own <= self.inline_s and (self.can_inline is None or self.can_inline(works))

    async def _whole(self, batch: list[_Item]) -> None:
        loop = asyncio.get_running_loop()
        works = [i.work for i in batch]
        try:
            if self._inline(works):
                self.inlined += 1
                outs, seconds = _timed(self.compute, works)
            else:
                self.busy += 1
                try:
                    outs, seconds = await loop.run_in_executor(
                        self.executor, _timed, self.compute, works
                    )
                finally:
                    self.busy -= 1
            self._timed(works, sum(w.cost for w in works), seconds)
            for i, out in zip(batch, outs, strict=True):
                if not i.future.done():
                    i.future.set_result(out)
        except BaseException as exc:  # never leave a caller hanging
            for i in batch:
                if not i.future.done():
                    i.future.set_exception(ServiceError("internal", f"inference failed: {exc}"))
            if not isinstance(exc, Exception):
                raise

    async def _piece(self, lane: _Lane, item: _Item) -> None:
        """One piece of a large request; back to the end of its queue if more remain."""
        assert item.pieces is not None and self.compute_piece is not None
        loop = asyncio.get_running_loop()
        piece = item.pieces.popleft()
        w = item.work
        self.busy += 1
        try:
            try:
                out, seconds = await loop.run_in_executor(
                    self.executor, _timed, self.compute_piece, w, piece
                )
            finally:
                self.busy -= 1
            units = (piece.stop_row - piece.row) * w.num_samples * (piece.stop - piece.start)
            self._timed([w], units, seconds)
            item.remaining_s = max(0.0, item.remaining_s - seconds)
            if out is not None:
                if item.out is None:
                    item.out = np.empty((w.agents, *out.shape[1:]), out.dtype)
                item.out[piece.row : piece.stop_row] = out
        except BaseException as exc:
            if not item.future.done():
                item.future.set_exception(ServiceError("internal", f"inference failed: {exc}"))
            self._changed(-1)
            if not isinstance(exc, Exception):
                raise
            return
        if item.pieces and self.closed and not item.future.done():
            item.future.set_exception(ServiceError("unavailable", "server is shutting down"))
        if item.pieces and not self._gone(item, time.monotonic()):
            self._enqueue(lane, item)  # round robin: whoever queued meanwhile goes first
            return
        self._changed(-1)
        w.pieces_state = None  # its noise and intermediate state
        if not item.future.done():
            if item.pieces:  # gone: a cancelled or late request's remaining pieces dropped
                return
            assert item.out is not None
            item.future.set_result(item.out)
