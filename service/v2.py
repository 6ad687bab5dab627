"""The Open Inference Protocol (KServe V2 / Triton HTTP) over REST, beside /v1 (issue 15).

Only a translation layer, like the /v1 and gRPC front ends: named tensors in, a
:class:`PredictRequest` to :meth:`DataPlane.predict` (the same validation, admission,
batching, seeded noise and metrics, under protocol ``"v2"``), named tensors out. The
real ``tritonclient.http`` client works against it with its defaults, which send and
read the binary tensor data extension (``Inference-Header-Content-Length``).

Inputs (one model, one scene per request):

* ``history`` FP32 ``[agents, T, 2]``: metres, oldest first, spaced by the model's dt,
  2 <= T <= the model's history length (as /v1);
* ``mask`` BOOL ``[agents, T]`` (optional): which points are observed. /v1 expresses a
  missing point only as a shorter history, so an agent's observed points must be its
  most recent ones (``False ... False True ... True``); the unobserved values are ignored;
* ``ids`` BYTES ``[agents]`` (optional, default ``"0"``, ``"1"``, ...);
  ``targets`` BYTES ``[k]`` (optional, default every agent);
* ``steps``, ``num_samples``, ``seed``: request parameters, or integer scalar tensors.
* ``dt``: a request parameter, the histories' spacing in seconds; refused (400) when it is
  not the model's (as on /v1).

Outputs: ``samples`` FP32 ``[targets, N, horizon, 2]`` and ``ids`` BYTES ``[targets]``.
Errors: ``{"error": message}`` with 400 for bad input (naming the tensor), 404 for an
unknown model or version, 429 / 503 with Retry-After as the data plane says."""

from __future__ import annotations

import inspect
import json
import logging
import math
import re
import struct
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson
from fastapi import FastAPI, Request
from fastapi.responses import Response

from cddm import __version__
from service.dataplane import DataPlane
from service.errors import ServiceError, shown
from service.schemas import ModelSummary, PredictRequest, PredictResult

log = logging.getLogger("cddm.service")

PROTOCOL = "v2"  # the metrics' protocol label
HEADER_LENGTH = "Inference-Header-Content-Length"
TIMEOUT_HEADER = "x-request-timeout-ms"
PLATFORM = "cddm_diffusion"
MAX_DIMS = 8
MAX_DIM = 1 << 16  # per dimension: far above any request's agents, points or ids
MAX_TIMEOUT_US = 10**12  # about 11.6 days

# datatype -> little-endian numpy dtype of its binary form (BYTES is length-prefixed)
_FIXED: dict[str, np.dtype[Any]] = {
    "BOOL": np.dtype("u1"),
    "INT32": np.dtype("<i4"),
    "INT64": np.dtype("<i8"),
    "UINT32": np.dtype("<u4"),
    "UINT64": np.dtype("<u8"),
    "FP32": np.dtype("<f4"),
}
_INT_TYPES = ("INT32", "INT64", "UINT32", "UINT64")
_INT_RANGE = {
    "INT32": (-(2**31), 2**31 - 1),
    "INT64": (-(2**63), 2**63 - 1),
    "UINT32": (0, 2**32 - 1),
    "UINT64": (0, 2**64 - 1),
}
SCALARS = ("steps", "num_samples", "seed")
# name -> (datatypes accepted, metadata datatype, metadata shape)
INPUTS: dict[str, tuple[tuple[str, ...], str, list[int]]] = {
    "history": (("FP32",), "FP32", [-1, -1, 2]),
    "mask": (("BOOL",), "BOOL", [-1, -1]),
    "ids": (("BYTES",), "BYTES", [-1]),
    "targets": (("BYTES",), "BYTES", [-1]),
    **{s: (_INT_TYPES, "INT64", [1]) for s in SCALARS},
}
OUTPUTS = ("samples", "ids")


def _bad(message: str, where: str | None = None) -> ServiceError:
    return ServiceError("invalid_argument", message, where)


def _error(exc: ServiceError) -> Response:
    """A ServiceError in the V2 shape: ``{"error": message}``; 400 for every bad input
    (/v1 says 422 for a well-formed body with bad values; V2 clients expect 400)."""
    status = 400 if exc.code == "invalid_argument" else exc.http_status
    headers = {}
    if exc.retry_after_s is not None:
        headers["Retry-After"] = str(max(1, math.ceil(exc.retry_after_s)))
    return Response(
        orjson.dumps({"error": exc.message}),
        status,
        headers=headers,
        media_type="application/json",
    )


def _json(payload: dict[str, Any], status: int = 200) -> Response:
    return Response(orjson.dumps(payload), status, media_type="application/json")


_RENAMES = (
    (re.compile(r"\bagents\[(\d+)\]\.history\b"), r"history[\1]"),
    (re.compile(r"\bagents\[(\d+)\]\.id\b"), r"ids[\1]"),
)


def _renamed(exc: ServiceError) -> ServiceError:
    """A data-plane error retold in V2 terms: its /v1 field ``agents[2].history`` is the
    tensor element ``history[2]``, ``agents[2].id`` is ``ids[2]``, ``agents`` is
    ``history``, and the message names its tensor."""
    if exc.code != "invalid_argument" or exc.field is None:
        return exc
    message, where = exc.message, exc.field
    for pattern, repl in _RENAMES:
        message, where = pattern.sub(repl, message), pattern.sub(repl, where)
    if where == "agents":
        where = "history"
    tensor = where.split("[", 1)[0]
    if not re.search(rf"\b{re.escape(tensor)}\b", message):
        message = f"{where}: {message}"
    return ServiceError(exc.code, message, where, exc.retry_after_s)


# -- the request ---------------------------------------------------------------
@dataclass
class _Tensor:
    name: str
    datatype: str
    shape: tuple[int, ...]
    values: np.ndarray | list[str]  # BYTES: decoded text


@dataclass
class _Call:
    id: str | None
    parameters: dict[str, Any]
    inputs: dict[str, _Tensor]
    outputs: dict[str, bool] = field(default_factory=dict)  # name -> binary


def _split(body: bytes, header: str | None) -> tuple[bytes, bytes]:
    """The JSON part and the binary part of a body (the binary tensor data extension)."""
    if header is None:
        return body, b""
    text = header.strip()
    if not re.fullmatch(r"[0-9]{1,19}", text):
        raise ServiceError(
            "bad_request",
            f"{HEADER_LENGTH} must be a non-negative integer, got {shown(header)}",
            HEADER_LENGTH,
        )
    n = int(text)
    if n == 0 or n > len(body):
        raise ServiceError(
            "bad_request",
            f"{HEADER_LENGTH} is {n} but the body has {len(body)} bytes: the JSON "
            "header must be 1 to the body's length",
            HEADER_LENGTH,
        )
    return body[:n], body[n:]


def _dict(value: Any, what: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _bad(f"{what} must be a JSON object")
    return value


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _shape(raw: Any, name: str) -> tuple[int, ...]:
    """A tensor's shape: at most MAX_DIMS dimensions of at most MAX_DIM each, so that a
    zero-size tensor cannot declare a billion agents (the element count is checked
    against the data, which a zero dimension makes empty)."""
    if (
        not isinstance(raw, list)
        or len(raw) > MAX_DIMS
        or not all(_is_int(d) and 0 <= d <= MAX_DIM for d in raw)
    ):
        raise _bad(
            f"input {name!r}: shape must be a list of at most {MAX_DIMS} integers in "
            f"0..{MAX_DIM}, got {shown(raw)}",
            name,
        )
    return tuple(raw)


def _count(shape: tuple[int, ...]) -> int:
    return math.prod(shape)


def _flat(data: Any, name: str, depth: int) -> list[Any]:
    """JSON tensor data, flat (the spec allows it flat or nested row-major)."""
    if not isinstance(data, list):
        return [data]
    out: list[Any] = []
    for item in data:
        if isinstance(item, list):
            if depth <= 1:
                raise _bad(f"input {name!r}: data nests deeper than its shape", name)
            out.extend(_flat(item, name, depth - 1))
        else:
            out.append(item)
    return out


def _from_json(name: str, datatype: str, shape: tuple[int, ...], data: Any) -> Any:
    values = _flat(data, name, max(1, len(shape)))
    if len(values) != _count(shape):
        raise _bad(
            f"input {name!r}: data has {len(values)} elements but shape {list(shape)} "
            f"needs {_count(shape)}",
            name,
        )
    if datatype == "BYTES":
        if not all(isinstance(v, str) for v in values):
            raise _bad(f"input {name!r}: BYTES data must be JSON strings", name)
        return values
    if datatype == "BOOL":
        if not all(isinstance(v, bool) for v in values):
            raise _bad(f"input {name!r}: BOOL data must be true or false", name)
        return np.array(values, dtype=bool).reshape(shape)
    if datatype == "FP32":
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise _bad(f"input {name!r}: FP32 data must be JSON numbers", name)
        # read as given (float64), as /v1 reads the same numbers
        return np.array(values, dtype=np.float64).reshape(shape)
    lo, hi = _INT_RANGE[datatype]
    if not all(_is_int(v) and lo <= v <= hi for v in values):
        raise _bad(f"input {name!r}: {datatype} data must be integers in {lo}..{hi}", name)
    return np.array(values, dtype=object).reshape(shape)


def _from_binary(name: str, datatype: str, shape: tuple[int, ...], raw: bytes) -> Any:
    n = _count(shape)
    if datatype == "BYTES":
        out: list[str] = []
        at = 0
        while at < len(raw):
            if at + 4 > len(raw):
                raise _bad(f"input {name!r}: BYTES element {len(out)} has a truncated length", name)
            (size,) = struct.unpack_from("<I", raw, at)
            at += 4
            if at + size > len(raw):
                raise _bad(
                    f"input {name!r}: BYTES element {len(out)} runs past its binary data", name
                )
            try:
                out.append(raw[at : at + size].decode("utf-8"))
            except UnicodeDecodeError:
                raise _bad(f"input {name!r}: element {len(out)} is not UTF-8 text", name) from None
            at += size
        if len(out) != n:
            raise _bad(
                f"input {name!r}: binary data holds {len(out)} BYTES elements but shape "
                f"{list(shape)} needs {n}",
                name,
            )
        return out
    dtype = _FIXED[datatype]
    if len(raw) != n * dtype.itemsize:
        raise _bad(
            f"input {name!r}: binary_data_size is {len(raw)} bytes but shape {list(shape)} "
            f"of {datatype} needs {n * dtype.itemsize}",
            name,
        )
    arr = np.frombuffer(raw, dtype=dtype).reshape(shape)
    if datatype == "BOOL":
        return arr != 0
    if datatype == "FP32":
        return arr.astype(np.float32)  # native order, writable
    return arr


def _no_shared_memory(params: dict[str, Any], what: str, name: str) -> None:
    if any(k.startswith("shared_memory") for k in params):
        raise _bad(f"{what} {name!r}: shared memory is not supported by this server", name)


def _input(raw: Any, binary: bytes, at: int) -> tuple[_Tensor, int]:
    """One input tensor and where the next one's binary data starts."""
    if not isinstance(raw, dict):
        raise _bad("each input must be a JSON object")
    name = raw.get("name")
    if not isinstance(name, str):
        raise _bad(f"each input needs a string name, got {shown(name)}")
    if name not in INPUTS:
        raise _bad(
            f"unknown input tensor {shown(name)}; this model takes {', '.join(INPUTS)}", name
        )
    datatype = raw.get("datatype")
    accepted = INPUTS[name][0]
    if datatype not in accepted:
        raise _bad(
            f"input {name!r}: datatype {shown(datatype)}, expected {' or '.join(accepted)}", name
        )
    shape = _shape(raw.get("shape"), name)
    params = _dict(raw.get("parameters"), f"input {name!r}: parameters")
    _no_shared_memory(params, "input", name)
    size = params.get("binary_data_size")
    if size is None:
        if "data" not in raw:
            raise _bad(f"input {name!r} has neither data nor binary_data_size", name)
        return _Tensor(name, datatype, shape, _from_json(name, datatype, shape, raw["data"])), at
    if not _is_int(size) or size < 0:
        raise _bad(f"input {name!r}: binary_data_size must be a non-negative integer", name)
    if "data" in raw:
        raise _bad(f"input {name!r} has both data and binary_data_size", name)
    if at + size > len(binary):
        raise _bad(
            f"input {name!r}: binary_data_size {size} runs past the body's binary data "
            f"({len(binary) - at} bytes left; is {HEADER_LENGTH} right?)",
            name,
        )
    values = _from_binary(name, datatype, shape, binary[at : at + size])
    return _Tensor(name, datatype, shape, values), at + size


def _outputs(raw: Any, default_binary: bool) -> dict[str, bool]:
    if raw is None or raw == []:
        return {name: default_binary for name in OUTPUTS}
    if not isinstance(raw, list):
        raise _bad("outputs must be a list")
    out: dict[str, bool] = {}
    for item in raw:
        name = item.get("name") if isinstance(item, dict) else None
        if name not in OUTPUTS:
            raise _bad(
                f"unknown output tensor {shown(name)}; this model gives {', '.join(OUTPUTS)}",
                str(name),
            )
        if name in out:
            raise _bad(f"output {name!r} is requested twice", name)
        params = _dict(item.get("parameters"), f"output {name!r}: parameters")
        _no_shared_memory(params, "output", name)
        if params.get("classification"):
            raise _bad(f"output {name!r}: classification is not supported", name)
        binary = params.get("binary_data", default_binary)
        if not isinstance(binary, bool):
            raise _bad(f"output {name!r}: binary_data must be true or false", name)
        out[name] = binary
    return out


def parse_infer(body: bytes, header: str | None) -> _Call:
    """An inference request body (JSON, or JSON + binary tensor data) checked for form."""
    head, binary = _split(body, header)
    try:
        doc = orjson.loads(head)
    except orjson.JSONDecodeError as exc:
        # Python's json (tritonclient's) writes NaN / Infinity for such floats: read those
        # (a masked-out point may well be NaN); anything else is refused with orjson's words
        try:
            doc = json.loads(head)
        except (ValueError, RecursionError):
            raise _bad(f"the inference request is not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise _bad("the inference request must be a JSON object")
    rid = doc.get("id")
    if rid is not None and not isinstance(rid, str):
        raise _bad("id must be a string")
    params = _dict(doc.get("parameters"), "parameters")
    raw_inputs = doc.get("inputs")
    if not isinstance(raw_inputs, list) or not raw_inputs:
        raise _bad("inputs must be a non-empty list of tensors")
    inputs: dict[str, _Tensor] = {}
    at = 0
    for raw in raw_inputs:
        tensor, at = _input(raw, binary, at)
        if tensor.name in inputs:
            raise _bad(f"input {tensor.name!r} is given twice", tensor.name)
        inputs[tensor.name] = tensor
    if at != len(binary):
        raise _bad(
            f"{len(binary) - at} bytes of binary data follow the inputs' binary_data_size "
            f"(is {HEADER_LENGTH} right?)"
        )
    default_binary = params.get("binary_data_output", False)
    if not isinstance(default_binary, bool):
        raise _bad("parameter binary_data_output must be true or false", "binary_data_output")
    return _Call(rid, params, inputs, _outputs(doc.get("outputs"), default_binary))


def _scalar(call: _Call, name: str) -> int | None:
    """steps / num_samples / seed from a parameter or a one-element integer tensor."""
    tensor = call.inputs.get(name)
    param = call.parameters.get(name)
    if tensor is not None and param is not None:
        raise _bad(f"{name} is given both as a parameter and as an input tensor", name)
    if tensor is not None:
        values = np.asarray(tensor.values).reshape(-1)
        if values.size != 1:
            raise _bad(f"input {name!r}: one value expected, got shape {list(tensor.shape)}", name)
        value = int(values[0])
    elif param is not None:
        if not _is_int(param):
            raise _bad(f"parameter {name} must be an integer, got {shown(param)}", name)
        value = param
    else:
        return None
    if name != "seed" and value < 1:
        raise _bad(f"{name} must be >= 1, got {value}", name)
    return value


def _agents(call: _Call) -> tuple[list[tuple[str, np.ndarray]], list[str] | None]:
    """(id, observed history) per agent and the targets, from the tensors."""
    hist = call.inputs.get("history")
    if hist is None:
        raise _bad("input 'history' is required: FP32 [agents, history, 2]", "history")
    arr = np.asarray(hist.values)
    if arr.ndim != 3 or arr.shape[2] != 2 or arr.shape[0] < 1:
        raise _bad(
            f"input 'history': shape {list(hist.shape)}, expected [agents, history, 2] "
            "with at least one agent",
            "history",
        )
    a, t = arr.shape[:2]
    if t < 1:
        raise _bad(f"input 'history': shape {list(hist.shape)} has no points", "history")
    ids: list[str] = [str(i) for i in range(a)]
    if "ids" in call.inputs:
        given = call.inputs["ids"]
        if given.shape != (a,):
            raise _bad(
                f"input 'ids': shape {list(given.shape)}, expected [{a}] (one per agent of "
                "history)",
                "ids",
            )
        ids = list(given.values)
    mask = call.inputs.get("mask")
    if mask is None:
        agents = [(ids[i], arr[i]) for i in range(a)]
    else:
        m = np.asarray(mask.values)
        if m.shape != (a, t):
            raise _bad(
                f"input 'mask': shape {list(mask.shape)}, expected [{a}, {t}] (as history's "
                "first two dimensions)",
                "mask",
            )
        observed = m.sum(axis=1)
        agents = []
        for i in range(a):
            first = t - int(observed[i])
            if not m[i, first:].all():
                raise _bad(
                    f"input 'mask': mask[{i}] must mark the agent's most recent points, "
                    "contiguous up to the last one (a point can be missing only before the "
                    "first observed one)",
                    "mask",
                )
            agents.append((ids[i], arr[i, first:]))
    targets = None
    if "targets" in call.inputs:
        tt = call.inputs["targets"]
        if len(tt.shape) != 1:
            raise _bad(f"input 'targets': shape {list(tt.shape)}, expected [k]", "targets")
        targets = list(tt.values)
    return agents, targets


def _deadline(call: _Call, header: str | None, t0: float) -> float | None:
    """The compute deadline from X-Request-Timeout-Ms and the ``timeout`` parameter
    (Triton's: microseconds), the earlier of the two."""
    deadlines = []
    if header is not None:
        try:
            ms = float(header)
        except ValueError:
            ms = math.nan
        if not math.isfinite(ms) or ms <= 0:
            raise ServiceError(
                "bad_request",
                "X-Request-Timeout-Ms must be a number of milliseconds > 0",
                "X-Request-Timeout-Ms",
            )
        deadlines.append(t0 + ms / 1000.0)
    timeout = call.parameters.get("timeout")
    if timeout is not None:
        if not _is_int(timeout) or not 0 < timeout <= MAX_TIMEOUT_US:
            raise _bad(
                f"parameter timeout must be an integer in 1..{MAX_TIMEOUT_US} (microseconds)",
                "timeout",
            )
        deadlines.append(t0 + timeout / 1e6)
    return min(deadlines) if deadlines else None


def _version_steps(plane: DataPlane, name: str, version: str) -> int:
    """The step count that ``version`` of ``name`` serves, or 404."""
    plane.store.check_available(name)
    summary = plane.store.get(name).summary
    for steps, v in summary.servable.items():
        if v == version:
            return steps
    served = ", ".join(f"{v} ({k} steps)" for k, v in summary.servable.items())
    why = (
        "is in the registry but not served"
        if version in summary.versions
        else "is not a version of it"
    )
    raise ServiceError(
        "not_found",
        f"version {shown(version)} of model {shown(name)} {why}; it serves {served}",
        "version",
    )


def build_request(
    plane: DataPlane, name: str, version: str | None, call: _Call, deadline: float | None
) -> PredictRequest:
    agents, targets = _agents(call)
    steps = _scalar(call, "steps")
    if version is not None:
        served = _version_steps(plane, name, version)
        if steps is not None and steps != served:
            raise _bad(
                f"steps {steps} conflicts with version {version!r}, which serves {served} steps",
                "steps",
            )
        steps = served
    sequence = call.parameters.get("sequence_id")
    if sequence not in (None, 0, ""):
        raise _bad("sequence_id: this model is not stateful (no sequence batching)")
    return PredictRequest(
        agents=agents,
        model=name,
        steps=steps,
        num_samples=_scalar(call, "num_samples"),
        seed=_scalar(call, "seed"),
        targets=targets,
        deadline=deadline,
        dt=_dt(call),
    )


def _dt(call: _Call) -> float | None:
    """The request parameter ``dt`` (seconds between history points), checked against
    the model's by the data plane."""
    value = call.parameters.get("dt")
    if value is None:
        return None
    try:
        dt = float(value) if not isinstance(value, bool) else math.nan
    except (TypeError, ValueError, OverflowError):  # a string, or an integer past float
        dt = math.nan
    if not isinstance(value, int | float) or not math.isfinite(dt):
        raise _bad(f"parameter dt must be a number of seconds, got {shown(value)}", "dt")
    return dt


# -- the response ----------------------------------------------------------------
def _bytes_tensor(values: list[str]) -> bytes:
    parts = []
    for v in values:
        b = v.encode("utf-8")
        parts.append(struct.pack("<I", len(b)))
        parts.append(b)
    return b"".join(parts)


def encode_response(res: PredictResult, call: _Call) -> Response:
    outputs: list[dict[str, Any]] = []
    chunks: list[bytes] = []
    for name, binary in call.outputs.items():
        if name == "samples":
            arr = np.ascontiguousarray(res.samples, dtype="<f4")
            entry: dict[str, Any] = {"name": name, "datatype": "FP32", "shape": list(arr.shape)}
            if binary:
                chunks.append(arr.tobytes())
            else:
                entry["data"] = arr.reshape(-1)
        else:
            entry = {"name": name, "datatype": "BYTES", "shape": [len(res.ids)]}
            if binary:
                chunks.append(_bytes_tensor(res.ids))
            else:
                entry["data"] = list(res.ids)
        if binary:
            entry["parameters"] = {"binary_data_size": len(chunks[-1])}
        outputs.append(entry)
    doc: dict[str, Any] = {"model_name": res.model, "model_version": res.version}
    if call.id is not None:
        doc["id"] = call.id
    doc["parameters"] = {
        "steps": res.steps,
        "num_samples": res.num_samples,
        "dt": res.dt,
        "horizon": res.horizon,
    }
    doc["outputs"] = outputs
    # float32 samples as the shortest decimal that reads back to the same float32
    head = orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)
    if not chunks:
        return Response(head, media_type="application/json")
    return Response(
        b"".join([head, *chunks]),
        media_type="application/octet-stream",
        headers={HEADER_LENGTH: str(len(head))},
    )


# -- metadata ----------------------------------------------------------------------
def _summary(plane: DataPlane, name: str) -> ModelSummary:
    plane.store.check_available(name)  # loading / failed: 503 (unknown passes to get)
    return plane.store.get(name).summary


def model_metadata(plane: DataPlane, name: str, version: str | None) -> dict[str, Any]:
    summary = _summary(plane, name)
    if version is not None:
        _version_steps(plane, name, version)
    servable = summary.servable
    return {
        "name": summary.name,
        "versions": [servable[k] for k in sorted(servable, reverse=True)],
        "platform": PLATFORM,
        "inputs": [
            {"name": n, "datatype": dt, "shape": shape} for n, (_, dt, shape) in INPUTS.items()
        ],
        "outputs": [
            {"name": "samples", "datatype": "FP32", "shape": [-1, -1, summary.horizon, 2]},
            {"name": "ids", "datatype": "BYTES", "shape": [-1]},
        ],
        # beside the spec's fields: what the tensors mean for this model
        "parameters": {
            "dt": summary.dt,
            "history": summary.history,
            "horizon": summary.horizon,
            "default_steps": summary.default_steps,
            "steps_by_version": {v: k for k, v in servable.items()},
        },
    }


# -- routes --------------------------------------------------------------------------
async def _guarded(fn: Callable[[], Awaitable[Response] | Response]) -> Response:
    """Every /v2 failure in the V2 shape, never FastAPI's or /v1's envelope."""
    try:
        out = fn()
        return await out if inspect.isawaitable(out) else out
    except ServiceError as exc:
        return _error(_renamed(exc))
    except Exception as exc:  # a bug: still the V2 shape, logged
        log.exception("unhandled error in a /v2 handler", exc_info=exc)
        return _error(ServiceError("internal", f"internal error ({type(exc).__name__})"))


async def _infer(plane: DataPlane, name: str, version: str | None, request: Request) -> Response:
    t0 = time.monotonic()
    counted = PredictRequest(agents=(), model=name)  # labels a refusal with its model
    try:
        plane.admit()  # draining, or overloaded: refuse before any parsing
        _summary(plane, name)  # an unknown model is 404 whatever the body (as Triton)
        body = await request.body()
        call = parse_infer(body, request.headers.get(HEADER_LENGTH))
        deadline = _deadline(call, request.headers.get(TIMEOUT_HEADER), t0)
        req = build_request(plane, name, version, call, deadline)
    except ServiceError as exc:
        plane.record_rejection(PROTOCOL, exc.code, counted)
        raise
    res = await plane.predict(req, protocol=PROTOCOL, received=t0)
    if version is not None and res.version != version:  # a reload switched it meanwhile
        raise ServiceError(
            "unavailable", f"version {version!r} was replaced by a reload", retry_after_s=1.0
        )
    return encode_response(res, call)


def register(app: FastAPI, plane: DataPlane) -> None:
    """Add /v2 (server metadata), /v2/health/live|ready and
    /v2/models/{name}[/versions/{version}][/ready|/infer]."""

    @app.get("/v2", tags=["v2"])
    async def server_metadata() -> Response:
        return _json({"name": "cddm", "version": __version__, "extensions": ["binary_tensor_data"]})

    @app.get("/v2/health/live", tags=["v2"])
    async def live() -> Response:
        return _json({"live": True})

    @app.get("/v2/health/ready", tags=["v2"])
    async def ready() -> Response:
        ok = plane.ready  # as /readyz
        return _json({"ready": ok}, 200 if ok else 503)

    async def _metadata(name: str, version: str | None) -> Response:
        return await _guarded(lambda: _json(model_metadata(plane, name, version)))

    @app.get("/v2/models/{name}", tags=["v2"])
    async def metadata(name: str) -> Response:
        return await _metadata(name, None)

    @app.get("/v2/models/{name}/versions/{version}", tags=["v2"])
    async def version_metadata(name: str, version: str) -> Response:
        return await _metadata(name, version)

    def _model_ready(name: str, version: str | None) -> Response:
        _summary(plane, name)
        if version is not None:
            _version_steps(plane, name, version)
        if plane.draining:
            raise ServiceError("unavailable", "server is shutting down", retry_after_s=1.0)
        return _json({"name": name, "ready": True})

    @app.get("/v2/models/{name}/ready", tags=["v2"])
    async def model_ready(name: str) -> Response:
        return await _guarded(lambda: _model_ready(name, None))

    @app.get("/v2/models/{name}/versions/{version}/ready", tags=["v2"])
    async def version_ready(name: str, version: str) -> Response:
        return await _guarded(lambda: _model_ready(name, version))

    @app.post("/v2/models/{name}/infer", tags=["v2"])
    async def infer(name: str, request: Request) -> Response:
        return await _guarded(lambda: _infer(plane, name, None, request))

    @app.post("/v2/models/{name}/versions/{version}/infer", tags=["v2"])
    async def version_infer(name: str, version: str, request: Request) -> Response:
        return await _guarded(lambda: _infer(plane, name, version, request))

    @app.api_route(
        "/v2/{path:path}",
        methods=["GET", "POST", "PUT", "DELETE", "PATCH"],
        include_in_schema=False,
    )
    async def unknown(path: str, request: Request) -> Response:
        message = f"no V2 endpoint {request.method} {shown('/v2/' + path)}"
        return _error(ServiceError("not_found", message))
