"""``Client`` and ``AsyncClient``: one interface over REST and gRPC."""

from __future__ import annotations

import asyncio
import logging
import random
import ssl
import time
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import numpy as np

from cddm.client._core import ModelInfo, Prediction, PreparedRequest, RetryPolicy, prepare
from cddm.client.errors import CddmError, DeadlineExceeded, with_agent

log = logging.getLogger("cddm.client")
T = TypeVar("T")
DEFAULT_TIMEOUT_S = 10.0


def _protocol(url: str | None, grpc: str | None, protocol: str | None) -> tuple[str, str, bool]:
    """(protocol, address, tls) from the constructor's arguments."""
    if url is not None and grpc is not None:
        raise ValueError("give url= (REST) or grpc= (gRPC), not both")
    if protocol not in (None, "rest", "grpc"):
        raise ValueError(f"protocol must be 'rest' or 'grpc', got {protocol!r}")
    if grpc is not None:
        if protocol == "rest":
            raise ValueError("grpc= names a gRPC address; use url= for REST")
        return "grpc", grpc, grpc.startswith("grpcs://")
    if url is None:
        raise ValueError("give the service's address: url='http://host:8000' or grpc='host:50051'")
    if url.startswith(("grpc://", "grpcs://")) or protocol == "grpc":
        return "grpc", url, url.startswith("grpcs://")
    return "rest", url, url.startswith("https://")


class _Base:
    def __init__(
        self,
        url: str | None,
        *,
        grpc: str | None,
        protocol: str | None,
        api_key: str | None,
        timeout: float | None,
        retry: RetryPolicy | None,
        send_deadline: bool,
        headers: Mapping[str, str] | None,
        tls: bool | None,
        ca_file: str | Path | None,
    ) -> None:
        self.protocol, self.address, tls_from_url = _protocol(url, grpc, protocol)
        self.timeout = timeout
        self.retry = retry if retry is not None else RetryPolicy()
        self._rng = random.Random()
        self._closed = False
        self._headers = dict(headers or {})
        if api_key is not None:
            if not api_key.strip():
                raise ValueError("api_key must not be empty")
            self._headers["authorization"] = f"Bearer {api_key.strip()}"
        self._send_deadline = send_deadline
        self._tls = bool(tls) if tls is not None else tls_from_url or ca_file is not None
        self._ca_file = None if ca_file is None else Path(ca_file)

    def _verify(self) -> Any:
        return True if self._ca_file is None else ssl.create_default_context(cafile=self._ca_file)

    def _root_certificates(self) -> bytes | None:
        return None if self._ca_file is None else self._ca_file.read_bytes()

    def _metadata(self) -> list[tuple[str, str]]:
        return [(k.lower(), v) for k, v in self._headers.items()]

    def _budget(self, timeout: float | None) -> float | None:
        t = self.timeout if timeout is None else timeout
        if t is not None and not t > 0:
            raise ValueError(f"timeout must be > 0 seconds, got {t!r}")
        return None if t is None else time.monotonic() + t

    def _next(
        self, exc: CddmError, attempt: int, start: float, deadline: float | None
    ) -> float | None:
        now = time.monotonic()
        wait = self.retry.delay(
            exc, attempt, now - start, None if deadline is None else deadline - now, self._rng
        )
        if wait is None:
            exc.attempts = attempt
        else:
            log.debug("attempt %d failed (%s); retrying in %.3f s", attempt, exc.code, wait)
        return wait

    @staticmethod
    def _prepare(histories: Mapping[Any, Any], **kw: Any) -> PreparedRequest:
        try:
            return prepare(histories, **kw)
        except CddmError as exc:
            exc.attempts = 0  # nothing was sent
            raise

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.protocol} {self.address})"


def _expired() -> DeadlineExceeded:
    return DeadlineExceeded("the call's timeout passed before an answer came back")


class Client(_Base):
    """A blocking client of the cddm prediction service, over REST or gRPC.

    ``Client(url="http://127.0.0.1:8000")`` speaks REST, ``Client(grpc="127.0.0.1:50051")``
    (or ``url="grpc://..."``, ``protocol="grpc"``) gRPC; the methods and answers are the
    same. One connection pool (REST) or channel (gRPC) per client, kept open until
    :meth:`close` (or the end of a ``with`` block), and safe to share between threads.

    ``api_key``: sent as ``Authorization: Bearer <key>`` (header or gRPC metadata).
    ``timeout``: the default time limit of a call in seconds, retries included (None: no
    limit); each attempt gets what is left, sent to the server too as
    ``X-Request-Timeout-Ms`` / the gRPC deadline (``send_deadline``), so a request that
    cannot be computed in time is dropped there. ``retry``: :class:`RetryPolicy` (shed
    and unavailable answers only; ``RetryPolicy.none()`` to turn it off). TLS: an
    ``https://`` URL, ``grpcs://`` or ``tls=True``; ``ca_file``: a PEM bundle to trust.
    ``http_transport`` (an ``httpx`` transport) and ``grpc_options`` (channel options)
    pass through to the underlying library.
    """

    def __init__(
        self,
        url: str | None = None,
        *,
        grpc: str | None = None,
        protocol: str | None = None,
        api_key: str | None = None,
        timeout: float | None = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        send_deadline: bool = True,
        headers: Mapping[str, str] | None = None,
        tls: bool | None = None,
        ca_file: str | Path | None = None,
        http_transport: Any = None,
        grpc_options: Sequence[tuple[str, Any]] = (),
    ) -> None:
        super().__init__(
            url,
            grpc=grpc,
            protocol=protocol,
            api_key=api_key,
            timeout=timeout,
            retry=retry,
            send_deadline=send_deadline,
            headers=headers,
            tls=tls,
            ca_file=ca_file,
        )
        self._transport: Any
        if self.protocol == "rest":
            from cddm.client._rest import RestTransport

            self._transport = RestTransport(
                self.address,
                headers=self._headers,
                send_deadline=send_deadline,
                verify=self._verify(),
                transport=http_transport,
            )
        else:
            from cddm.client._grpc import GrpcTransport

            self._transport = GrpcTransport(
                self.address,
                metadata=self._metadata(),
                tls=self._tls,
                root_certificates=self._root_certificates(),
                options=grpc_options,
            )

    def _call(self, op: Callable[[float | None], T], timeout: float | None) -> T:
        if self._closed:
            raise RuntimeError("the client is closed")
        deadline = self._budget(timeout)
        start = time.monotonic()
        attempt = 0
        while True:
            attempt += 1
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                expired = _expired()
                expired.attempts = attempt - 1
                raise expired
            try:
                return op(remaining)
            except CddmError as exc:
                wait = self._next(exc, attempt, start, deadline)
                if wait is None:
                    raise
            time.sleep(wait)

    def predict_full(
        self,
        histories: Mapping[Any, Any],
        *,
        steps: int | None = None,
        num_samples: int | None = None,
        seed: int | None = None,
        targets: Iterable[Any] | None = None,
        model: str | None = None,
        dt: float | None = None,
        timeout: float | None = None,
    ) -> Prediction:
        """:meth:`predict`'s samples with the answer's model, version, steps,
        num_samples, dt and horizon (:class:`Prediction`)."""
        req = self._prepare(
            histories,
            steps=steps,
            num_samples=num_samples,
            seed=seed,
            targets=targets,
            model=model,
            dt=dt,
        )
        try:
            return self._call(lambda remaining: self._transport.predict(req, remaining), timeout)
        except CddmError as exc:
            with_agent(exc, req.keys)
            raise

    def predict(
        self,
        histories: Mapping[Any, Any],
        *,
        steps: int | None = None,
        num_samples: int | None = None,
        seed: int | None = None,
        targets: Iterable[Any] | None = None,
        model: str | None = None,
        dt: float | None = None,
        timeout: float | None = None,
    ) -> dict[Any, np.ndarray]:
        """Sampled futures of each target agent.

        ``histories``: agent id (a string or an integer) -> its observed positions, a
        ``[T, 2]`` array or nested list in metres, oldest first, one point per model ``dt``
        (0.4 s), the last point now; 2 to the model's ``history`` points. Every agent is a
        neighbour of the others within the model's neighbour radius (3 m for
        pedestrians, 40 m for vehicles). ``targets``: the ids to predict (default:
        all). ``steps``: sampling steps (default: the model's); ``num_samples``: N (20);
        ``seed``: the same seed gives the same samples on either protocol; ``dt``: the
        histories' spacing in seconds, checked by the server against the model's (a
        vehicle model at 0.5 s refuses pedestrian histories at 0.4 s rather than misread
        them); None: the default model's rate is assumed, so a model of another rate
        refuses the request naming ``dt``.

        Returns id -> float32 ``[N, horizon, 2]`` future positions, in the histories'
        frame. Raises a :class:`~cddm.client.errors.CddmError` subclass.
        """
        return self.predict_full(
            histories,
            steps=steps,
            num_samples=num_samples,
            seed=seed,
            targets=targets,
            model=model,
            dt=dt,
            timeout=timeout,
        ).samples

    def models(self, *, timeout: float | None = None) -> list[ModelInfo]:
        """The served models, their step counts and versions."""
        return self._call(self._transport.models, timeout)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._transport.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class AsyncClient(_Base):
    """:class:`Client` for asyncio code: the same arguments, and the same methods as
    coroutines (``await client.predict(...)``); ``async with`` or ``await close()``.
    Over REST the timeout bounds the whole call (httpx's own applies per phase)."""

    def __init__(
        self,
        url: str | None = None,
        *,
        grpc: str | None = None,
        protocol: str | None = None,
        api_key: str | None = None,
        timeout: float | None = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        send_deadline: bool = True,
        headers: Mapping[str, str] | None = None,
        tls: bool | None = None,
        ca_file: str | Path | None = None,
        http_transport: Any = None,
        grpc_options: Sequence[tuple[str, Any]] = (),
    ) -> None:
        super().__init__(
            url,
            grpc=grpc,
            protocol=protocol,
            api_key=api_key,
            timeout=timeout,
            retry=retry,
            send_deadline=send_deadline,
            headers=headers,
            tls=tls,
            ca_file=ca_file,
        )
        self._transport: Any
        if self.protocol == "rest":
            from cddm.client._rest import AsyncRestTransport

            self._transport = AsyncRestTransport(
                self.address,
                headers=self._headers,
                send_deadline=send_deadline,
                verify=self._verify(),
                transport=http_transport,
            )
        else:
            from cddm.client._grpc import AsyncGrpcTransport

            self._transport = AsyncGrpcTransport(
                self.address,
                metadata=self._metadata(),
                tls=self._tls,
                root_certificates=self._root_certificates(),
                options=grpc_options,
            )

    async def _call(self, op: Callable[[float | None], Awaitable[T]], timeout: float | None) -> T:
        if self._closed:
            raise RuntimeError("the client is closed")
        deadline = self._budget(timeout)
        start = time.monotonic()
        attempt = 0
        while True:
            attempt += 1
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                expired = _expired()
                expired.attempts = attempt - 1
                raise expired
            try:
                return await op(remaining)
            except CddmError as exc:
                wait = self._next(exc, attempt, start, deadline)
                if wait is None:
                    raise
            await asyncio.sleep(wait)

    async def predict_full(
        self,
        histories: Mapping[Any, Any],
        *,
        steps: int | None = None,
        num_samples: int | None = None,
        seed: int | None = None,
        targets: Iterable[Any] | None = None,
        model: str | None = None,
        dt: float | None = None,
        timeout: float | None = None,
    ) -> Prediction:
        """:meth:`Client.predict_full`."""
        req = self._prepare(
            histories,
            steps=steps,
            num_samples=num_samples,
            seed=seed,
            targets=targets,
            model=model,
            dt=dt,
        )
        try:
            return await self._call(
                lambda remaining: self._transport.predict(req, remaining), timeout
            )
        except CddmError as exc:
            with_agent(exc, req.keys)
            raise

    async def predict(
        self,
        histories: Mapping[Any, Any],
        *,
        steps: int | None = None,
        num_samples: int | None = None,
        seed: int | None = None,
        targets: Iterable[Any] | None = None,
        model: str | None = None,
        dt: float | None = None,
        timeout: float | None = None,
    ) -> dict[Any, np.ndarray]:
        """:meth:`Client.predict`."""
        res = await self.predict_full(
            histories,
            steps=steps,
            num_samples=num_samples,
            seed=seed,
            targets=targets,
            model=model,
            dt=dt,
            timeout=timeout,
        )
        return res.samples

    async def models(self, *, timeout: float | None = None) -> list[ModelInfo]:
        """:meth:`Client.models`."""
        return await self._call(self._transport.models, timeout)

    async def close(self) -> None:
        if not self._closed:
            self._closed = True
            await self._transport.close()

    aclose = close

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()
