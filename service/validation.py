"""Turn a raw :class:`PredictRequest` into :class:`Work`, or a ServiceError
naming the offending field. Shared by REST and gRPC, so both protocols give
the same messages."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cddm.data.neighbours import NEIGHBOUR_RADIUS, pad_histories, scene_neighbours
from service.errors import ServiceError, invalid, shown
from service.models import LoadedModel, ModelStore
from service.schemas import PredictRequest, Work
from service.settings import Settings

DEFAULT_SAMPLES = 20
MIN_HISTORY = 2  # two points give a velocity
MAX_SEED = 2**64 - 1
MAX_ABS_COORD = 1e5  # metres; far beyond any scene, keeps float32 features finite


def _history(raw: Any, field: str, max_len: int) -> np.ndarray:
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond float64
        raise invalid(field, f"{field} must be numbers: [[x, y], ...]") from None
    if arr.ndim == 1:  # packed x0, y0, x1, y1, ... (gRPC)
        if arr.shape[0] % 2:
            raise invalid(
                field, f"{field} has {arr.shape[0]} values; packed x, y pairs need an even count"
            )
        arr = arr.reshape(-1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise invalid(field, f"{field} must be a list of [x, y] points, got shape {arr.shape}")
    if not MIN_HISTORY <= arr.shape[0] <= max_len:
        raise invalid(
            field, f"{field} has {arr.shape[0]} points; this model takes {MIN_HISTORY} to {max_len}"
        )
    if not np.isfinite(arr).all():
        raise invalid(field, f"{field} contains NaN or infinite values")
    if np.abs(arr).max() > MAX_ABS_COORD:
        raise invalid(field, f"{field} has coordinates beyond {MAX_ABS_COORD:g} m")
    return arr


def _uniform_histories(agents: list[Any], max_len: int) -> np.ndarray | None:
    """All histories as one float64 ``[A, n, 2]`` array when they have one length and
    pass every check of :func:`_history` (the usual request: one conversion and one
    check for all agents); None otherwise, and the per-agent checks name the field."""
    try:
        arr = np.asarray([h for _, h in agents], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # ragged, or not numbers
        return None
    if arr.ndim == 2 and arr.shape[1] % 2 == 0:  # packed x0, y0, x1, y1, ... (gRPC)
        arr = arr.reshape(arr.shape[0], -1, 2)
    if arr.ndim != 3 or arr.shape[2] != 2 or not MIN_HISTORY <= arr.shape[1] <= max_len:
        return None
    if not np.isfinite(arr).all() or np.abs(arr).max() > MAX_ABS_COORD:
        return None
    return arr


def _scalars(
    req: PredictRequest, store: ModelStore, settings: Settings
) -> tuple[str, LoadedModel, int, int]:
    """The model, its loaded versions, the step count and the sample count of ``req``."""
    name = req.model or settings.default_model
    loaded = store.get(name)
    default = loaded.summary.default_steps
    steps = default if req.steps in (None, 0) else int(req.steps)  # type: ignore[arg-type]
    if steps not in loaded.by_steps:
        served = ", ".join(str(k) for k in sorted(loaded.by_steps, reverse=True))
        raise invalid(
            "steps", f"model {shown(name)} does not serve {steps} steps; it serves {served}"
        )
    n = DEFAULT_SAMPLES if req.num_samples in (None, 0) else int(req.num_samples)  # type: ignore[arg-type]
    if not 1 <= n <= settings.max_samples:
        raise invalid("num_samples", f"num_samples must be in 1..{settings.max_samples}, got {n}")
    if req.seed is not None and (
        isinstance(req.seed, bool) or not isinstance(req.seed, int) or not 0 <= req.seed <= MAX_SEED
    ):
        raise invalid("seed", f"seed must be an integer in 0..2^64-1, got {shown(req.seed)}")
    _check_dt(req.dt, name, loaded, store, settings.default_model)
    return name, loaded, steps, n


def _check_dt(
    dt: Any, name: str, loaded: LoadedModel, store: ModelStore, default_name: str | None
) -> None:
    """A client that says how far apart its history points are must match the model's
    rate: 8 points of pedestrians at 0.4 s are not 8 points of vehicles at 0.5 s, and
    nothing in the positions tells them apart. A request that says nothing is taken at
    the default model's rate, so one that names a model of another rate without ``dt``
    is refused (a pedestrian client's history sent to the vehicle model, say): where
    several rates are served, the rate must be said to reach the others."""
    want = float(loaded.summary.dt)
    if dt is None:
        if name == default_name:
            return
        # the default model's rate from its card, even while it is down: whether this
        # request is refused must not depend on the default model's health
        base_dt = store.rate(default_name)
        if base_dt is not None and math.isclose(base_dt, want, rel_tol=1e-5):
            return
        if base_dt is None and all(
            math.isclose(r, want, rel_tol=1e-5) for r in store.rates.values()
        ):
            return  # no default model in the registry, and all of it has this rate
        base = (
            f"the rate of the default model {shown(default_name)} ({base_dt:g} s)"
            if base_dt is not None
            else "no one rate (the registry's models differ)"
        )
        raise invalid(
            "dt",
            f"model {shown(name)} takes histories spaced {want:g} s ({1 / want:g} Hz); a "
            f"request without dt is taken at {base}: send dt={want:g} with histories "
            "at this model's rate",
        )
    if isinstance(dt, bool) or not isinstance(dt, int | float) or not math.isfinite(dt) or dt <= 0:
        raise invalid("dt", f"dt must be a positive number of seconds, got {shown(dt)}")
    if math.isclose(float(dt), want, rel_tol=1e-5):
        return
    others = [
        m
        for m, lm in sorted(store.models.items())
        if math.isclose(float(dt), lm.summary.dt, rel_tol=1e-5)
    ]
    hint = f"; model(s) for that rate: {', '.join(others)}" if others else ""
    raise invalid(
        "dt",
        f"model {shown(name)} takes histories spaced {want:g} s ({1 / want:g} Hz); the request "
        f"says {float(dt):g} s: resample the histories, or choose a model for that rate{hint}",
    )


def _check_id(aid: Any, field: str) -> None:
    """An agent id: a non-empty string of valid text (a lone surrogate, which JSON's
    escapes can carry, cannot be written back in an answer)."""
    if not isinstance(aid, str) or not aid:
        raise invalid(field, f"{field} must be a non-empty string")
    if not aid.isascii():
        try:
            aid.encode("utf-8")
        except UnicodeEncodeError:
            raise invalid(field, f"{field} is not valid text (a lone surrogate?)") from None


def _too_costly(agents: int, n: int, steps: int, settings: Settings) -> ServiceError:
    return ServiceError(
        "invalid_argument",
        f"the request costs {agents} target agents x {n} samples x {steps} steps = "
        f"{agents * n * steps:,}, over this server's limit of {settings.max_request_cost:,} "
        "(CDDM_MAX_REQUEST_COST): fewer samples, fewer steps or fewer targets",
        "num_samples",
    )


def _agents(
    req: PredictRequest, settings: Settings, max_len: int
) -> tuple[list[str], np.ndarray | list[np.ndarray]]:
    """The agent ids and their float64 histories in request order: one ``[A, n, 2]``
    array when all have one length (the usual request), else a list of ``[n_i, 2]``."""
    agents = list(req.agents)
    if not agents:
        raise invalid("agents", "agents must not be empty")
    if len(agents) > settings.max_agents:
        raise invalid("agents", f"{len(agents)} agents exceed the limit of {settings.max_agents}")
    ids: list[str] = []
    hists: list[np.ndarray] = []
    seen: set[str] = set()
    fast = _uniform_histories(agents, max_len)
    if fast is not None:  # every check passed on the whole array: only the ids are left
        for i, (aid, _) in enumerate(agents):
            _check_id(aid, f"agents[{i}].id")
            if aid in seen:
                raise invalid(f"agents[{i}].id", f"duplicate agent id {shown(aid)}")
            seen.add(aid)
            ids.append(aid)
        return ids, fast
    for i, (aid, hist) in enumerate(agents):
        _check_id(aid, f"agents[{i}].id")
        if aid in seen:
            raise invalid(f"agents[{i}].id", f"duplicate agent id {shown(aid)}")
        seen.add(aid)
        ids.append(aid)
        hists.append(_history(hist, f"agents[{i}].history", max_len))
    return ids, hists


def _targets(req: PredictRequest, ids: list[str]) -> list[str]:
    if not req.targets:
        return ids
    known = set(ids)
    targets: list[str] = []
    for j, tid in enumerate(req.targets):
        if not isinstance(tid, str) or tid not in known:
            raise invalid(f"targets[{j}]", f"unknown target {shown(tid)}: not an agent id")
        if tid in targets:
            raise invalid(f"targets[{j}]", f"duplicate target {shown(tid)}")
        targets.append(tid)
    return targets


def _scene(
    hists: np.ndarray | list[np.ndarray],
    targets: np.ndarray,
    length: int,
    radius: float = NEIGHBOUR_RADIUS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Model inputs of one scene, by the rules training windows use (cddm.data.neighbours).

    ``hists``: every agent present now, in request order (float64 ``[A, n, 2]``, or a
    list of ``[n_i, 2]``); ``targets``: int ``[A]`` rows of the agents to predict.
    Returns ego float32 ``[A, length, 2]``, ego_mask ``[A, length]``, nbr float32
    ``[A, M, length, 2]`` (``M >= 1``, nearest first) and nbr_mask ``[A, M, length]``.
    """
    if isinstance(hists, np.ndarray) and hists.shape[1] == length:  # all full: no padding
        pos, mask = hists.astype(np.float32), np.ones(hists.shape[:2], bool)
        now = hists[:, -1]
    else:
        pos, mask = pad_histories(list(hists), length)
        now = np.array([h[-1] for h in hists])  # float64, as given
    rows, valid = scene_neighbours(now, targets, radius)
    a, m = len(targets), rows.shape[1]
    nbr = np.zeros((a, max(m, 1), length, 2), np.float32)
    nbr_mask = np.zeros((a, max(m, 1), length), bool)
    if m:
        nbr[:, :m] = np.where(valid[:, :, None, None], pos[rows], np.float32(0))
        nbr_mask[:, :m] = mask[rows] & valid[:, :, None]
    return pos[targets], mask[targets], nbr, nbr_mask


def validate(req: PredictRequest, store: ModelStore, settings: Settings) -> Work:
    """Check every field and build the model inputs (no torch model call here)."""
    name, loaded, steps, n = _scalars(req, store, settings)
    ids, hists = _agents(req, settings, loaded.summary.history)
    targets = _targets(req, ids)
    if len(targets) * n * steps > settings.max_request_cost:
        raise _too_costly(len(targets), n, steps, settings)
    index = {aid: i for i, aid in enumerate(ids)}
    tidx = np.array([index[x] for x in targets], dtype=np.int64)
    version, plan = loaded.by_steps[steps]
    # the model's own neighbour radius (its card: 3 m for pedestrians, 40 m for vehicles)
    radius = plan.config.neighbour_radius
    ego, ego_mask, nbr, nbr_mask = _scene(hists, tidx, loaded.summary.history, radius)
    if req.deadline is not None and math.isnan(req.deadline):
        raise ServiceError("bad_request", "invalid deadline", "X-Request-Timeout-Ms")
    return Work(
        model=name,
        version=version,
        plan=plan,
        steps=steps,
        num_samples=n,
        target_ids=targets,
        ego=ego,
        ego_mask=ego_mask,
        nbr=nbr,
        nbr_mask=nbr_mask,
        seed=req.seed,
        deadline=req.deadline,
    )
