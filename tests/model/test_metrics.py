"""minADE / minFDE on hand-computed cases."""

from __future__ import annotations

import pytest
import torch

from cddm.eval.metrics import best_of_n


def test_hand_computed_best_of_n() -> None:
    gt = torch.zeros(1, 3, 2)
    # Sample 0: constant offset 1 m in x  -> ADE 1.0, FDE 1.0
    # Sample 1: exact for two steps, 3-4-5 miss at the end -> ADE 5/3, FDE 5.0
    # Sample 2: 2 m off, then exact at the end -> ADE 4/3, FDE 0.0
    pred = torch.tensor(
        [
            [
                [[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]],
                [[0.0, 0.0], [0.0, 0.0], [3.0, 4.0]],
                [[2.0, 0.0], [0.0, 2.0], [0.0, 0.0]],
            ]
        ]
    )
    res = best_of_n(pred, gt)
    assert float(res.min_ade[0]) == pytest.approx(1.0)
    assert float(res.min_fde[0]) == pytest.approx(0.0)  # minimum taken separately (sample 2)
    assert float(res.joint_fde[0]) == pytest.approx(1.0)  # FDE of the min-ADE sample (sample 0)


def test_per_agent_and_shape_checks() -> None:
    gt = torch.zeros(2, 12, 2)
    pred = torch.zeros(2, 5, 12, 2)
    pred[1] += torch.tensor([0.6, 0.8])  # every sample of agent 1 is 1 m off everywhere
    res = best_of_n(pred, gt)
    torch.testing.assert_close(res.min_ade, torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(res.min_fde, torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match="do not match"):
        best_of_n(torch.zeros(2, 5, 11, 2), gt)


def test_endpoint_spread_is_rms_distance_from_the_mean_endpoint() -> None:
    from cddm.eval.metrics import endpoint_spread

    pred = torch.zeros(2, 4, 3, 2)
    # Agent 0: endpoints at (+-1, 0) and (0, +-1): RMS distance 1 from the mean (0, 0).
    pred[0, :, -1] = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    pred[1, :, -1] = torch.tensor([5.0, 5.0])  # agent 1: all samples agree
    pred[1, :, 0] = torch.randn(4, 2)  # earlier steps do not count
    out = endpoint_spread(pred)
    assert torch.allclose(out, torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="B, N, P, 2"):
        endpoint_spread(pred[0])


def test_auto_precision_is_bf16_only_where_the_hardware_has_it(monkeypatch) -> None:
    import pytest
    import torch

    from cddm.eval import evaluate

    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert evaluate.resolve_precision("auto") == "fp32"
    with evaluate.autocast("auto"):
        assert not torch.is_autocast_enabled("cpu")
    assert evaluate.resolve_precision("bf16") == "bf16"  # explicit stays explicit
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    assert evaluate.resolve_precision("auto") == "bf16"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    assert evaluate.resolve_precision("auto", "cuda") == "bf16"
    with pytest.raises(ValueError, match="precision"):
        evaluate.resolve_precision("fp16")
