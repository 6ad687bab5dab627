"""gRPC front end (``grpc.aio``): translates protobuf to the core's types and back,
plus the standard health service and server reflection."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc
import numpy as np
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from service.auth import ApiKeys, presented_key
from service.dataplane import DataPlane
from service.errors import ServiceError
from service.proto import load
from service.schemas import PredictRequest, PredictResult
from service.settings import Settings

pb2, pb2_grpc = load()
SERVICE_NAME = pb2.DESCRIPTOR.services_by_name["TrajectoryPredictor"].full_name
log = logging.getLogger("cddm.service")


class Undecodable:
    """What the request deserializer hands over for bytes that are no PredictRequest
    (grpc's own handling answers UNKNOWN and logs a traceback per message)."""

    def __init__(self, error: Exception) -> None:
        self.error = error


def lenient(parse: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    def deserialize(data: bytes) -> Any:
        try:
            return parse(data)
        except DecodeError as exc:
            return Undecodable(exc)

    return deserialize


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def encode_response(res: PredictResult) -> bytes:
    """The serialized cddm.v1.PredictResponse of ``res``: the scalar fields by protobuf,
    each Prediction written directly (id: field 1; samples: field 2, packed little-endian
    float32, the array's own bytes), appended as field 7. Protobuf reads concatenated
    fields as one message (tested equal to the message built field by field). Building
    the 30,720 floats of a 64-agent scene as Python floats took about 1 ms."""
    head = pb2.PredictResponse(
        model=res.model,
        version=res.version,
        steps=res.steps,
        num_samples=res.num_samples,
        dt=res.dt,
        horizon=res.horizon,
    ).SerializeToString()
    parts = [head]
    for agent_id, samples in zip(res.ids, res.samples, strict=True):
        ident = agent_id.encode()
        floats = np.ascontiguousarray(samples, dtype="<f4").tobytes()
        body = b"\x0a" + _varint(len(ident)) + ident + b"\x12" + _varint(len(floats)) + floats
        parts.append(b"\x3a" + _varint(len(body)) + body)
    return b"".join(parts)


def _serialize(message: Any) -> bytes:
    return message if isinstance(message, bytes) else message.SerializeToString()


class RateLimitedLog:
    """One warning per ``interval_s`` for a repeated event, with the count since the last."""

    def __init__(self, interval_s: float = 60.0) -> None:
        self.interval_s, self.last, self.suppressed = interval_s, float("-inf"), 0

    def warn(self, message: str) -> None:
        now = time.monotonic()
        if now - self.last < self.interval_s:
            self.suppressed += 1
            return
        more = f" ({self.suppressed} more since the last report)" if self.suppressed else ""
        log.warning("%s%s", message, more)
        self.last, self.suppressed = now, 0


class Predictor(pb2_grpc.TrajectoryPredictorServicer):  # type: ignore[misc,name-defined]
    def __init__(self, plane: DataPlane) -> None:
        self.plane = plane
        self.undecodable = RateLimitedLog()

    async def Predict(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        t0 = time.monotonic()
        try:
            self.plane.admit()  # draining, or overloaded: refuse before any conversion
        except ServiceError as exc:
            self.plane.record_rejection("grpc", exc.code)
            await context.abort(exc.grpc_code, exc.message)
        if isinstance(request, Undecodable):
            self.plane.record_rejection("grpc", "invalid_argument")
            self.undecodable.warn(f"gRPC Predict: undecodable request ({request.error})")
            await context.abort(
                grpc.StatusCode.INVALID_ARGUMENT, "the request is not a cddm.v1.PredictRequest"
            )
        remaining = context.time_remaining()
        req = PredictRequest(
            agents=[(a.id, list(a.history)) for a in request.agents],
            model=request.model or None,
            steps=request.steps or None,
            num_samples=request.num_samples or None,
            seed=request.seed if request.HasField("seed") else None,
            targets=list(request.targets) or None,
            deadline=None if remaining is None else t0 + remaining,
            dt=request.dt if request.HasField("dt") else None,
        )
        try:
            res = await self.plane.predict(req, protocol="grpc", received=t0)
        except ServiceError as exc:
            if exc.field:
                context.set_trailing_metadata((("field", exc.field),))
            await context.abort(exc.grpc_code, exc.message)
            raise  # unreachable: abort raises
        return encode_response(res)

    async def ListModels(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        return pb2.ListModelsResponse(
            models=[
                pb2.ModelInfo(
                    name=s.name,
                    versions=s.versions,
                    servable=[pb2.StepVersion(steps=k, version=v) for k, v in s.servable.items()],
                    default_steps=s.default_steps,
                    dt=s.dt,
                    history=s.history,
                    horizon=s.horizon,
                    parameters=s.parameters,
                    metrics_json=json.dumps(s.metrics, sort_keys=True),
                    sampler=s.sampler,
                    data_terms=s.data_terms,
                )
                for s in self.plane.models()
            ]
        )


class Authenticate(grpc.aio.ServerInterceptor):  # type: ignore[misc]
    """The predictor's methods need an API key in the call's metadata (health and
    reflection stay open for probes and tools); UNAUTHENTICATED otherwise."""

    def __init__(self, keys: ApiKeys, plane: DataPlane) -> None:
        self.keys, self.plane = keys, plane

        async def deny(request: Any, context: grpc.aio.ServicerContext) -> Any:
            self.plane.record_rejection("grpc", "unauthenticated")
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "a valid API key is required")

        self._deny = grpc.unary_unary_rpc_method_handler(deny)

    async def intercept_service(
        self, continuation: Callable[[Any], Any], details: grpc.HandlerCallDetails
    ) -> Any:
        if not details.method.startswith(f"/{SERVICE_NAME}/"):
            return await continuation(details)
        if self.keys.accepts(presented_key(details.invocation_metadata or ())):
            return await continuation(details)
        return self._deny


def build_server(
    plane: DataPlane,
    address: str,
    settings: Settings | None = None,
    keys: ApiKeys | None = None,
) -> tuple[grpc.aio.Server, int, Any]:
    """A started-later aio server bound to ``address``; returns (server, port, health).

    The port is taken exclusively (no SO_REUSEPORT: grpc's default let a second server
    on the port take half the calls), and the message sizes and concurrent streams are
    bounded by ``settings``."""
    settings = settings or Settings()
    server = grpc.aio.server(
        interceptors=[Authenticate(keys, plane)] if keys is not None else None,
        options=[
            ("grpc.so_reuseport", 0),
            ("grpc.max_receive_message_length", settings.grpc_max_receive_bytes),
            ("grpc.max_send_message_length", settings.grpc_max_send_bytes),
            ("grpc.max_concurrent_streams", settings.grpc_max_concurrent_streams),
        ],
    )
    predictor = Predictor(plane)
    handlers = {
        "Predict": grpc.unary_unary_rpc_method_handler(
            predictor.Predict,
            request_deserializer=lenient(pb2.PredictRequest.FromString),
            response_serializer=_serialize,  # encode_response's bytes
        ),
        "ListModels": grpc.unary_unary_rpc_method_handler(
            predictor.ListModels,
            request_deserializer=lenient(pb2.ListModelsRequest.FromString),
            response_serializer=pb2.ListModelsResponse.SerializeToString,
        ),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    if settings.grpc_reflection:
        reflection.enable_server_reflection(
            (
                SERVICE_NAME,
                health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
                reflection.SERVICE_NAME,
            ),
            server,
        )
    try:
        if settings.tls_cert_file:
            creds = grpc.ssl_server_credentials(
                [
                    (
                        Path(settings.tls_key_file).read_bytes(),
                        Path(settings.tls_cert_file).read_bytes(),
                    )
                ]
            )
            port = server.add_secure_port(address, creds)
        else:
            port = server.add_insecure_port(address)
    except RuntimeError as exc:  # grpc raises where the port is taken
        raise RuntimeError(f"could not bind gRPC to {address}: {exc}") from None
    if port == 0:
        raise RuntimeError(f"could not bind gRPC to {address}")
    return server, port, health_servicer


async def set_serving(health_servicer: Any, serving: bool) -> None:
    status = (
        health_pb2.HealthCheckResponse.SERVING
        if serving
        else health_pb2.HealthCheckResponse.NOT_SERVING
    )
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, status)
