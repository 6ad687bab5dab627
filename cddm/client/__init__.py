"""A client of the cddm prediction service for motion planners.

::

    from cddm.client import Client

    with Client(url="http://127.0.0.1:8000") as client:  # or Client(grpc="127.0.0.1:50051")
        futures = client.predict({"p1": [[0.0, 0.0], [0.5, 0.02], [1.0, 0.03]]}, seed=7)
        futures["p1"].shape  # (20, 12, 2): N samples x horizon x (x, y), metres

:class:`Client` (blocking) and :class:`AsyncClient` (asyncio) have the same methods:
``predict`` (id -> float32 ``[N, horizon, 2]``), ``predict_full`` (the same with the
answer's model, version, steps, dt and horizon: :class:`Prediction`) and ``models``
(:class:`ModelInfo`). Errors are :class:`~cddm.client.errors.CddmError` subclasses with
the server's code, message and field. Importing this package loads neither torch nor
the service; httpx (the ``client`` extra) is needed for REST only, grpcio for gRPC only.
"""

from cddm.client._client import DEFAULT_TIMEOUT_S, AsyncClient, Client
from cddm.client._core import ModelInfo, Prediction, RetryPolicy
from cddm.client.errors import (
    Cancelled,
    CddmError,
    ConnectionFailed,
    DeadlineExceeded,
    InternalError,
    InvalidArgument,
    NotFound,
    Overloaded,
    PayloadTooLarge,
    PermissionDenied,
    ResourceExhausted,
    Unauthenticated,
    Unavailable,
)

__all__ = [
    "DEFAULT_TIMEOUT_S",
    "AsyncClient",
    "Cancelled",
    "CddmError",
    "Client",
    "ConnectionFailed",
    "DeadlineExceeded",
    "InternalError",
    "InvalidArgument",
    "ModelInfo",
    "NotFound",
    "Overloaded",
    "PayloadTooLarge",
    "PermissionDenied",
    "Prediction",
    "ResourceExhausted",
    "RetryPolicy",
    "Unauthenticated",
    "Unavailable",
]
