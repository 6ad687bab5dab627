"""Training windows and the prediction service build the same encoder inputs.

One synthetic recording (agents with short histories, a gap, a distance tie,
one neighbour exactly at the radius and one just beyond it, agents with no
future that only count as neighbours) goes through ``cddm.data``
(``build_windows`` + ``collate(rotate=False)``) and, for one time step at a
time, through the service's request path (``service.validation.validate``,
then the batch construction of ``DataPlane._compute``). Every agent present at
t0 is sent in the request, the ones with a training window at t0 are the
targets; the Batch fields must be exactly equal, neighbour slots in the same
order.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cddm.data.ethucy import DT, Recording
from cddm.data.features import Batch, collate
from cddm.data.windows import OBS_LEN, WindowSet, build_windows
from cddm.model.inference import InferencePlan
from cddm.model.trajectory import TrajectoryModel
from cddm.store.registry import Registry
from cddm.training.config import model_config
from service.dataplane import work_batch
from service.models import LoadedModel, ModelStore
from service.schemas import ModelSummary, PredictRequest
from service.settings import Settings
from service.validation import validate
from tests.conftest import TINY

T0 = 10  # the step every special case below is arranged for
STEPS = 31

# ped -> (position at T0, velocity in m/step, steps present). Ego 1 is at the
# origin at T0: ped 2 (1 m) and ped 3 (1 m) tie, ped 4 is at exactly 3 m, ped 5
# at 3.0000001 m (out; float32 would round it to 3.0), ped 6 has a gap.
AGENTS: dict[int, tuple[tuple[float, float], tuple[float, float], list[int]]] = {
    1: ((0.0, 0.0), (0.2, 0.0), list(range(0, STEPS))),
    2: ((1.0, 0.0), (0.15, 0.05), list(range(T0 - 2, STEPS))),  # 3 points at T0
    3: ((0.0, -1.0), (0.25, -0.05), list(range(0, STEPS))),
    4: ((3.0, 0.0), (-0.1, 0.1), list(range(T0 - 1, T0 + 4))),  # 2 points, no future
    5: ((0.0, 3.0000001), (0.0, -0.3), list(range(0, T0 + 2))),  # no future
    6: ((-2.0, 0.5), (0.3, 0.0), [*range(0, 6), *range(7, STEPS)]),  # gap at step 6
    7: ((100.0, 100.0), (0.1, 0.1), list(range(0, STEPS))),  # alone
    8: ((0.5, 2.0), (-0.2, -0.1), list(range(T0 - 5, STEPS))),
}


def _recording() -> Recording:
    rows = []
    for ped, (p0, v, steps) in AGENTS.items():
        for s in steps:
            rows.append((s, ped, p0[0] + v[0] * (s - T0), p0[1] + v[1] * (s - T0)))
    rows.sort()
    return Recording(
        name="parity",
        frames=np.array([r[0] for r in rows], np.int64),
        ped_ids=np.array([r[1] for r in rows], np.int64),
        xy=np.array([[r[2], r[3]] for r in rows], np.float64),
    )


def _history(rec: Recording, ped: int, t0: int) -> list[list[float]]:
    """The contiguous run of ``ped`` ending at ``t0``, at most OBS_LEN points (float64)."""
    xy = {int(f): rec.xy[i] for i, f in enumerate(rec.frames) if rec.ped_ids[i] == ped}
    run = []
    s = t0
    while s in xy and len(run) < OBS_LEN:
        run.append(xy[s].tolist())
        s -= 1
    return run[::-1]


@pytest.fixture(scope="module")
def store() -> ModelStore:
    plan = InferencePlan(TrajectoryModel(model_config(TINY)).eval())
    cfg = plan.config
    summary = ModelSummary(
        name="ped",
        versions=["v1"],
        servable={4: "v1"},
        default_steps=4,
        dt=float(cfg.dt),
        history=int(cfg.history),
        horizon=int(cfg.horizon),
        parameters=0,
    )
    s = ModelStore(Registry("unused"), default_model="ped")
    s.models = {"ped": LoadedModel(summary=summary, by_steps={4: ("v1", plan)})}
    s.loaded = True
    return s


def _served(store: ModelStore, rec: Recording, t0: int, targets: list[int]) -> Batch:
    present = sorted({int(p) for p in rec.ped_ids[rec.frames == t0]})
    req = PredictRequest(
        agents=[(str(p), _history(rec, p, t0)) for p in present],
        targets=[str(p) for p in targets],
        seed=0,
    )
    work = validate(req, store, Settings(registry="unused", default_model="ped"))
    plan = store.get("ped").by_steps[work.steps][1]
    return work_batch([work], plan.config)


def _trained(ws: WindowSet, t0: int) -> tuple[Batch, list[int]]:
    idx = np.flatnonzero(ws.t0 == t0)
    return collate(ws, idx, rotate=False, generator=None, dt=DT), ws.ped_id[idx].tolist()


def _servable_steps(rec: Recording, ws: WindowSet) -> list[int]:
    """Steps with a training window where every present agent has >= 2 points (the
    service takes no 1-point history)."""
    return [
        t0
        for t0 in sorted(set(ws.t0.tolist()))
        if all(
            len(_history(rec, int(p), t0)) >= 2 for p in set(rec.ped_ids[rec.frames == t0].tolist())
        )
    ]


def _assert_same(a: Batch, b: Batch) -> None:
    for name in ("hist", "hist_mask", "nbr", "nbr_mask", "origin"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype, (name, x.shape, y.shape)
        assert torch.equal(x, y), name


def test_service_and_training_build_the_same_encoder_inputs(store: ModelStore) -> None:
    rec = _recording()
    ws = build_windows([rec], full_only=False)
    trained, egos = _trained(ws, T0)
    assert egos == [1, 2, 3, 6, 7, 8]  # 4 and 5 have no future: neighbours only
    # ego 1: 2 and 3 tie at 1 m, 6 and 8 at sqrt(4.25) m (both in agent order), 4 at
    # exactly 3 m; 5 (3.0000001 m) and 7 are out
    w = np.flatnonzero((ws.t0 == T0) & (ws.ped_id == 1))[0]
    now = ws.nbr_hist[ws.nbr_offsets[w] : ws.nbr_offsets[w + 1], -1].tolist()
    assert now == [[1.0, 0.0], [0.0, -1.0], [-2.0, 0.5], [0.5, 2.0], [3.0, 0.0]]
    assert trained.nbr.shape[1] == 5 and bool(trained.nbr_mask[0, :, -1].all())
    assert not trained.hist_mask[1, : OBS_LEN - 3].any()  # ego 2's short history
    _assert_same(_served(store, rec, T0, egos), trained)


def test_parity_holds_at_every_servable_step(store: ModelStore) -> None:
    rec = _recording()
    ws = build_windows([rec], full_only=False)
    steps = _servable_steps(rec, ws)
    assert T0 in steps and len(steps) > 10
    for t0 in steps:
        trained, egos = _trained(ws, t0)
        _assert_same(_served(store, rec, t0, egos), trained)
