"""REST transport: ``POST /v1/predict`` and ``GET /v1/models`` over one httpx
connection pool (``httpx.Client`` or ``httpx.AsyncClient``) per client object."""

from __future__ import annotations

import asyncio
from typing import Any

import httpx

from cddm.client._core import (
    ModelInfo,
    Prediction,
    PreparedRequest,
    bad_answer,
    models_from_json,
    prediction_from_json,
    timeout_ms,
)
from cddm.client.errors import CddmError, ConnectionFailed, DeadlineExceeded, from_http

TIMEOUT_HEADER = "X-Request-Timeout-Ms"
_JSON = {"content-type": "application/json", "accept": "application/json"}


def _timeout(remaining: float | None) -> httpx.Timeout:
    # httpx applies it to each phase (connect, write, each read); the asyncio client
    # also bounds the whole call by it
    return httpx.Timeout(remaining)


def _transport_error(exc: httpx.TransportError, url: str, remaining: float | None) -> CddmError:
    if isinstance(exc, httpx.TimeoutException):
        return DeadlineExceeded(
            f"no answer from {url} within the timeout ({remaining:.3g} s): {type(exc).__name__}"
            if remaining is not None
            else f"timed out talking to {url}: {type(exc).__name__}",
            protocol="rest",
        )
    return ConnectionFailed(
        f"no answer from {url}: {type(exc).__name__}: {exc}", code="unavailable", protocol="rest"
    )


def _checked(response: httpx.Response) -> Any:
    if response.is_success:
        try:
            return response.json()
        except ValueError:
            raise bad_answer("the body is not JSON", "rest") from None
    try:
        body: Any = response.json()
    except ValueError:
        body = response.text
    raise from_http(response.status_code, body, response.headers)


def base_url(url: str) -> str:
    url = url.strip().rstrip("/")
    return url if "://" in url else f"http://{url}"


class RestTransport:
    protocol = "rest"

    def __init__(
        self,
        url: str,
        *,
        headers: dict[str, str],
        send_deadline: bool,
        verify: Any = True,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.url = base_url(url)
        self.send_deadline = send_deadline
        self.http = httpx.Client(
            base_url=self.url, headers=headers, verify=verify, transport=transport, timeout=None
        )

    def _request(
        self, method: str, path: str, remaining: float | None, **kw: Any
    ) -> httpx.Response:
        try:
            return self.http.request(method, path, timeout=_timeout(remaining), **kw)
        except httpx.TransportError as exc:
            raise _transport_error(exc, self.url, remaining) from exc

    def predict(self, req: PreparedRequest, remaining: float | None) -> Prediction:
        headers = dict(_JSON)
        if remaining is not None and self.send_deadline:
            headers[TIMEOUT_HEADER] = timeout_ms(remaining)
        r = self._request("POST", "/v1/predict", remaining, content=req.json(), headers=headers)
        return prediction_from_json(_checked(r), req)

    def models(self, remaining: float | None) -> list[ModelInfo]:
        return models_from_json(_checked(self._request("GET", "/v1/models", remaining)))

    def close(self) -> None:
        self.http.close()


class AsyncRestTransport:
    protocol = "rest"

    def __init__(
        self,
        url: str,
        *,
        headers: dict[str, str],
        send_deadline: bool,
        verify: Any = True,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        self.url = base_url(url)
        self.send_deadline = send_deadline
        self.http = httpx.AsyncClient(
            base_url=self.url, headers=headers, verify=verify, transport=transport, timeout=None
        )

    async def _request(
        self, method: str, path: str, remaining: float | None, **kw: Any
    ) -> httpx.Response:
        try:
            async with asyncio.timeout(remaining):  # the whole call, not only each phase
                return await self.http.request(method, path, timeout=_timeout(remaining), **kw)
        except httpx.TransportError as exc:
            raise _transport_error(exc, self.url, remaining) from exc
        except TimeoutError:
            raise _transport_error(
                httpx.ReadTimeout("the call's timeout passed"), self.url, remaining
            ) from None

    async def predict(self, req: PreparedRequest, remaining: float | None) -> Prediction:
        headers = dict(_JSON)
        if remaining is not None and self.send_deadline:
            headers[TIMEOUT_HEADER] = timeout_ms(remaining)
        r = await self._request(
            "POST", "/v1/predict", remaining, content=req.json(), headers=headers
        )
        return prediction_from_json(_checked(r), req)

    async def models(self, remaining: float | None) -> list[ModelInfo]:
        return models_from_json(_checked(await self._request("GET", "/v1/models", remaining)))

    async def close(self) -> None:
        await self.http.aclose()
