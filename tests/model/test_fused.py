"""The fused native sampler computes what TrajectoryModel.sample computes."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
import torch

from cddm.data.features import batch_from_positions, collate
from cddm.model import fused
from cddm.model.inference import InferencePlan
from cddm.model.trajectory import ModelConfig, TrajectoryModel
from tests.model.test_inference import _randomise

BUILT = pytest.mark.skipif(not fused.available(), reason="cddm.model._fused not built")


def _scene(agents: int, neighbours: int, seed: int, frame: str = "world", residual: bool = False):
    gen = torch.Generator().manual_seed(seed)
    ego = torch.cumsum(torch.randn(agents, 8, 2, generator=gen) * 0.3, dim=1)
    nbr = ego[:, None] + torch.randn(agents, neighbours, 8, 2, generator=gen)
    return batch_from_positions(
        ego,
        torch.ones(agents, 8, dtype=torch.bool),
        nbr,
        torch.ones(agents, neighbours, 8, dtype=torch.bool),
        frame=frame,
        cv_residual=residual,
    )


@BUILT
@pytest.mark.parametrize("convention", ["standard", "paper"])
@pytest.mark.parametrize("steps", [1, 2, 4, 7])
def test_fused_matches_model_sample(tiny_model, synthetic_windows, convention, steps) -> None:
    model = TrajectoryModel(replace(tiny_model.config, sampler=convention))
    model.load_state_dict(tiny_model.state_dict())
    model = _randomise(model, steps)
    train, val = synthetic_windows
    for ws in (train, val):  # short, masked histories and full ones
        batch = collate(ws, np.arange(8), rotate=False, generator=None)
        noise = torch.randn(8, 5, 12, 2, generator=torch.Generator().manual_seed(3))
        want = model.sample(batch, num_samples=5, steps=steps, noise=noise)
        got = fused.FusedPlan(model).sample(batch, steps=steps, noise=noise)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@BUILT
@pytest.mark.parametrize(
    ("hidden", "agents", "samples", "steps"),
    [(16, 1, 20, 2), (16, 1, 1, 4), (16, 3, 7, 2), (16, 64, 20, 2), (8, 5, 13, 3), (32, 2, 9, 4)],
)
def test_fused_at_student_sizes(hidden, agents, samples, steps) -> None:
    """Lane counts that are and are not multiples of 8, widths 16-64, up to a 64-agent scene."""
    torch.manual_seed(hidden)
    model = _randomise(TrajectoryModel(ModelConfig().with_hidden(hidden)), agents)
    batch = _scene(agents, 5, seed=samples)
    noise = torch.randn(agents, samples, 12, 2, generator=torch.Generator().manual_seed(steps))
    want = model.sample(batch, num_samples=samples, steps=steps, noise=noise)
    got = fused.FusedPlan(model).sample(batch, steps=steps, noise=noise)
    assert (got - want).abs().max().item() < 1e-4  # metres: the service's promise
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got, InferencePlan(model).sample(batch, steps=steps, noise=noise))


@BUILT
def test_fused_with_a_short_horizon_and_no_neighbours() -> None:
    """Another horizon (nuScenes predicts 6 steps) and agents alone in the scene."""
    torch.manual_seed(0)
    cfg = ModelConfig().with_hidden(16)
    cfg = replace(cfg, horizon=6, denoiser=replace(cfg.denoiser, horizon=6))
    model = _randomise(TrajectoryModel(cfg), 2)
    batch = _scene(3, 0, seed=1)
    noise = torch.randn(3, 11, 6, 2, generator=torch.Generator().manual_seed(0))
    want = model.sample(batch, num_samples=11, steps=2, noise=noise)
    got = fused.FusedPlan(model).sample(batch, steps=2, noise=noise)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@BUILT
def test_fused_is_a_snapshot_and_checks_the_noise_shape(tiny_model) -> None:
    batch = _scene(2, 1, seed=0)
    noise = torch.randn(2, 3, 12, 2, generator=torch.Generator().manual_seed(0))
    plan = fused.FusedPlan(tiny_model)
    before = plan.sample(batch, steps=2, noise=noise)
    with torch.no_grad():
        tiny_model.denoiser.head[-1].layer.bias.add_(1.0)
    assert torch.equal(before, plan.sample(batch, steps=2, noise=noise))
    with pytest.raises(ValueError, match="noise has shape"):
        plan.sample(batch, steps=2, noise=noise[:, :, :6])


@BUILT
def test_make_plan_selects_falls_back_and_names_the_reason(tiny_model, monkeypatch) -> None:
    plan, kind = fused.make_plan(tiny_model, "auto")
    assert kind == "fused" and isinstance(plan, fused.FusedPlan)
    plan, kind = fused.make_plan(tiny_model, "torch")
    assert kind == "torch" and not isinstance(plan, fused.FusedPlan)
    with pytest.raises(ValueError, match="sampler must be one of"):
        fused.make_plan(tiny_model, "gpu")
    monkeypatch.setattr(fused, "_fused", None)  # as on a machine without a compiler
    assert fused.make_plan(tiny_model, "auto")[1] == "torch"
    with pytest.raises(RuntimeError, match="not built"):
        fused.make_plan(tiny_model, "fused")


VEHICLE_LIKE = [("world", False), ("heading", False), ("heading", True)]


@BUILT
@pytest.mark.parametrize(("frame", "residual"), VEHICLE_LIKE)
@pytest.mark.parametrize("neighbours", [0, 1, 5])
def test_sample_positions_computes_the_features_natively(neighbours, frame, residual) -> None:
    """From raw positions (short histories, masked neighbour steps with NaN behind
    the mask, absent slots): what sample(batch_from_positions(...)) gives, in either
    frame (the heading frame's rotation applied to the positions and undone on the
    answer) and either target (the constant-velocity drift added back)."""
    torch.manual_seed(0)
    config = ModelConfig(frame=frame, cv_residual=residual).with_hidden(16)
    model = _randomise(TrajectoryModel(config), 3)
    rng = np.random.default_rng(neighbours)
    agents = 4
    ego = np.cumsum(rng.normal(0, 0.4, (agents, 8, 2)), axis=1).astype(np.float32) + 3.0
    ego_mask = np.ones((agents, 8), bool)
    ego_mask[1, :5] = False  # a 3-point history
    ego_mask[2, :6] = False  # a 2-point history
    nbr = (ego[:, None] + rng.normal(0, 2, (agents, neighbours, 8, 2))).astype(np.float32)
    nbr_mask = rng.random((agents, neighbours, 8)) > 0.25
    if neighbours:
        nbr_mask[0, -1] = False  # an absent slot
    nbr[~nbr_mask] = np.nan
    noise = torch.randn(agents, 20, 12, 2, generator=torch.Generator().manual_seed(1))
    batch = batch_from_positions(
        torch.from_numpy(np.where(ego_mask[..., None], ego, 0.0).astype(np.float32)),
        torch.from_numpy(ego_mask),
        torch.from_numpy(nbr),
        torch.from_numpy(nbr_mask),
        frame=frame,
        cv_residual=residual,
    )
    assert (batch.rotation is not None) == (frame == "heading")
    assert (batch.drift is not None) == residual
    plan = fused.FusedPlan(model)
    want = model.sample(batch, num_samples=20, steps=2, noise=noise)
    got = plan.sample_positions(ego, ego_mask, nbr, nbr_mask, steps=2, noise=noise)
    torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="current"):
        bad = ego_mask.copy()
        bad[0, -1] = False
        plan.sample_positions(ego, bad, nbr, nbr_mask, steps=2, noise=noise)


def test_the_native_module_is_built_where_a_compiler_is() -> None:
    """The extension is optional at install; where a C++ compiler exists, a build that
    failed (and left every fused test skipped) must fail here instead."""
    import shutil

    if not (shutil.which("c++") or shutil.which("g++")):
        pytest.skip("no C++ compiler on this machine")
    assert fused.available()


@pytest.mark.parametrize("path", ["fused", "torch"])
@pytest.mark.parametrize(("frame", "residual"), VEHICLE_LIKE)
@pytest.mark.parametrize("cuts", [(0, 7), (0, 1, 7), (0, 3, 4, 7), tuple(range(8))])
def test_a_request_in_pieces_gives_the_whole_answer(path, cuts, frame, residual) -> None:
    """context + advance over step ranges (and row groups) = sample: bit for bit natively."""
    if path == "fused" and not fused.available():
        pytest.skip("cddm.model._fused not built")
    torch.manual_seed(5)
    config = ModelConfig(frame=frame, cv_residual=residual).with_hidden(16)
    model = _randomise(TrajectoryModel(config), 3)
    plan = fused.FusedPlan(model) if path == "fused" else InferencePlan(model)
    batch = _scene(5, 3, seed=2, frame=frame, residual=residual)
    noise = torch.randn(5, 9, 12, 2, generator=torch.Generator().manual_seed(1))
    want = plan.sample(batch, steps=7, noise=noise)
    cond_f, placement = plan.context(batch)
    parts = []
    for rows in (slice(0, 2), slice(2, 5)):  # row groups, each over the step pieces
        z = noise[rows]
        for start, stop in itertools.pairwise(cuts):
            last = stop == 7
            z = plan.advance(
                z, cond_f[rows], steps=7, start=start, stop=stop,
                placement=placement.rows(rows) if last else None,
            )  # fmt: skip
        parts.append(z)
    got = torch.cat(parts)
    if path == "fused":
        assert torch.equal(got, want)
    else:
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="not within"):
        plan.advance(noise, cond_f, steps=7, start=3, stop=3)


@BUILT
def test_the_frozen_encoder_gives_the_encoders_context(synthetic_windows) -> None:
    """FrozenEncoder (students train on it) against the eval-mode torch encoder: masked
    short histories, full ones, egos with and without neighbours, the default widths."""
    torch.manual_seed(5)
    model = _randomise(TrajectoryModel(ModelConfig().with_hidden(16)), 3)
    encoder = model.encoder.eval()
    native = fused.FrozenEncoder(encoder)
    train, val = synthetic_windows
    for ws in (train, val):
        batch = collate(ws, np.arange(min(64, len(ws))), rotate=True, generator=None)
        with torch.no_grad():
            want = encoder(batch)
        got = native(batch)
        assert got.shape == want.shape and not got.requires_grad
        torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)
    lone = _scene(4, 0, seed=1)  # no neighbour slots at all
    with torch.no_grad():
        torch.testing.assert_close(native(lone), encoder(lone), atol=2e-5, rtol=1e-5)
    assert native(collate(val, np.arange(0), rotate=False, generator=None)).shape == (0, 256)
    # rows split over threads (one native call per range): the same rows, bit for bit
    batch = collate(train, np.arange(min(37, len(train))), rotate=True, generator=None)
    one = fused._encode(batch, native._ptrs, native._dims, threads=1)
    for threads in (2, 3, 64):
        assert torch.equal(fused._encode(batch, native._ptrs, native._dims, threads), one)


@pytest.mark.parametrize("residual", [False, True])
@pytest.mark.parametrize("path", ["model", "torch", "fused", "fused-positions"])
def test_a_heading_frame_model_turns_with_the_world(path, residual) -> None:
    """The heading frame's contract at serving: turning and moving the whole scene
    turns and moves every answer the same way (same noise), on every sampler; a
    world-frame model, which sees the world's axes, does not."""
    if path.startswith("fused") and not fused.available():
        pytest.skip("cddm.model._fused not built")
    rng = np.random.default_rng(3)
    agents, neighbours = 4, 3
    ego = np.cumsum(rng.normal(0.8, 0.3, (agents, 8, 2)), axis=1).astype(np.float32)
    nbr = (ego[:, None] + rng.normal(0, 3, (agents, neighbours, 8, 2))).astype(np.float32)
    ego_mask = np.ones((agents, 8), bool)
    ego_mask[1, :4] = False
    nbr_mask = rng.random((agents, neighbours, 8)) > 0.2
    nbr_mask[:, :, -1] = True
    noise = torch.randn(agents, 6, 12, 2, generator=torch.Generator().manual_seed(2))
    theta, shift = 1.1, np.array([-20.0, 35.0], np.float32)
    turn = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]], np.float32)

    def answer(model, e, n):
        if path == "fused-positions":
            return fused.FusedPlan(model).sample_positions(
                e, ego_mask, n, nbr_mask, steps=3, noise=noise
            )
        batch = batch_from_positions(
            e, ego_mask, n, nbr_mask, frame=model.config.frame, cv_residual=residual
        )
        if path == "model":
            return model.sample(batch, num_samples=6, steps=3, noise=noise)
        plan = fused.FusedPlan(model) if path == "fused" else InferencePlan(model)
        return plan.sample(batch, steps=3, noise=noise)

    for frame in ("heading", "world"):
        torch.manual_seed(4)
        config = ModelConfig(frame=frame, cv_residual=residual).with_hidden(16)
        model = _randomise(TrajectoryModel(config), 3)
        model.eval()
        base = answer(model, ego, nbr)
        moved = answer(model, ego @ turn.T + shift, nbr @ turn.T + shift)
        expected = base @ torch.from_numpy(turn).T + torch.from_numpy(shift)
        if frame == "heading":
            torch.testing.assert_close(moved, expected, atol=2e-4, rtol=1e-4)
        else:
            assert not torch.allclose(moved, expected, atol=1e-2)
