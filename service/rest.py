"""REST front end (FastAPI): translates JSON to the core's types and back."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, Field, StrictFloat, StrictInt, ValidationError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import ui, v2
from service.auth import ApiKeys, presented_key
from service.dataplane import DataPlane
from service.errors import ServiceError, shown
from service.schemas import PredictRequest, PredictResult

TIMEOUT_HEADER = "x-request-timeout-ms"
log = logging.getLogger("cddm.service")


class AgentJSON(BaseModel):
    id: Any = Field(description="agent id (a non-empty string, unique in the request)")
    # JSON numbers only: a string ("1.5") or a boolean is refused, naming the point
    history: list[list[StrictFloat]] = Field(
        description="[[x, y], ...] in metres, oldest first, spaced by the "
        "model's dt; the last point is now"
    )


class PredictJSON(BaseModel):
    model: str | None = Field(default=None, description="model name (default: server default)")
    # absent or null means the default; 0 and booleans are refused (gRPC's unset 0 is
    # gRPC's convention, mapped by its adapter)
    steps: StrictInt | None = Field(
        default=None, ge=1, description="sampling steps (default: model's)"
    )
    num_samples: StrictInt | None = Field(
        default=None, ge=1, description="N futures per target (20)"
    )
    seed: StrictInt | None = Field(default=None, description="same seed, same samples, bit for bit")
    agents: list[AgentJSON]
    targets: list[Any] | None = Field(default=None, description="ids to predict (default all)")
    dt: StrictFloat | None = Field(
        default=None,
        gt=0,
        description="seconds between history points; when given it must be the model's dt "
        "(refused otherwise: histories are not resampled); when not given the default "
        "model's is assumed, so a model of another rate refuses the request",
    )


class PredictionJSON(BaseModel):
    id: str
    samples: list[list[list[float]]] = Field(description="[N][horizon][x, y], metres")


class PredictResponseJSON(BaseModel):
    """The /v1/predict answer (documentation only: the body is written by orjson)."""

    model: str
    version: str = Field(description="registry version that served the request")
    steps: int
    num_samples: int
    dt: float
    horizon: int
    predictions: list[PredictionJSON]


class BodyLimit:
    """ASGI middleware: 413 for bodies over ``limit`` bytes, whether the client
    sent a Content-Length or streamed the body in chunks (it is read here, counted,
    and replayed to the app)."""

    def __init__(
        self,
        app: ASGIApp,
        limit: int,
        on_reject: Callable[[str], None] | None = None,
        timeout_s: float | None = None,
    ) -> None:
        self.app, self.limit, self.on_reject, self.timeout_s = app, limit, on_reject, timeout_s

    async def _reject(self, exc: ServiceError, scope: Scope, receive: Receive, send: Send) -> None:
        if self.on_reject is not None:
            self.on_reject(exc.code)
        await _error(exc)(scope, receive, send)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        try:
            body = await read_body(scope, receive, self.limit, self.timeout_s)
        except ServiceError as exc:
            await self._reject(exc, scope, receive, send)
            return
        if body is None:  # client went away
            return
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


async def read_body(
    scope: Scope, receive: Receive, limit: int, timeout_s: float | None = None
) -> bytes | None:
    """The whole request body, or None if the client went away; ServiceError
    "payload_too_large" past ``limit`` bytes (declared or streamed in chunks),
    "request_timeout" when it has not all arrived ``timeout_s`` after the headers
    (a client that sends slowly, or stops, does not hold a connection for ever)."""
    too_big = ServiceError("payload_too_large", f"request body exceeds {limit} bytes")
    for k, v in scope.get("headers", []):
        if k == b"content-length" and v.isdigit() and int(v) > limit:
            raise too_big
        if k == b"content-encoding" and v.strip().lower() not in (b"", b"identity"):
            raise ServiceError(
                "unsupported_media_type",
                f"Content-Encoding {shown(v.decode('latin-1'))} is not supported: "
                "send the body uncompressed",
                "Content-Encoding",
            )
    chunks: list[bytes] = []
    size = 0
    try:
        async with asyncio.timeout(timeout_s):  # None: no limit
            while True:
                msg = await receive()
                if msg["type"] != "http.request":
                    return None
                chunk = msg.get("body", b"")
                size += len(chunk)
                if size > limit:
                    raise too_big
                chunks.append(chunk)
                if not msg.get("more_body", False):
                    return b"".join(chunks) if len(chunks) != 1 else chunks[0]
    except TimeoutError:
        raise ServiceError(
            "request_timeout", f"the request body did not arrive within {timeout_s:g} s"
        ) from None


class FastPredict:
    """ASGI middleware: ``POST /v1/predict`` with a JSON body answered here, past
    FastAPI's routing, dependency solving and its stdlib-json parse of the body.

    The body is parsed and validated in one pass by pydantic-core
    (``PredictJSON.model_validate_json``: the same model and the same error mapping
    as the FastAPI route, which stays for the OpenAPI document and serves other
    content types); everything after that is the route's own code. Measured: the
    FastAPI stack and stdlib json took about a third of the event loop's time per
    request at 250 req/s (py-spy)."""

    def __init__(
        self, app: ASGIApp, plane: DataPlane, limit: int, timeout_s: float | None = None
    ) -> None:
        self.app, self.plane, self.limit, self.timeout_s = app, plane, limit, timeout_s

    @staticmethod
    def _is_json_predict(scope: Scope) -> bool:
        if scope["type"] != "http" or scope["path"] != "/v1/predict" or scope["method"] != "POST":
            return False
        for k, v in scope.get("headers", []):
            if k == b"content-type":
                return v.split(b";", 1)[0].strip().lower() == b"application/json"
        return False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if not self._is_json_predict(scope):
            await self.app(scope, receive, send)
            return
        t0 = time.monotonic()
        try:
            self.plane.admit()  # draining, or overloaded: refuse before any parsing
            body = await read_body(scope, receive, self.limit, self.timeout_s)
        except ServiceError as exc:
            self.plane.record_rejection("rest", exc.code)
            await _error(exc)(scope, receive, send)
            return
        if body is None:
            return
        try:
            response = await self._predict(scope, receive, body, t0)
        except ServiceError as exc:
            response = _error(exc)
        except Exception as exc:  # a bug: the error envelope, never a bare 500 page
            log.exception("unhandled error in the REST predict path", exc_info=exc)
            response = _error(ServiceError("internal", f"internal error ({type(exc).__name__})"))
        await response(scope, receive, send)

    async def _predict(self, scope: Scope, receive: Receive, body: bytes, t0: float) -> Response:
        try:
            parsed = PredictJSON.model_validate_json(body)
        except ValidationError as exc:
            self.plane.record_rejection("rest", "invalid_argument")
            raise _invalid(exc.errors()) from None
        timeout = None
        for k, v in scope.get("headers", []):
            if k == TIMEOUT_HEADER.encode():
                timeout = v.decode("latin-1")
        try:
            deadline = _deadline(timeout, t0)
        except ServiceError as exc:
            self.plane.record_rejection("rest", exc.code, _request(parsed))
            raise
        res = await self.plane.predict(
            _request(parsed, deadline),
            protocol="rest",
            received=t0,
            alive=_connection_alive(receive),
        )
        return _answer(res)


def _connection_alive(receive: Receive) -> Callable[[], bool] | None:
    """Whether the client is still connected, read from uvicorn's request cycle (the
    owner of ``receive``) without awaiting anything: large requests check it between
    their pieces. None where the server does not say (then only deadlines stop them)."""
    cycle = getattr(receive, "__self__", None)
    if cycle is None or not hasattr(cycle, "disconnected"):
        return None
    return lambda: not cycle.disconnected


class Authenticate:
    """ASGI middleware, outermost: every path but the probes, the web page /ui and its files
    (and /metrics and the docs unless asked) needs an API key (:mod:`service.auth`); 401 in
    the error envelope. The page sends the key typed into it on its own API calls."""

    OPEN = frozenset(
        {
            "/healthz",
            "/readyz",
            "/v2/health/live",  # the Open Inference Protocol's probes
            "/v2/health/ready",
            "/docs",
            "/docs/oauth2-redirect",
            "/redoc",
            "/ui",  # the web page (service/ui.py), with everything under /ui/
        }
    )
    OPEN_UNDER = "/ui/"

    def __init__(
        self, app: ASGIApp, keys: ApiKeys, plane: DataPlane, *, protect_metrics: bool
    ) -> None:
        self.app, self.keys, self.plane = app, keys, plane
        self.open = self.OPEN | {"/openapi.json"} | (set() if protect_metrics else {"/metrics"})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or path in self.open or path.startswith(self.OPEN_UNDER):
            await self.app(scope, receive, send)
            return
        if self.keys.accepts(presented_key(scope.get("headers", []))):
            await self.app(scope, receive, send)
            return
        self.plane.record_rejection("rest", "unauthenticated")
        exc = ServiceError("unauthenticated", "a valid API key is required", "Authorization")
        response = _error(exc)
        response.headers["WWW-Authenticate"] = "Bearer"
        await response(scope, receive, send)


def _error(exc: ServiceError) -> JSONResponse:
    headers = {}
    if exc.retry_after_s is not None:
        headers["Retry-After"] = str(max(1, math.ceil(exc.retry_after_s)))
    return JSONResponse(exc.body(), exc.http_status, headers=headers)


def _field(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if part == "body":
            continue
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "body"


def _invalid(errors: Sequence[Any]) -> ServiceError:
    """The first pydantic error as "invalid_argument" naming its field."""
    first = errors[0] if errors else {"loc": ("body",), "msg": "invalid body"}
    field = _field(tuple(first.get("loc", ("body",))))
    return ServiceError("invalid_argument", f"{field}: {first.get('msg')}", field)


def _deadline(raw: str | None, t0: float) -> float | None:
    """The compute deadline (``time.monotonic()``) that an X-Request-Timeout-Ms header sets."""
    if raw is None:
        return None
    try:
        ms = float(raw)
    except ValueError:
        raise ServiceError(
            "bad_request",
            "X-Request-Timeout-Ms must be a number of milliseconds",
            "X-Request-Timeout-Ms",
        ) from None
    if not math.isfinite(ms) or ms <= 0:
        raise ServiceError(
            "bad_request", "X-Request-Timeout-Ms must be > 0", "X-Request-Timeout-Ms"
        )
    return t0 + ms / 1000.0


def _request(body: PredictJSON, deadline: float | None = None) -> PredictRequest:
    return PredictRequest(
        agents=[(a.id, a.history) for a in body.agents],
        model=body.model,
        steps=body.steps,
        num_samples=body.num_samples,
        seed=body.seed,
        targets=body.targets,
        deadline=deadline,
        dt=None if body.dt is None else float(body.dt),
    )


def _answer(res: PredictResult) -> Response:
    payload = {
        "model": res.model,
        "version": res.version,
        "steps": res.steps,
        "num_samples": res.num_samples,
        "dt": res.dt,
        "horizon": res.horizon,
        "predictions": [{"id": i, "samples": s} for i, s in zip(res.ids, res.samples, strict=True)],
    }
    # orjson writes the float32 samples straight from the array, each as the
    # shortest decimal that reads back to the same float32 (exact, like gRPC's
    # floats), ~50x faster than FastAPI's encoder on 20 x 12 x 2 values.
    body_out = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
    return Response(body_out, media_type="application/json")


def _add_error_handlers(app: FastAPI, plane: DataPlane) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return _error(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        plane.record_rejection("rest", "invalid_argument")
        return _error(_invalid(exc.errors()))

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        # A bug outside the core (the core already maps its own to "internal"):
        # still the error envelope, never a bare 500 page.
        log.exception("unhandled error in a REST handler", exc_info=exc)
        return _error(ServiceError("internal", f"internal error ({type(exc).__name__})"))


def _add_predict(app: FastAPI, plane: DataPlane) -> None:
    @app.post(
        "/v1/predict",
        response_model=None,
        responses={200: {"model": PredictResponseJSON, "description": "N futures per target"}},
    )
    async def predict(body: PredictJSON, request: Request) -> Response:
        t0 = time.monotonic()
        try:
            deadline = _deadline(request.headers.get(TIMEOUT_HEADER), t0)
        except ServiceError as exc:
            plane.record_rejection("rest", exc.code, _request(body))
            raise
        res = await plane.predict(_request(body, deadline), protocol="rest", received=t0)
        return _answer(res)


def _add_models(app: FastAPI, plane: DataPlane) -> None:
    @app.get("/v1/models")
    async def models() -> dict[str, Any]:
        return {
            "models": [
                {
                    "name": s.name,
                    "versions": s.versions,
                    "servable": [{"steps": k, "version": v} for k, v in s.servable.items()],
                    "default_steps": s.default_steps,
                    "dt": s.dt,
                    "history": s.history,
                    "horizon": s.horizon,
                    "parameters": s.parameters,
                    "metrics": s.metrics,
                    "sampler": s.sampler,
                    "data_terms": s.data_terms,
                    "state": _state(plane, s.name),
                    "refused": [
                        {"version": v, "reason": why}
                        for v, why in sorted(plane.store.refused.get(s.name, {}).items())
                    ],
                }
                for s in plane.models()
            ]
        }


def _add_admin(app: FastAPI, plane: DataPlane, enabled: bool) -> None:
    @app.post("/v1/admin/reload")
    async def reload() -> dict[str, Any]:
        """Pick up the registry's changes (what SIGHUP does): new versions are loaded and
        warmed up before they serve, removed ones stop; needs an API key."""
        if not enabled:
            raise ServiceError(
                "permission_denied", "admin calls need API keys (CDDM_API_KEYS) to be set"
            )
        changes = await plane.reload()
        return {"changes": changes, "models": sorted(plane.store.models)}


def _state(plane: DataPlane, name: str) -> str:
    state = plane.store.state(name)
    return "ready" if state is None else state.value


def _add_health(app: FastAPI, plane: DataPlane) -> None:
    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz")
    async def readyz() -> JSONResponse:
        status = plane.status
        return JSONResponse({"status": status}, 200 if status == "ready" else 503)

    @app.get("/metrics")
    async def prometheus() -> Response:
        return Response(generate_latest(plane.metrics.registry), media_type=CONTENT_TYPE_LATEST)


def create_app(
    plane: DataPlane,
    *,
    max_body_bytes: int,
    body_timeout_s: float | None = None,
    docs: bool = True,
    admin: bool = False,
) -> FastAPI:
    app = FastAPI(
        title="cddm",
        version="1",
        description="Trajectory prediction with "
        "Collaborative-Distilled Diffusion Models: N sampled futures per agent.",
        docs_url="/docs" if docs else None,
        redoc_url="/redoc" if docs else None,
        openapi_url="/openapi.json" if docs else None,
    )
    _add_error_handlers(app, plane)
    _add_predict(app, plane)
    _add_models(app, plane)
    _add_health(app, plane)
    _add_admin(app, plane, admin)
    v2.register(app, plane)
    ui.register(app, plane)
    app.add_middleware(
        BodyLimit,
        limit=max_body_bytes,
        on_reject=lambda code: plane.record_rejection("rest", code),
        timeout_s=body_timeout_s,
    )
    return app


def asgi_app(
    plane: DataPlane,
    *,
    max_body_bytes: int,
    body_timeout_s: float | None = None,
    keys: ApiKeys | None = None,
    protect_metrics: bool = False,
    docs: bool = True,
) -> ASGIApp:
    """What uvicorn serves: :class:`FastPredict` in front of the FastAPI app, outside
    FastAPI's own middleware stack too (its error, telemetry and body-limit layers
    cost about 3% of the event loop per request at saturation; FastPredict answers
    every failure with the error envelope itself); :class:`Authenticate` in front of
    both when API keys are configured."""
    app = create_app(
        plane,
        max_body_bytes=max_body_bytes,
        body_timeout_s=body_timeout_s,
        docs=docs,
        admin=keys is not None,  # the admin call only behind authentication
    )
    fast: ASGIApp = FastPredict(app, plane, max_body_bytes, body_timeout_s)
    if keys is None:
        return fast
    return Authenticate(fast, keys, plane, protect_metrics=protect_metrics)
