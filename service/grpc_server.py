"""gRPC front end (``grpc.aio``): translates protobuf to the core's types and back,
plus the standard health service and server reflection."""

from __future__ import annotations

import json
import time
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from service.dataplane import DataPlane
from service.errors import ServiceError
from service.proto import load
from service.schemas import PredictRequest

pb2, pb2_grpc = load()
SERVICE_NAME = pb2.DESCRIPTOR.services_by_name["TrajectoryPredictor"].full_name


class Predictor(pb2_grpc.TrajectoryPredictorServicer):  # type: ignore[misc,name-defined]
    def __init__(self, plane: DataPlane) -> None:
        self.plane = plane

    async def Predict(self, request: Any, context: grpc.aio.ServicerContext) -> Any:
        t0 = time.monotonic()
        remaining = context.time_remaining()
        req = PredictRequest(
            agents=[(a.id, list(a.history)) for a in request.agents],
            model=request.model or None,
            steps=request.steps or None,
            num_samples=request.num_samples or None,
            seed=request.seed if request.HasField("seed") else None,
            targets=list(request.targets) or None,
            deadline=None if remaining is None else t0 + remaining,
        )
        try:
            res = await self.plane.predict(req, protocol="grpc", received=t0)
        except ServiceError as exc:
            if exc.field:
                context.set_trailing_metadata((("field", exc.field),))
            await context.abort(exc.grpc_code, exc.message)
            raise  # unreachable: abort raises
        return pb2.PredictResponse(
            model=res.model,
            version=res.version,
            steps=res.steps,
            num_samples=res.num_samples,
            dt=res.dt,
            horizon=res.horizon,
            predictions=[
                pb2.Prediction(id=i, samples=s.ravel().tolist())
                for i, s in zip(res.ids, res.samples, strict=True)
            ],
        )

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
                )
                for s in self.plane.models()
            ]
        )


def build_server(plane: DataPlane, address: str) -> tuple[grpc.aio.Server, int, Any]:
    """A started-later aio server bound to ``address``; returns (server, port, health)."""
    server = grpc.aio.server()
    pb2_grpc.add_TrajectoryPredictorServicer_to_server(Predictor(plane), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (
            SERVICE_NAME,
            health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
            reflection.SERVICE_NAME,
        ),
        server,
    )
    port = server.add_insecure_port(address)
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
