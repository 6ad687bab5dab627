"""gRPC transport: ``cddm.v1.TrajectoryPredictor/{Predict,ListModels}`` over one
channel per client object (``grpc`` or ``grpc.aio``), with the messages of
:mod:`cddm.client._proto`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import grpc
import grpc.aio

from cddm.client import _proto
from cddm.client._core import (
    ModelInfo,
    Prediction,
    PreparedRequest,
    models_from_proto,
    prediction_from_proto,
)
from cddm.client.errors import CddmError, from_grpc

# grpc's own retries stay off: RetryPolicy decides, the same way for both protocols
BASE_OPTIONS: list[tuple[str, Any]] = [("grpc.enable_retries", 0)]


def _error(exc: grpc.RpcError) -> CddmError:
    code = exc.code() if hasattr(exc, "code") else grpc.StatusCode.UNKNOWN
    details = exc.details() if hasattr(exc, "details") else str(exc)
    trailing = exc.trailing_metadata() if hasattr(exc, "trailing_metadata") else None
    return from_grpc(code, details, trailing)


def _credentials(tls: bool, root_certificates: bytes | None) -> grpc.ChannelCredentials | None:
    if not tls and root_certificates is None:
        return None
    return grpc.ssl_channel_credentials(root_certificates=root_certificates)


def _target(target: str) -> str:
    for scheme in ("grpc://", "grpcs://"):
        if target.startswith(scheme):
            return target[len(scheme) :]
    return target


class GrpcTransport:
    protocol = "grpc"

    def __init__(
        self,
        target: str,
        *,
        metadata: Sequence[tuple[str, str]],
        tls: bool = False,
        root_certificates: bytes | None = None,
        options: Sequence[tuple[str, Any]] = (),
    ) -> None:
        self.target = _target(target)
        self.metadata = tuple(metadata)
        opts = [*BASE_OPTIONS, *options]
        creds = _credentials(tls, root_certificates)
        self.channel = (
            grpc.secure_channel(self.target, creds, options=opts)
            if creds is not None
            else grpc.insecure_channel(self.target, options=opts)
        )
        self._predict = self.channel.unary_unary(
            _proto.PREDICT,
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=_proto.PredictResponse.FromString,
        )
        self._models = self.channel.unary_unary(
            _proto.LIST_MODELS,
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=_proto.ListModelsResponse.FromString,
        )

    def predict(self, req: PreparedRequest, remaining: float | None) -> Prediction:
        try:
            res = self._predict(req.message(), timeout=remaining, metadata=self.metadata)
        except grpc.RpcError as exc:
            raise _error(exc) from None
        return prediction_from_proto(res, req)

    def models(self, remaining: float | None) -> list[ModelInfo]:
        try:
            res = self._models(
                _proto.ListModelsRequest(), timeout=remaining, metadata=self.metadata
            )
        except grpc.RpcError as exc:
            raise _error(exc) from None
        return models_from_proto(res)

    def close(self) -> None:
        self.channel.close()


class AsyncGrpcTransport:
    """The ``grpc.aio`` channel is opened on first use, inside the caller's event loop."""

    protocol = "grpc"

    def __init__(
        self,
        target: str,
        *,
        metadata: Sequence[tuple[str, str]],
        tls: bool = False,
        root_certificates: bytes | None = None,
        options: Sequence[tuple[str, Any]] = (),
    ) -> None:
        self.target = _target(target)
        self.metadata = tuple(metadata)
        self.options = [*BASE_OPTIONS, *options]
        self.credentials = _credentials(tls, root_certificates)
        self.channel: grpc.aio.Channel | None = None

    def _channel(self) -> grpc.aio.Channel:
        if self.channel is None:
            self.channel = (
                grpc.aio.secure_channel(self.target, self.credentials, options=self.options)
                if self.credentials is not None
                else grpc.aio.insecure_channel(self.target, options=self.options)
            )
        return self.channel

    async def predict(self, req: PreparedRequest, remaining: float | None) -> Prediction:
        call = self._channel().unary_unary(
            _proto.PREDICT,
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=_proto.PredictResponse.FromString,
        )
        try:
            res = await call(req.message(), timeout=remaining, metadata=self.metadata)
        except grpc.RpcError as exc:
            raise _error(exc) from None
        return prediction_from_proto(res, req)

    async def models(self, remaining: float | None) -> list[ModelInfo]:
        call = self._channel().unary_unary(
            _proto.LIST_MODELS,
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=_proto.ListModelsResponse.FromString,
        )
        try:
            res = await call(_proto.ListModelsRequest(), timeout=remaining, metadata=self.metadata)
        except grpc.RpcError as exc:
            raise _error(exc) from None
        return models_from_proto(res)

    async def close(self) -> None:
        if self.channel is not None:
            await self.channel.close()
            self.channel = None
