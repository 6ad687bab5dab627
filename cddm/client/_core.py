"""What the sync and asyncio clients share: the prepared request, the answers'
types, their parsing from either protocol, and the retry policy."""

from __future__ import annotations

import json
import math
import random
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cddm.client.errors import (
    CddmError,
    ConnectionFailed,
    InternalError,
    InvalidArgument,
    ResourceExhausted,
    Unavailable,
)

MIN_HISTORY = 2  # the service's minimum: two points give a velocity
MAX_SEED = 2**64 - 1
MAX_UINT32 = 2**32 - 1


@dataclass(frozen=True)
class Prediction:
    """One answer: ``samples[id]`` is a float32 ``[num_samples, horizon, 2]`` array of
    future positions in metres, in the frame of the histories (the world frame), one
    row per ``dt`` seconds after the last history point."""

    model: str
    version: str
    steps: int
    num_samples: int
    dt: float
    horizon: int
    samples: dict[Any, np.ndarray]


@dataclass(frozen=True)
class ModelInfo:
    """A served model (``/v1/models``, ``ListModels``). ``servable`` maps a step count
    to the registry version serving it; ``state`` is None over gRPC (not reported)."""

    name: str
    versions: list[str]
    servable: dict[int, str]
    default_steps: int
    dt: float
    history: int
    horizon: int
    parameters: int
    metrics: dict[str, Any] = field(default_factory=dict)
    sampler: str = ""
    state: str | None = None
    data_terms: str = ""  # the training data's terms (nuScenes: non-commercial)


@dataclass(frozen=True)
class RetryPolicy:
    """Retries of shed (429, RESOURCE_EXHAUSTED) and unavailable (503, UNAVAILABLE)
    answers, nothing else: attempt k (from 1) waits ``initial_backoff_s * multiplier**(k-1)``
    capped at ``max_backoff_s``, less a random part up to ``jitter`` of it, and at least
    the server's Retry-After. At most ``max_attempts`` calls and ``max_elapsed_s`` seconds
    in all (and never past the call's timeout): a wait that would end later is not
    started, the last error is raised. ``retry_connection_failures``: also retry when no
    connection could be made (refused, unreachable: the request never reached a server).
    """

    max_attempts: int = 4
    initial_backoff_s: float = 0.05
    max_backoff_s: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.5
    max_elapsed_s: float = 10.0
    retry_connection_failures: bool = False

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be >= 1")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError("jitter must be in [0, 1]")
        if self.initial_backoff_s < 0 or self.max_backoff_s < 0 or self.multiplier < 1:
            raise ValueError("backoffs must be >= 0 and multiplier >= 1")

    @classmethod
    def none(cls) -> RetryPolicy:
        """One attempt, no retry."""
        return cls(max_attempts=1)

    def retryable(self, exc: CddmError) -> bool:
        if isinstance(exc, ConnectionFailed):
            return self.retry_connection_failures
        return isinstance(exc, ResourceExhausted | Unavailable)

    def delay(
        self,
        exc: CddmError,
        attempt: int,
        elapsed_s: float,
        remaining_s: float | None,
        rng: random.Random | None = None,
    ) -> float | None:
        """Seconds to wait before attempt ``attempt + 1`` after ``exc``, or None to give up."""
        if attempt >= self.max_attempts or not self.retryable(exc):
            return None
        backoff = min(self.max_backoff_s, self.initial_backoff_s * self.multiplier ** (attempt - 1))
        wait = backoff * (1.0 - self.jitter * (rng or random).random())
        if exc.retry_after is not None:
            wait = max(wait, exc.retry_after)
        if elapsed_s + wait > self.max_elapsed_s:
            return None
        if remaining_s is not None and wait >= remaining_s:
            return None
        return wait


def _positive(name: str, value: int | None, top: int = MAX_UINT32) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 1 <= value <= top:
        raise InvalidArgument(f"{name} must be an integer in 1..{top}, got {value!r}", field=name)
    return int(value)


@dataclass
class PreparedRequest:
    """A validated predict request: ``wire_ids[i]`` is the string id sent for the
    caller's key ``keys[i]``; ``histories[i]`` a float64 ``[T, 2]`` array."""

    keys: list[Any]
    wire_ids: list[str]
    histories: list[np.ndarray]
    steps: int | None
    num_samples: int | None
    seed: int | None
    targets: list[str] | None
    model: str | None
    dt: float | None = None

    def key_of(self, wire_id: str) -> Any:
        return self._by_wire[wire_id]

    def __post_init__(self) -> None:
        self._by_wire = dict(zip(self.wire_ids, self.keys, strict=True))
        self._json: bytes | None = None
        self._message: Any = None

    def json(self) -> bytes:
        """The REST body (encoded once, whatever the number of attempts)."""
        if self._json is None:
            self._json = self._encode_json()
        return self._json

    def message(self) -> Any:
        """The gRPC ``cddm.v1.PredictRequest`` (built once)."""
        if self._message is None:
            self._message = self._encode_proto()
        return self._message

    def _encode_json(self) -> bytes:
        body: dict[str, Any] = {
            "agents": [
                {"id": i, "history": h.tolist()}
                for i, h in zip(self.wire_ids, self.histories, strict=True)
            ]
        }
        for name in ("model", "steps", "num_samples", "seed", "targets", "dt"):
            value = getattr(self, name)
            if value is not None:
                body[name] = value
        return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()

    def _encode_proto(self) -> Any:
        from cddm.client import _proto

        req = _proto.PredictRequest(
            model=self.model or "",
            steps=self.steps or 0,
            num_samples=self.num_samples or 0,
            agents=[
                _proto.Agent(id=i, history=h.astype(np.float32).ravel().tolist())
                for i, h in zip(self.wire_ids, self.histories, strict=True)
            ],
            targets=self.targets or [],
        )
        if self.seed is not None:
            req.seed = self.seed
        if self.dt is not None:
            req.dt = self.dt
        return req


def _wire_id(key: Any, where: str) -> str:
    if isinstance(key, bool) or not isinstance(key, str | int | np.integer):
        raise InvalidArgument(f"agent id {key!r} must be a string or an integer", field=where)
    wire = str(key)
    if not wire:
        raise InvalidArgument("agent ids must not be empty", field=where)
    return wire


def prepare(
    histories: Mapping[Any, Any],
    *,
    steps: int | None,
    num_samples: int | None,
    seed: int | None,
    targets: Iterable[Any] | None,
    model: str | None,
    dt: float | None = None,
) -> PreparedRequest:
    """Check a predict call's arguments before anything is sent: each history an
    ``[T, 2]`` array of finite numbers with T >= 2 (the error names the agent), ids
    strings or integers (sent as strings; the answer is keyed by the caller's keys)."""
    if not isinstance(histories, Mapping):
        raise InvalidArgument(
            "histories must be a mapping of agent id -> [T, 2] positions", field="agents"
        )
    if not histories:
        raise InvalidArgument("histories must not be empty", field="agents")
    keys: list[Any] = []
    wire_ids: list[str] = []
    arrays: list[np.ndarray] = []
    seen: dict[str, Any] = {}
    for i, (key, raw) in enumerate(histories.items()):
        wire = _wire_id(key, f"agents[{i}].id")
        if wire in seen:
            raise InvalidArgument(
                f"agent ids {seen[wire]!r} and {key!r} are both sent as {wire!r}",
                field=f"agents[{i}].id",
            )
        seen[wire] = key
        where = f"agents[{i}].history"
        try:
            arr = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            exc = InvalidArgument(
                f"history of agent {key!r} must be numbers, [[x, y], ...] (metres)", field=where
            )
            exc.agent_id = key
            raise exc from None
        problem = None
        if arr.ndim != 2 or arr.shape[1] != 2:
            problem = f"must have shape [T, 2] (oldest first, metres), got shape {arr.shape}"
        elif arr.shape[0] < MIN_HISTORY:
            problem = f"has {arr.shape[0]} points; at least {MIN_HISTORY} are needed"
        elif not np.isfinite(arr).all():
            problem = "contains NaN or infinite values"
        if problem is not None:
            exc = InvalidArgument(f"history of agent {key!r} {problem}", field=where)
            exc.agent_id = key
            raise exc
        keys.append(key)
        wire_ids.append(wire)
        arrays.append(arr)
    wire_targets: list[str] | None = None
    if targets is not None:
        if isinstance(targets, str | bytes):
            raise InvalidArgument("targets must be a list of agent ids", field="targets")
        by_key = dict(zip(keys, wire_ids, strict=True))
        wire_targets = []
        for j, t in enumerate(targets):
            try:
                wire_targets.append(by_key[t])
            except (KeyError, TypeError):
                raise InvalidArgument(
                    f"target {t!r} is not an agent of the request", field=f"targets[{j}]"
                ) from None
        if not wire_targets:
            wire_targets = None  # as the service reads an empty list: every agent
    if seed is not None and (
        isinstance(seed, bool)
        or not isinstance(seed, int | np.integer)
        or not 0 <= seed <= MAX_SEED
    ):
        raise InvalidArgument(f"seed must be an integer in 0..2^64-1, got {seed!r}", field="seed")
    if model is not None and not isinstance(model, str):
        raise InvalidArgument(f"model must be a string, got {model!r}", field="model")
    if dt is not None:
        try:  # numpy scalars too; a string or an integer past float is refused below
            seconds = math.nan if isinstance(dt, bool | str | bytes) else float(dt)
        except (TypeError, ValueError, OverflowError):
            seconds = math.nan
        if not math.isfinite(seconds) or seconds <= 0:
            raise InvalidArgument(
                f"dt must be a positive number of seconds, got {dt!r}", field="dt"
            )
        dt = seconds
    return PreparedRequest(
        keys=keys,
        wire_ids=wire_ids,
        histories=arrays,
        steps=_positive("steps", steps),
        num_samples=_positive("num_samples", num_samples),
        seed=None if seed is None else int(seed),
        targets=wire_targets,
        model=model or None,
        dt=None if dt is None else float(dt),
    )


def bad_answer(why: str, protocol: str) -> CddmError:
    return InternalError(f"unexpected answer from the service: {why}", protocol=protocol)


def _shaped(values: Any, n: int, horizon: int, wire_id: str, protocol: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float32)
    if arr.size != n * horizon * 2:
        raise bad_answer(
            f"agent {wire_id!r} has {arr.size} values, not {n} x {horizon} x 2", protocol
        )
    return arr.reshape(n, horizon, 2)


def prediction_from_json(body: Any, req: PreparedRequest) -> Prediction:
    try:
        n, horizon = int(body["num_samples"]), int(body["horizon"])
        samples = {
            req.key_of(p["id"]): _shaped(p["samples"], n, horizon, p["id"], "rest")
            for p in body["predictions"]
        }
        return Prediction(
            model=str(body["model"]),
            version=str(body["version"]),
            steps=int(body["steps"]),
            num_samples=n,
            dt=float(body["dt"]),
            horizon=horizon,
            samples=samples,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise bad_answer(f"{type(exc).__name__}: {exc}", "rest") from None


def prediction_from_proto(res: Any, req: PreparedRequest) -> Prediction:
    n, horizon = int(res.num_samples), int(res.horizon)
    try:
        samples = {
            req.key_of(p.id): _shaped(p.samples, n, horizon, p.id, "grpc") for p in res.predictions
        }
    except KeyError as exc:
        raise bad_answer(f"unknown agent id {exc}", "grpc") from None
    return Prediction(
        model=res.model,
        version=res.version,
        steps=int(res.steps),
        num_samples=n,
        # dt travels as a float32: 0.4 reads back as 0.4000000059604645
        dt=float(f"{res.dt:.7g}"),
        horizon=horizon,
        samples=samples,
    )


def models_from_json(body: Any) -> list[ModelInfo]:
    try:
        return [
            ModelInfo(
                name=m["name"],
                versions=list(m.get("versions", [])),
                servable={int(s["steps"]): s["version"] for s in m.get("servable", [])},
                default_steps=int(m["default_steps"]),
                dt=float(m["dt"]),
                history=int(m["history"]),
                horizon=int(m["horizon"]),
                parameters=int(m.get("parameters", 0)),
                metrics=dict(m.get("metrics") or {}),
                sampler=str(m.get("sampler", "")),
                state=m.get("state"),
                data_terms=str(m.get("data_terms", "")),
            )
            for m in body["models"]
        ]
    except (KeyError, TypeError, ValueError) as exc:
        raise bad_answer(f"{type(exc).__name__}: {exc}", "rest") from None


def models_from_proto(res: Any) -> list[ModelInfo]:
    out = []
    for m in res.models:
        try:
            metrics = json.loads(m.metrics_json) if m.metrics_json else {}
        except ValueError:
            metrics = {}
        out.append(
            ModelInfo(
                name=m.name,
                versions=list(m.versions),
                servable={int(s.steps): s.version for s in m.servable},
                default_steps=int(m.default_steps),
                dt=float(f"{m.dt:.7g}"),
                history=int(m.history),
                horizon=int(m.horizon),
                parameters=int(m.parameters),
                metrics=metrics,
                sampler=m.sampler,
                data_terms=m.data_terms,
            )
        )
    return out


def timeout_ms(remaining_s: float) -> str:
    """The X-Request-Timeout-Ms header for ``remaining_s`` seconds (at least 1 ms)."""
    return str(max(1, math.floor(remaining_s * 1000.0)))
