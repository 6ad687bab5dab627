"""Evaluation samples through the fused native sampler where it can: the same numbers
as TrajectoryModel.sample from the same seed, in whichever frame and target."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cddm.cli import main
from cddm.eval import evaluate
from cddm.eval.evaluate import eval_sampler, evaluate_checkpoint, evaluate_windows
from cddm.model import fused
from cddm.model.trajectory import ModelConfig, TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card
from tests.model.test_inference import _randomise

BUILT = pytest.mark.skipif(not fused.available(), reason="cddm.model._fused not built")


@BUILT
@pytest.mark.parametrize(("frame", "residual"), [("world", False), ("heading", True)])
@pytest.mark.parametrize("hidden", [16, 64])
def test_fused_evaluation_gives_the_torch_numbers(
    synthetic_windows, frame: str, residual: bool, hidden: int
) -> None:
    """Several batches (the noise stream runs across them), a short last batch."""
    _, val = synthetic_windows
    torch.manual_seed(0)
    config = ModelConfig(frame=frame, cv_residual=residual).with_hidden(hidden)
    model = _randomise(TrajectoryModel(config), 3).eval()
    idx = np.arange(min(len(val), 11))
    kw = dict(num_samples=6, steps=3, seed=4, batch_size=4)
    torch_res = evaluate_windows(model, val, idx, sampler="torch", **kw)  # type: ignore[arg-type]
    fused_res = evaluate_windows(model, val, idx, sampler="fused", **kw)  # type: ignore[arg-type]
    assert set(fused_res) == set(torch_res)
    for name, value in torch_res.items():
        assert fused_res[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
    # and the default takes the fused path here
    assert eval_sampler(model) == "fused"
    calls = []
    real = fused.FusedPlan.sample

    def counted(self, batch, *, steps, noise):
        calls.append(noise.shape)
        return real(self, batch, steps=steps, noise=noise)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fused.FusedPlan, "sample", counted)
        assert evaluate_windows(model, val, idx, **kw) == fused_res  # type: ignore[arg-type]
    assert [s[0] for s in calls] == [4, 4, 3]


@BUILT
def test_a_wide_denoiser_takes_the_fused_sampler_only_on_one_thread() -> None:
    """The native loop runs on one thread; torch's products on all of them."""
    wide = TrajectoryModel(ModelConfig().with_hidden(evaluate.FUSED_MAX_HIDDEN * 2))
    narrow = TrajectoryModel(ModelConfig().with_hidden(evaluate.FUSED_MAX_HIDDEN))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert (eval_sampler(wide), eval_sampler(narrow)) == ("torch", "fused")
        assert eval_sampler(wide, "fp32", "fused") == "fused"  # asked for: it runs
        torch.set_num_threads(1)
        assert eval_sampler(wide) == "fused"
    finally:
        torch.set_num_threads(before)


def test_the_sampler_falls_back_to_torch_and_names_why_fused_cannot_run(
    tiny_model, monkeypatch
) -> None:
    assert eval_sampler(tiny_model, "fp32", "torch") == "torch"
    assert eval_sampler(tiny_model, "bf16") == "torch"  # fused is fp32 only
    with pytest.raises(ValueError, match="sampler fused: precision bf16 is not fp32"):
        eval_sampler(tiny_model, "bf16", "fused")
    with pytest.raises(ValueError, match="sampler must be one of"):
        eval_sampler(tiny_model, "fp32", "native")
    monkeypatch.setattr(fused, "_fused", None)  # a machine without a compiler
    assert eval_sampler(tiny_model) == "torch"
    with pytest.raises(ValueError, match=r"sampler fused: .*not built"):
        eval_sampler(tiny_model, "fp32", "fused")


def test_an_evaluation_records_its_sampler(tmp_path: Path, tiny_model, synthetic_root) -> None:
    checkpoint.save_checkpoint(
        tmp_path / "ck", tiny_model, Card(role="teacher", steps=8, method="pretrain")
    )
    args = dict(data_root=synthetic_root, scene="eth", steps=[2], seeds=[0], num_samples=3)
    res = evaluate_checkpoint(tmp_path / "ck", max_windows=6, **args)  # type: ignore[arg-type]
    assert res["sampler"] == ("fused" if fused.available() else "torch")
    # chosen by hand from the command line: the same numbers
    out = tmp_path / "torch.json"
    cli = [
        "evaluate",
        "--checkpoint",
        str(tmp_path / "ck"),
        "--data-root",
        str(synthetic_root),
        "--scene",
    ]
    cli += ["eth", "--steps", "2", "--seeds", "0", "--num-samples", "3", "--max-windows", "6"]
    assert main([*cli, "--sampler", "torch", "--out", str(out)]) == 0
    by_hand = json.loads(out.read_text())
    assert by_hand["sampler"] == "torch"
    for name, value in by_hand["results"]["2"].items():
        if isinstance(value, dict):
            assert value["mean"] == pytest.approx(res["results"]["2"][name]["mean"], rel=1e-5)
