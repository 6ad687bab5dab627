"""Turn a raw :class:`PredictRequest` into :class:`Work`, or a ServiceError
naming the offending field. Shared by REST and gRPC, so both protocols give
the same messages."""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from cddm.data.windows import NEIGHBOUR_RADIUS
from service.errors import ServiceError, invalid
from service.models import ModelStore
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


def validate(req: PredictRequest, store: ModelStore, settings: Settings) -> Work:
    """Check every field and build the model inputs (no torch model call here)."""
    name = req.model or settings.default_model
    loaded = store.get(name)
    summ = loaded.summary
    steps = summ.default_steps if req.steps in (None, 0) else int(req.steps)  # type: ignore[arg-type]
    if steps not in loaded.by_steps:
        served = ", ".join(str(k) for k in sorted(loaded.by_steps, reverse=True))
        raise invalid("steps", f"model {name!r} does not serve {steps} steps; it serves {served}")
    n = DEFAULT_SAMPLES if req.num_samples in (None, 0) else int(req.num_samples)  # type: ignore[arg-type]
    if not 1 <= n <= settings.max_samples:
        raise invalid("num_samples", f"num_samples must be in 1..{settings.max_samples}, got {n}")
    if req.seed is not None and (
        isinstance(req.seed, bool) or not isinstance(req.seed, int) or not 0 <= req.seed <= MAX_SEED
    ):
        raise invalid("seed", f"seed must be an integer in 0..2^64-1, got {req.seed!r}")

    agents = list(req.agents)
    if not agents:
        raise invalid("agents", "agents must not be empty")
    if len(agents) > settings.max_agents:
        raise invalid("agents", f"{len(agents)} agents exceed the limit of {settings.max_agents}")
    ids: list[str] = []
    hists: list[np.ndarray] = []
    for i, (aid, hist) in enumerate(agents):
        if not isinstance(aid, str) or not aid:
            raise invalid(f"agents[{i}].id", f"agents[{i}].id must be a non-empty string")
        if aid in ids:
            raise invalid(f"agents[{i}].id", f"duplicate agent id {aid!r}")
        ids.append(aid)
        hists.append(_history(hist, f"agents[{i}].history", summ.history))

    if req.targets:
        targets: list[str] = []
        for j, tid in enumerate(req.targets):
            if tid not in ids:
                raise invalid(f"targets[{j}]", f"unknown target {tid!r}: not an agent id")
            if tid in targets:
                raise invalid(f"targets[{j}]", f"duplicate target {tid!r}")
            targets.append(tid)
    else:
        targets = ids

    t = summ.history
    pos = np.zeros((len(ids), t, 2), np.float32)
    mask = np.zeros((len(ids), t), bool)
    for i, h in enumerate(hists):
        pos[i, t - len(h) :] = h
        pos[i, : t - len(h)] = h[0]  # left padding repeats the earliest point (masked anyway)
        mask[i, t - len(h) :] = True
    now = pos[:, -1]
    index = {aid: i for i, aid in enumerate(ids)}
    tidx = np.array([index[x] for x in targets])
    # Neighbours as in training: the other agents within the radius at the current step.
    dist = np.linalg.norm(now[tidx][:, None, :] - now[None, :, :], axis=-1)  # [A, all]
    near = (dist <= NEIGHBOUR_RADIUS) & (tidx[:, None] != np.arange(len(ids))[None, :])
    m = max(int(near.sum(axis=1).max()), 1)
    nbr = np.zeros((len(targets), m, t, 2), np.float32)
    nbr_mask = np.zeros((len(targets), m, t), bool)
    for a in range(len(targets)):
        js = np.nonzero(near[a])[0]
        js = js[np.argsort(dist[a, js], kind="stable")]
        nbr[a, : len(js)] = pos[js]
        nbr_mask[a, : len(js)] = mask[js]

    seed = req.seed if req.seed is not None else int.from_bytes(os.urandom(8), "little")
    version = loaded.by_steps[steps][0]
    if req.deadline is not None and math.isnan(req.deadline):
        raise ServiceError("bad_request", "invalid deadline", "X-Request-Timeout-Ms")
    return Work(
        model=name,
        version=version,
        steps=steps,
        num_samples=n,
        target_ids=targets,
        ego=pos[tidx],
        ego_mask=mask[tidx],
        nbr=nbr,
        nbr_mask=nbr_mask,
        seed=seed,
        seeded=req.seed is not None,
        deadline=req.deadline,
    )
