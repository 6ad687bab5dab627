"""Distillation rounds on the synthetic scene: loss goes down, rounds publish, resume."""

from __future__ import annotations

import copy
import io
import json
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from cddm.cli import main
from cddm.data.features import collate
from cddm.diffusion import losses
from cddm.diffusion.target import TARGETS, distillation_target
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.store.registry import Registry
from cddm.training.config import model_config
from cddm.training.distill import (
    DistillConfig,
    RoundStop,
    apply_ablation,
    distill,
    distill_round,
    make_learner,
    round_schedule,
    trainable_copy,
)
from cddm.training.snapshot import compact_round_state
from cddm.training.state import STATE_DIR
from tests.conftest import TINY


def _loss_on(student, teacher, batch, k: int, lam: float, seed: int = 0) -> float:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        f = teacher.encode(batch)
        t = losses.discrete_times(len(batch), k, gen)
        eps = torch.randn(batch.fut_vel.shape, generator=gen)
        tgt = distillation_target(
            lambda z, lab: teacher.velocity(z, lab, f),
            y0=batch.fut_vel,
            eps=eps,
            t=t,
            student_steps=k,
            target="exact",
        )
        v = student.velocity(tgt.z_t, tgt.label, f)
        return float(
            (1 - lam) * ((v - tgt.v_teacher) ** 2).mean() + lam * ((v - tgt.v_true) ** 2).mean()
        )


def test_round_schedule() -> None:
    assert round_schedule(128, 2) == [64, 32, 16, 8, 4, 2]
    assert round_schedule(8, 4) == [4]
    with pytest.raises(ValueError, match="powers of two"):
        round_schedule(100, 2)


def test_a_tiny_round_lowers_the_distillation_loss(synthetic_windows) -> None:
    train, _ = synthetic_windows
    torch.manual_seed(0)
    teacher = TrajectoryModel(model_config(TINY)).eval()
    small = TrajectoryModel(model_config(TINY.override(hidden=4)))
    small.encoder.load_state_dict(teacher.encoder.state_dict())
    batch = collate(train, np.arange(64), rotate=False, generator=None)
    cfg = DistillConfig(iterations=60, batch_size=32, lr=3e-3, ema_decay=0.0, lam=0.3)
    before = _loss_on(small.eval(), teacher, batch, 4, 0.3)
    student = copy.deepcopy(small).train()
    for p in student.encoder.parameters():
        p.requires_grad_(False)
    s_ema, a_ema, means = distill_round(
        cfg,
        teacher=teacher,
        student=student,
        accelerate=copy.deepcopy(teacher).train(),
        student_steps=4,
        train_set=train,
        gen=torch.Generator().manual_seed(1),
    )
    after = _loss_on(s_ema, teacher, batch, 4, 0.3)
    assert after < 0.8 * before
    assert a_ema is not None and means["accelerate"] >= 0
    # the frozen encoder did not move
    for a, b in zip(s_ema.encoder.parameters(), teacher.encoder.parameters(), strict=True):
        assert torch.equal(a, b)


def test_a_round_ends_when_val_stops_improving_and_keeps_its_best(synthetic_windows) -> None:
    train, _ = synthetic_windows
    torch.manual_seed(0)
    teacher = TrajectoryModel(model_config(TINY)).eval()
    student = TrajectoryModel(model_config(TINY.override(hidden=4)))
    student.encoder.load_state_dict(teacher.encoder.state_dict())
    for p in student.encoder.parameters():
        p.requires_grad_(False)
    cfg = DistillConfig(iterations=40, batch_size=16, val_every=2, round_patience=3)
    scores = iter([5.0, 4.0, 4.5, 4.2, 4.1, 3.0, 2.0])  # best at the 2nd check (iteration 4)
    seen: list[torch.Tensor] = []

    def score(model: TrajectoryModel) -> float:
        seen.append(next(model.denoiser.parameters()).detach().clone())
        return next(scores)

    s_ema, _, means = distill_round(
        cfg,
        teacher=teacher,
        student=student,
        accelerate=None,
        student_steps=4,
        train_set=train,
        gen=torch.Generator().manual_seed(1),
        score=score,
    )
    assert means["iterations"] == 10  # checks at 2, 4 (best), 6, 8, 10: three without gain
    assert len(seen) == 5
    assert torch.equal(next(s_ema.denoiser.parameters()), seen[1])


def test_a_round_needs_gains_of_min_delta_to_go_on_and_keeps_its_lowest_score() -> None:
    """round_min_delta: gains below it count as none for the patience, but the weights
    kept are still the lowest score's; a resumed stop without a saved anchor uses its best."""
    cfg = DistillConfig(val_every=1, round_patience=2, round_min_delta=0.01)
    model = TrajectoryModel(model_config(TINY.override(hidden=4)))
    learner = make_learner(model, cfg)
    scores = iter([1.0, 0.995, 0.98, 0.979, 0.978])

    def score(m: TrajectoryModel) -> float:
        value = next(scores)
        with torch.no_grad():
            next(m.denoiser.parameters()).fill_(value)  # the kept weights say which check
        return value

    stop = RoundStop(cfg, score, learner)
    ends = [stop.check(i, None) for i in range(1, 6)]
    # 0.995: < 1% below 1.0 (stale 1); 0.98: 2% below (anchor); 0.979, 0.978: stale 1, 2
    assert ends == [False, False, False, False, True]
    assert stop.best == 0.978 and stop.anchor == 0.98
    stop.restore_best()
    assert float(next(learner.ema.denoiser.parameters()).flatten()[0]) == pytest.approx(0.978)
    tensors, meta = stop.state("s.")
    again = RoundStop(cfg, score, learner)
    again.load_state("s.", tensors, {k: v for k, v in meta.items() if k != "anchor"})
    assert again.anchor == again.best == 0.978
    with pytest.raises(ValueError, match="round_min_delta"):
        DistillConfig(round_min_delta=1.0)


def _round_models() -> tuple[TrajectoryModel, TrajectoryModel, TrajectoryModel]:
    torch.manual_seed(0)
    teacher = TrajectoryModel(model_config(TINY)).eval()
    student = TrajectoryModel(model_config(TINY.override(hidden=4)))
    student.encoder.load_state_dict(teacher.encoder.state_dict())
    for p in student.encoder.parameters():
        p.requires_grad_(False)
    accelerate = copy.deepcopy(teacher).train()
    for p in accelerate.encoder.parameters():
        p.requires_grad_(False)
    torch.manual_seed(7)  # dropout's generator at the round's start
    return teacher, student.train(), accelerate


class _Interrupted(Exception):
    pass


def _round_of(cfg: DistillConfig, train, score, **kw):
    """distill_round on _round_models() (4 student steps, the generator seeded 1)."""
    teacher, student, accelerate = _round_models()
    return distill_round(
        cfg,
        teacher=teacher,
        student=student,
        accelerate=accelerate,
        student_steps=4,
        train_set=train,
        gen=torch.Generator().manual_seed(1),
        score=score,
        **kw,
    )


def test_an_interrupted_round_resumes_bit_for_bit(synthetic_windows, tmp_path: Path) -> None:
    train, _ = synthetic_windows
    cfg = DistillConfig(iterations=12, batch_size=16, val_every=2, round_patience=100)
    calls = {"n": 0}

    def score(model: TrajectoryModel, *, fail_at: int | None = None) -> float:
        calls["n"] += 1
        if calls["n"] == fail_at:
            raise _Interrupted  # the process dies inside the 3rd val check (iteration 6)
        return float(sum(p.double().abs().sum() for p in model.denoiser.parameters()))

    def run(state_dir: Path | None, fail_at: int | None = None):
        return _round_of(cfg, train, partial(score, fail_at=fail_at), state_dir=state_dir)

    s_ref, a_ref, m_ref = run(None)
    calls["n"] = 0
    with pytest.raises(_Interrupted):
        run(tmp_path, fail_at=3)
    assert (tmp_path / "state" / "state.json").is_file()
    assert json.loads((tmp_path / "state" / "state.json").read_text())["done"] == 4
    calls["n"] = 0
    s_res, a_res, m_res = run(tmp_path)
    assert calls["n"] == 4  # it went on from iteration 4: checks at 6, 8, 10 and 12 only
    assert a_ref is not None and a_res is not None
    for ref, res in ((s_ref, s_res), (a_ref, a_res)):
        for (name, x), y in zip(ref.state_dict().items(), res.state_dict().values(), strict=True):
            assert torch.equal(x, y), name
    m_ref.pop("seconds"), m_res.pop("seconds")
    assert m_res == m_ref


def test_a_round_resumed_at_another_teacher_precision_counts_each(
    synthetic_windows, tmp_path: Path
) -> None:
    """A round moved mid-way to a machine with bf16: its report says how many iterations
    ran at each precision (a state saved before the count existed ran them in fp32)."""
    from cddm.training.distill import passes_so_far

    train, _ = synthetic_windows
    cfg = DistillConfig(iterations=12, batch_size=16, val_every=2, round_patience=100)
    calls = {"n": 0}
    with pytest.raises(_Interrupted):
        _round_of(cfg, train, partial(_dies_at_the_third_check, calls), state_dir=tmp_path)
    calls["n"] = 10  # past the failing call
    bf16 = replace(cfg, teacher_precision="bf16")
    *_, means = _round_of(bf16, train, partial(_dies_at_the_third_check, calls), state_dir=tmp_path)
    assert means["teacher_passes:fp32"] == 4 and means["teacher_passes:bf16"] == 8
    assert passes_so_far({"sums": {}}, 300) == {"fp32": 300}  # a state from before the count
    assert passes_so_far(None, 0) == {}


def _dies_at_the_third_check(calls: dict[str, int], model: TrajectoryModel) -> float:
    """A score that counts its calls and raises in the 3rd (iteration 6 at val_every 2,
    the state saved at 4), as a killed process would stop."""
    calls["n"] += 1
    if calls["n"] == 3:
        raise _Interrupted
    return float(calls["n"])


def test_a_compacted_round_state_resumes_as_a_warm_restart(
    synthetic_windows, tmp_path: Path
) -> None:
    """What --park carries of a round in progress: fp16 weights and EMAs, no moments."""
    train, _ = synthetic_windows
    cfg = DistillConfig(iterations=12, batch_size=16, val_every=2, round_patience=100)
    calls = {"n": 0}
    score = partial(_dies_at_the_third_check, calls)

    here, there = tmp_path / "here", tmp_path / "there"
    with pytest.raises(_Interrupted):
        _round_of(cfg, train, score, state_dir=here)
    assert compact_round_state(here, there) == 4
    tensors = checkpoint.load_tensors(there / "state" / "state.safetensors")
    assert not [k for k in tensors if ".opt." in k]
    assert {v.dtype for k, v in tensors.items() if ".model." in k} == {torch.float16}
    exact = checkpoint.load_tensors(here / "state" / "state.safetensors")
    assert torch.equal(tensors["rng"], exact["rng"])
    calls["n"] = 100  # no more interruptions, and no later score beats the first two
    with (tmp_path / "log.jsonl").open("a") as log:
        s_ema, a_ema, means = _round_of(cfg, train, score, state_dir=there, log=log)
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r for r in rows if r["event"] == "resume"] == [
        {"event": "resume", "steps": 4, "iter": 4, "compacted_at": [4]}
    ]
    assert means["iterations"] == 12
    assert a_ema is not None
    # the round ends on its best EMAs, those of the first score (iteration 2), which came
    # through the park in fp16: the weights are those, back in fp32
    for i, model in enumerate((s_ema, a_ema)):  # the stop rule keeps both, as s.best<i>.
        head = f"s.best{i}."
        best = {k[len(head) :]: v for k, v in tensors.items() if k.startswith(head)}
        assert best and {v.dtype for v in best.values() if v.is_floating_point()} == {torch.float16}
        for k, v in model.state_dict().items():
            if best[k].is_floating_point():
                assert v.dtype == torch.float32 and torch.equal(v, best[k].float()), k


def test_a_compacted_sweep_round_drops_every_moment_and_says_so_in_each_save(
    synthetic_windows, tmp_path: Path
) -> None:
    """A sweep's students are named with dots of their own (exact-lam0.25): compaction
    still drops all their moments, and the resumed round keeps saying it was compacted."""
    from cddm.training import state as run_state
    from cddm.training.sweep import _round

    train, _ = synthetic_windows
    base = DistillConfig(iterations=8, batch_size=16, val_every=2, round_patience=100)
    cfgs = {(t, lam): replace(base, target=t, lam=lam) for t in TARGETS for lam in (0.0, 0.25)}
    calls = {"n": 0}

    def score(model: TrajectoryModel) -> float:
        calls["n"] += 1
        if calls["n"] == len(cfgs) + 1:  # the second check (iteration 4), after a save at 2
            raise _Interrupted
        return 1.0 if calls["n"] <= len(cfgs) else 2.0

    def run(state_dir: Path, log: io.StringIO) -> None:
        teacher, student, _ = _round_models()
        students = {u: copy.deepcopy(student) for u in cfgs}
        gen = torch.Generator().manual_seed(1)
        _round(cfgs, teacher, students, 4, train, gen, dict.fromkeys(cfgs, score), log, state_dir)

    here, there = tmp_path / "here", tmp_path / "there"
    with pytest.raises(_Interrupted):
        run(here, io.StringIO())
    full = checkpoint.load_tensors(here / "state" / "state.safetensors")
    assert [k for k in full if k.startswith("exact-lam0.25.opt.")]  # moments were saved
    assert compact_round_state(here, there) == 2
    tensors = checkpoint.load_tensors(there / "state" / "state.safetensors")
    assert not [k for k in tensors if ".opt." in k]
    log = io.StringIO()
    run(there, log)
    rows = [json.loads(line) for line in log.getvalue().splitlines()]
    assert [r for r in rows if r["event"] == "resume"] == [
        {"event": "resume", "steps": 4, "iter": 2, "compacted_at": [2]}
    ]
    _, meta = run_state.load_state(run_state.latest_state(there))  # type: ignore[arg-type]
    assert meta["done"] == 8 and meta["extra"]["compacted_at"] == [2]


def test_an_interrupted_round_leaves_its_log_as_far_as_its_state(
    synthetic_windows, tmp_path: Path
) -> None:
    """A killed process loses what its log had buffered: each state save flushes the log,
    so the lines on disk cover every iteration that a resume will not run again."""
    train, _ = synthetic_windows
    cfg = DistillConfig(iterations=12, batch_size=16, val_every=2, round_patience=100)
    calls = {"n": 0}
    score = partial(_dies_at_the_third_check, calls)

    path = tmp_path / "log.jsonl"
    with path.open("a", buffering=1 << 20) as log:
        with pytest.raises(_Interrupted):
            _round_of(cfg, train, score, state_dir=tmp_path, log=log)
        # read before the file closes: what a killed process would have left
        on_disk = [json.loads(line) for line in path.read_text().splitlines()]
    vals = [r["iter"] for r in on_disk if r["event"] == "round_val"]
    assert vals == [2, 4]
    assert [r["iter"] for r in on_disk if r["event"] == "iter"] == [0]


@pytest.fixture
def pretrained(tmp_path: Path, tiny_model):
    t_dir = tmp_path / "teacher"
    checkpoint.save_checkpoint(t_dir, tiny_model, Card(role="teacher", steps=8, method="pretrain"))
    small = TrajectoryModel(model_config(TINY.override(hidden=4)))
    small.encoder.load_state_dict(tiny_model.encoder.state_dict())
    s_dir = tmp_path / "student"
    checkpoint.save_checkpoint(
        s_dir, small.eval(), Card(role="student", steps=8, method="pretrain")
    )
    return t_dir, s_dir


@pytest.mark.parametrize("target", ["exact", "paper"])
def test_rounds_publish_and_resume(tmp_path: Path, pretrained, synthetic_windows, target) -> None:
    train, val = synthetic_windows
    t_dir, s_dir = pretrained
    teacher, t_card = checkpoint.load_checkpoint(t_dir)
    student, _ = checkpoint.load_checkpoint(s_dir)
    reg = Registry(tmp_path / "reg")
    cfg = DistillConfig(iterations=2, batch_size=16, val_windows=4, val_samples=2, target=target)
    reports = distill(
        cfg,
        teacher=teacher,
        teacher_card=t_card,
        student=student,
        train_set=train,
        val_set=val,
        out=tmp_path / "run",
        registry=reg,
        model_name="ped",
        progress=False,
    )
    assert [r["steps"] for r in reports] == [4, 2]
    assert reg.servable("ped") == {8: "r00-student-k8", 4: "r01-student-k4", 2: "r02-student-k2"}
    r0 = reg.card("ped", "r00-student-k8")
    assert r0.method == "pretrain"
    assert r0.config is not None and r0.config.sampler == "standard"
    card = reg.card("ped", "r02-student-k2")
    assert card.role == "student" and card.round == 2 and card.lam == 0.5
    assert card.parent == reg.card("ped", "r01-student-k4").weights_sha256
    assert card.config is not None
    assert card.config.sampler == ("paper" if target == "paper" else "standard")
    assert reg.card("ped", "r02-teacher-k2").role == "teacher"
    assert reg.verify() == []
    # how the run drew its dropout masks and its frozen encoder's context
    from cddm.model import dropout, fused

    assert card.precision is not None
    assert card.precision["dropout"] == dropout.impl_for("cpu", "fp32")
    native = fused.encoder_unsupported(teacher.encoder) is None
    assert card.precision["frozen_encoder"] == ("native" if native else "torch")
    # Running again skips finished rounds (and does not re-publish), and drops the
    # mid-round state that a stop between a round's report and its clearing left behind.
    stale = tmp_path / "run" / "round01-k4" / STATE_DIR
    stale.mkdir()
    (stale / "meta.json").write_text("{}")
    again = distill(
        cfg,
        teacher=teacher,
        teacher_card=t_card,
        student=student,
        train_set=train,
        val_set=val,
        out=tmp_path / "run",
        registry=reg,
        model_name="ped",
        progress=False,
    )
    assert [r["student_val"] for r in again] == [r["student_val"] for r in reports]
    assert not stale.exists()


def test_pd_and_ablations(tmp_path: Path, pretrained, synthetic_windows) -> None:
    train, val = synthetic_windows
    _, s_dir = pretrained
    small, s_card = checkpoint.load_checkpoint(s_dir)
    cfg = DistillConfig(
        method="pd",
        lam=0.0,
        iterations=2,
        batch_size=16,
        val_windows=4,
        val_samples=2,
        final_steps=4,
    )
    reports = distill(
        cfg,
        teacher=small,
        teacher_card=s_card,
        student=None,
        train_set=train,
        val_set=val,
        out=tmp_path / "pd",
        progress=False,
    )
    assert [r["steps"] for r in reports] == [4] and "teacher_val" not in reports[0]
    base = DistillConfig(final_steps=4)
    assert apply_ablation(base, "no-collab-accel", 8).method == "pd"
    assert apply_ablation(base, "no-data-reg", 8).lam == 0.0
    assert not apply_ablation(base, "no-init", 8).init_student
    assert not apply_ablation(base, "no-collab-compress", 8).accelerate
    with pytest.raises(ValueError, match="8 steps"):
        apply_ablation(base, "no-init", 128)


def test_a_student_needs_the_teachers_encoder_up_to_a_parked_snapshots_rounding(
    pretrained,
) -> None:
    from cddm.training.distill import _check_inputs

    teacher, _ = checkpoint.load_checkpoint(pretrained[0])
    student, _ = checkpoint.load_checkpoint(pretrained[1])
    cfg = DistillConfig()
    assert _check_inputs(cfg, teacher, student) is student
    with torch.no_grad():  # a teacher restored from an fp16 snapshot (ETH's chain, round 3 on)
        for p in teacher.encoder.parameters():
            p.copy_(p.half().float())
    assert any(
        not torch.equal(a, b)
        for a, b in zip(teacher.encoder.parameters(), student.encoder.parameters(), strict=True)
    )
    assert _check_inputs(cfg, teacher, student) is student
    with torch.no_grad():  # another encoder: refused
        next(teacher.encoder.parameters()).add_(1e-2)
    with pytest.raises(ValueError, match="encoders differ"):
        _check_inputs(cfg, teacher, student)


def test_cli_distill_smoke(tmp_path: Path, pretrained, synthetic_root) -> None:
    t_dir, s_dir = pretrained
    rc = main(
        [
            "distill",
            "--scene",
            "eth",
            "--data-root",
            str(synthetic_root),
            "--teacher",
            str(t_dir),
            "--student",
            str(s_dir),
            "--preset",
            "smoke",
            "--teacher-precision",
            "bf16",
            "--out",
            str(tmp_path / "d"),
            "--registry",
            str(tmp_path / "reg"),
            "--model-name",
            "ped",
            "--no-progress",
        ]
    )
    assert rc == 0
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert [r["steps"] for r in summary["rounds"]] == [4, 2]
    assert summary["config"]["teacher_precision"] == "bf16"
    assert [r["teacher_precision"] for r in summary["rounds"]] == ["bf16", "bf16"]
    # every iteration's teacher passes in bf16 (smoke: 3 a round)
    assert [r["teacher_passes"] for r in summary["rounds"]] == [{"bf16": 3}, {"bf16": 3}]
    # the accelerated teacher trained at the teacher's precision, the student at its own
    reg = Registry(tmp_path / "reg")
    teacher_how = reg.card("ped", "r02-teacher-k2").precision
    student_how = reg.card("ped", "r02-student-k2").precision
    assert teacher_how is not None and student_how is not None
    assert (teacher_how["train"], teacher_how["teacher"]) == ("bf16", "bf16")
    assert (student_how["train"], student_how["teacher"]) == ("fp32", "bf16")
    assert main(["registry", "verify", "--root", str(tmp_path / "reg")]) == 0
    # --precision: the student's own training (a student as wide as the teacher)
    args = ["distill", "--scene", "eth", "--data-root", str(synthetic_root), "--teacher"]
    args += [str(t_dir), "--student", str(s_dir), "--preset", "smoke", "--no-progress"]
    assert main([*args, "--precision", "bf16", "--out", str(tmp_path / "b")]) == 0
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["config"]["precision"] == "bf16"
    assert [r["student_precision"] for r in summary["rounds"]] == ["bf16", "bf16"]
    _, card = checkpoint.load_checkpoint(tmp_path / "b" / "round02-k2" / "student")
    assert card.precision is not None and card.precision["train"] == "bf16"


def test_teachers_from_an_earlier_run(tmp_path: Path, pretrained, synthetic_windows) -> None:
    train, val = synthetic_windows
    t_dir, s_dir = pretrained
    teacher, t_card = checkpoint.load_checkpoint(t_dir)
    student, _ = checkpoint.load_checkpoint(s_dir)
    cfg = DistillConfig(iterations=2, batch_size=16, val_windows=4, val_samples=2)
    distill(
        cfg,
        teacher=teacher,
        teacher_card=t_card,
        student=student,
        train_set=train,
        val_set=val,
        out=tmp_path / "main",
        progress=False,
    )
    reports = distill(
        replace(cfg, lam=0.0),
        teacher=teacher,
        teacher_card=t_card,
        student=student,
        train_set=train,
        val_set=val,
        out=tmp_path / "lam0",
        progress=False,
        teachers_from=tmp_path / "main",
    )
    assert [r["steps"] for r in reports] == [4, 2]
    assert all("teacher_val" not in r for r in reports)  # no new teachers trained
    assert not (tmp_path / "lam0" / "round01-k4" / "teacher").exists()


def _chain_into(out: Path, pretrained: tuple[Path, Path], root: Path) -> list[str]:
    """A smoke CPD chain from the pretrained pair trained into ``out``; returns the
    ``cddm distill`` arguments it ran with (less its --out)."""
    common = _cli_distill(*pretrained, root)
    assert main([*common, "--out", str(out)]) == 0
    return common


def _cli_distill(t_dir: Path, s_dir: Path, root: Path) -> list[str]:
    """``cddm distill`` arguments of a smoke CPD run from the pretrained pair."""
    return [
        *("distill", "--scene", "eth", "--data-root", str(root), "--preset", "smoke"),
        *("--teacher", str(t_dir), "--student", str(s_dir), "--no-progress"),
    ]


def test_cli_distill_teachers_from(tmp_path: Path, pretrained, synthetic_root) -> None:
    common = _chain_into(tmp_path / "a", pretrained, synthetic_root)
    assert (
        main(
            [
                *common,
                "--out",
                str(tmp_path / "b"),
                "--lam",
                "0",
                "--teachers-from",
                str(tmp_path / "a"),
            ]
        )
        == 0
    )
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["teachers_from"] == str(tmp_path / "a") and summary["config"]["lam"] == 0


def test_resume_republishes_and_refuses_changed_config(
    tmp_path: Path, pretrained, synthetic_windows
) -> None:
    import shutil

    train, val = synthetic_windows
    t_dir, s_dir = pretrained
    teacher, t_card = checkpoint.load_checkpoint(t_dir)
    student, _ = checkpoint.load_checkpoint(s_dir)
    reg = Registry(tmp_path / "reg")
    cfg = DistillConfig(iterations=2, batch_size=16, val_windows=4, val_samples=2)
    kw = dict(
        teacher=teacher,
        teacher_card=t_card,
        student=student,
        train_set=train,
        val_set=val,
        registry=reg,
        progress=False,
    )
    distill(cfg, out=tmp_path / "run", model_name="ped", **kw)
    # A crash after a round's report but before its publish: the rerun publishes it.
    shutil.rmtree(reg.root / "ped" / "r02-student-k2")
    distill(cfg, out=tmp_path / "run", model_name="ped", **kw)
    assert "r02-student-k2" in reg.versions("ped") and reg.verify() == []
    with pytest.raises(ValueError, match="another configuration"):
        distill(replace(cfg, lam=0.1), out=tmp_path / "run", model_name="ped", **kw)
    # a preset's changed stop rule does not change a resumed run: kept, logged
    looser = replace(cfg, round_patience=7, round_min_delta=0.01)
    distill(looser, out=tmp_path / "run", model_name="ped", **kw)
    record = json.loads((tmp_path / "run" / "config.json").read_text())
    assert record["distill_config"]["round_patience"] == 3
    # told to (an explicit --round-patience): taken, logged, and the record says the new rule
    distill(looser, out=tmp_path / "run", model_name="ped", keep_stop_rule=False, **kw)
    events = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    ((kept, changed),) = [[e for e in events if e["event"].startswith("stop_rule_")]]
    expected = {"round_patience": [3, 7], "round_min_delta": [0.0, 0.01]}
    assert kept == {"event": "stop_rule_kept", "from_to": expected}
    assert changed == {"event": "stop_rule_changed", "from_to": expected}
    record = json.loads((tmp_path / "run" / "config.json").read_text())
    assert record["distill_config"]["round_min_delta"] == 0.01
    with pytest.raises(ValueError, match="already has"):
        distill(cfg, out=tmp_path / "other", model_name="ped", **kw)


def test_resume_with_dropout_reproduces_the_next_round(tmp_path: Path, synthetic_windows) -> None:
    """Dropout draws from torch's global generator: a resumed run restores it per round."""
    import shutil

    from cddm.training.config import PRESETS

    train, val = synthetic_windows
    cfg_t = PRESETS["smoke"].teacher  # dropout on
    torch.manual_seed(0)
    teacher = TrajectoryModel(model_config(cfg_t)).eval()
    student = TrajectoryModel(model_config(cfg_t.override(hidden=4)))
    student.encoder.load_state_dict(teacher.encoder.state_dict())
    t_card = Card(role="teacher", steps=8, method="pretrain", weights_sha256="t")
    cfg = DistillConfig(iterations=3, batch_size=16, val_windows=4, val_samples=2)
    kw = dict(
        teacher=teacher,
        teacher_card=t_card,
        student=student,
        train_set=train,
        val_set=val,
        progress=False,
    )
    distill(cfg, out=tmp_path / "a", **kw)  # type: ignore[arg-type]
    b = tmp_path / "b"
    distill(cfg, out=b, **kw)  # type: ignore[arg-type]
    shutil.rmtree(b / "round02-k2")  # interrupted during round 2
    distill(cfg, out=b, **kw)  # type: ignore[arg-type]
    wa = checkpoint.load_tensors(tmp_path / "a" / "round02-k2" / "student" / "weights.safetensors")
    wb = checkpoint.load_tensors(b / "round02-k2" / "student" / "weights.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_lambda_sweep_trains_one_student_per_lambda_on_shared_targets(
    tmp_path: Path, pretrained, synthetic_root
) -> None:
    from tools.rounds import round_checkpoint

    common = _chain_into(tmp_path / "a", pretrained, synthetic_root)
    sweep = [
        *common,
        "--out",
        str(tmp_path / "sw"),
        "--lams",
        "0,0.5",
        "--teachers-from",
        str(tmp_path / "a"),
    ]
    assert main(sweep) == 0
    finals = {}
    for lam in ("0", "0.5"):
        run = tmp_path / "sw" / f"lam{lam}"
        ck = round_checkpoint(run, "student", 2)  # found by its card's K
        card = checkpoint.read_card(ck)
        assert card.lam == float(lam) and card.round == 2 and card.steps == 2
        finals[lam] = checkpoint.load_tensors(ck / "weights.safetensors")
        summary = json.loads((run / "summary.json").read_text())
        assert [r["steps"] for r in summary["rounds"]] == [4, 2]
    # different lambdas, different students (the same batches and targets)
    assert any(not torch.equal(finals["0"][k], finals["0.5"][k]) for k in finals["0"])
    # finished rounds are skipped: a second call reproduces the reports, and drops the
    # shared mid-round state a stop after a round's reports left behind
    before = (tmp_path / "sw" / "lam0" / "round02-k2" / "report.json").read_text()
    stale = tmp_path / "sw" / "round02-k2" / STATE_DIR
    stale.mkdir(parents=True)
    assert main(sweep) == 0
    assert (tmp_path / "sw" / "lam0" / "round02-k2" / "report.json").read_text() == before
    assert not stale.exists()
    # a sweep needs the teacher chain: a clear error, exit code 2
    assert main([*common, "--out", str(tmp_path / "x"), "--lams", "0,0.5"]) == 2


def test_an_interrupted_lambda_sweep_round_resumes_bit_for_bit(
    synthetic_windows, tmp_path: Path
) -> None:
    from cddm.training.sweep import _round

    train, _ = synthetic_windows
    base = DistillConfig(iterations=8, batch_size=16, val_every=2, round_patience=100)
    cfgs = {lam: replace(base, lam=lam) for lam in (0.0, 0.5)}
    calls = {"n": 0, "fail_at": -1}

    def score(model: TrajectoryModel) -> float:
        calls["n"] += 1
        if calls["n"] == calls["fail_at"]:
            # what a process killed here leaves on disk (the log's buffer is never written)
            calls["disk"] = (tmp_path / "log.jsonl").read_text()
            raise _Interrupted  # inside iteration 4's checks (after the save at 2)
        return float(sum(p.double().abs().sum() for p in model.denoiser.parameters()))

    def run(state_dir: Path | None):
        teacher, student, _ = _round_models()
        students = {lam: copy.deepcopy(student) for lam in cfgs}
        gen = torch.Generator().manual_seed(1)
        with (tmp_path / "log.jsonl").open("a", buffering=1 << 20) as log:
            return _round(
                cfgs, teacher, students, 4, train, gen, dict.fromkeys(cfgs, score), log, state_dir
            )

    ref, m_ref = run(None)
    calls.update(n=0, fail_at=3)
    (tmp_path / "log.jsonl").unlink()
    with pytest.raises(_Interrupted):
        run(tmp_path / "round")
    on_disk = [json.loads(line) for line in str(calls["disk"]).splitlines()]
    assert [r["iter"] for r in on_disk if r["event"] == "round_val"] == [2, 2]  # both lambdas
    assert [r["lam"] for r in on_disk if r["event"] == "round_val"] == [0.0, 0.5]  # named
    calls.update(n=0, fail_at=-1)
    res, m_res = run(tmp_path / "round")
    assert calls["n"] == 6  # two lambdas scored at 4, 6 and 8: it went on from iteration 2
    for lam in cfgs:
        for (name, x), y in zip(
            ref[lam].state_dict().items(), res[lam].state_dict().values(), strict=True
        ):
            assert torch.equal(x, y), (lam, name)
        m_ref[lam].pop("seconds"), m_res[lam].pop("seconds")
    assert m_res == m_ref


def test_a_sweep_over_targets_trains_each_student_as_its_targets_own_sweep(
    synthetic_windows, tmp_path: Path
) -> None:
    """One pair of teacher passes per iteration serves both targets' students: without
    dropout and in a round of fixed length, each ends bit for bit where a sweep of its
    target alone ends (a round stopped by val moves the next round's draws)."""
    from cddm.training.sweep import _round

    train, _ = synthetic_windows
    base = DistillConfig(iterations=6, batch_size=16, val_every=None)
    lams = (0.0, 0.5)

    def run(cfgs: dict) -> dict:
        teacher, student, _ = _round_models()
        convs = {u: "paper" if c.target == "paper" else "standard" for u, c in cfgs.items()}
        students = {u: trainable_copy(student, convs[u]) for u in cfgs}
        gen = torch.Generator().manual_seed(1)
        with (tmp_path / "log.jsonl").open("a") as log:
            emas, _ = _round(cfgs, teacher, students, 4, train, gen, dict.fromkeys(cfgs), log)
        return emas

    both = run({(t, lam): replace(base, target=t, lam=lam) for t in TARGETS for lam in lams})
    for target in TARGETS:
        alone = run({lam: replace(base, target=target, lam=lam) for lam in lams})
        for lam in lams:
            mine, its = both[(target, lam)].state_dict(), alone[lam].state_dict()
            for name in its:
                assert torch.equal(mine[name], its[name]), (target, lam, name)
    # the two targets' students do differ
    a, b = both[("exact", 0.5)].state_dict(), both[("paper", 0.5)].state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a)
    # each student's val scores go to its target's log, named by target and lambda
    teacher, student, _ = _round_models()
    cfgs = {(t, 0.5): replace(base, target=t, lam=0.5, val_every=3) for t in TARGETS}
    logs = {u: io.StringIO() for u in cfgs}
    shared = io.StringIO()
    students = {u: copy.deepcopy(student) for u in cfgs}
    gen = torch.Generator().manual_seed(1)
    scores = dict.fromkeys(cfgs, lambda model: 1.0)
    _round(cfgs, teacher, students, 4, train, gen, scores, shared, unit_logs=logs)
    for (target, lam), log in logs.items():
        scored = [json.loads(x) for x in log.getvalue().splitlines() if '"round_val"' in x]
        assert [(e["iter"], e["target"], e["lam"]) for e in scored] == [
            (3, target, lam),
            (6, target, lam),
        ]
    assert '"round_val"' not in shared.getvalue()


def test_cli_a_sweep_over_targets_writes_each_targets_students_as_its_own_sweep(
    tmp_path: Path, pretrained, synthetic_root
) -> None:
    from tools.rounds import round_checkpoint

    common = _chain_into(tmp_path / "a", pretrained, synthetic_root)
    sweep = [*common, "--method", "cpd", "--lams", "0,0.5", "--teachers-from", str(tmp_path / "a")]
    both = [*sweep, "--targets", "exact,paper", "--out", str(tmp_path / "sweep-{target}")]
    assert main(both) == 0
    for target in ("exact", "paper"):
        record = json.loads((tmp_path / f"sweep-{target}" / "config.json").read_text())
        assert record["targets"] == ["exact", "paper"]
        assert record["distill_config"]["target"] == target
        for lam in ("0", "0.5"):
            card = checkpoint.read_card(
                round_checkpoint(tmp_path / f"sweep-{target}" / f"lam{lam}", "student", 2)
            )
            assert (card.target, card.lam, card.steps) == (target, float(lam), 2)
        log = (tmp_path / f"sweep-{target}" / "log.jsonl").read_text().splitlines()
        assert [json.loads(x)["steps"] for x in log if '"event": "round"' in x] == [4, 2]
    # targets' directories that disagree are refused before either is written to: here
    # the teacher precision a resume takes would be logged in each, were it not refused
    paper = tmp_path / "sweep-paper" / "config.json"
    record = json.loads(paper.read_text())
    record["distill_config"]["round_patience"] += 1
    kept = paper.read_bytes()
    paper.write_text(json.dumps(record))
    exact = tmp_path / "sweep-exact"
    before = {name: (exact / name).read_bytes() for name in ("config.json", "log.jsonl")}
    assert main([*both, "--teacher-precision", "bf16"]) == 2
    assert {name: (exact / name).read_bytes() for name in before} == before
    paper.write_bytes(kept)
    report = tmp_path / "sweep-paper" / "lam0" / "round02-k2" / "report.json"
    before = report.read_text()
    assert main(both) == 0 and report.read_text() == before  # done rounds are skipped
    # a sweep of one target into a directory of the two-target sweep is another sweep
    assert main([*sweep, "--target", "exact", "--out", str(tmp_path / "sweep-exact")]) == 2
    # a directory that lost its record beside the other's trained rounds: refused (the
    # rounds they shared would be trained again)
    (tmp_path / "sweep-paper" / "config.json").unlink()
    assert main(both) == 2
    # beside a sweep of one target, refused before anything is written
    old = tmp_path / "old"
    assert main([*sweep, "--target", "paper", "--out", str(old / "sweep-paper")]) == 0
    assert main([*sweep, "--targets", "exact,paper", "--out", str(old / "sweep-{target}")]) == 2
    assert not (old / "sweep-exact" / "config.json").exists()
    # --targets needs {target} in --out, --lams, and no --target
    assert main([*sweep, "--targets", "exact,paper", "--out", str(tmp_path / "s")]) == 2
    assert (
        main(
            [*sweep, "--targets", "exact", "--target", "paper", "--out", str(tmp_path / "{target}")]
        )
        == 2
    )
    with pytest.raises(SystemExit):
        main([*sweep, "--targets", "exact,bogus", "--out", str(tmp_path / "{target}")])


def test_a_resumed_round_keeps_the_stop_rule_it_started_with(tmp_path: Path) -> None:
    """check_record: what a resumed run goes on with, and what it refuses."""
    from cddm.training.distill import check_record

    cfg = DistillConfig(round_patience=5, round_min_delta=0.0025)
    record = {"distill_config": cfg.to_dict(), "teacher": "t"}
    assert check_record(tmp_path, record) == {"round_patience": 5, "round_min_delta": 0.0025}
    later = {"distill_config": replace(cfg, round_patience=3).to_dict(), "teacher": "t"}
    assert check_record(tmp_path, later)["round_patience"] == 5
    assert check_record(tmp_path, later, keep_stop_rule=False)["round_patience"] == 3
    assert check_record(tmp_path, later)["round_patience"] == 3  # the record now says 3
    with pytest.raises(ValueError, match="another configuration"):
        check_record(tmp_path, {**later, "teacher": "u"})


def test_a_resumed_run_takes_the_teacher_precision_it_is_given(tmp_path: Path) -> None:
    """The large model's precision follows the machine a run lands on: taken, logged,
    recorded; a record from before the setting reads as fp32; anything else still refused."""
    from cddm.training.distill import check_record

    old = DistillConfig(round_patience=5).to_dict()
    del old["teacher_precision"]  # written before the setting existed
    (tmp_path / "config.json").write_text(json.dumps({"distill_config": old, "teacher": "t"}))
    later = {"distill_config": DistillConfig(teacher_precision="auto").to_dict(), "teacher": "t"}
    assert check_record(tmp_path, later)["round_patience"] == 5  # the stop rule is kept
    record = json.loads((tmp_path / "config.json").read_text())["distill_config"]
    # the record says what the run started with (absent: from before the setting, fp32);
    # the rounds' reports say what each ran
    assert record.get("teacher_precision", "fp32") == "fp32" and record["round_patience"] == 5
    events = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert {"event": "resume_changed", "from_to": {"teacher_precision": ["fp32", "auto"]}} in events
    with pytest.raises(ValueError, match="another configuration"):
        check_record(tmp_path, {**later, "distill_config": {**later["distill_config"], "lam": 0.1}})
    with pytest.raises(ValueError, match="teacher_precision"):
        DistillConfig(teacher_precision="fp16")
    # PD has no large model: a preset's setting for CPD's does not apply to it
    assert DistillConfig(method="pd", teacher_precision="auto").teacher_precision == "fp32"


def test_bf16_teacher_passes_move_the_targets_little_and_keep_them_fp32(
    synthetic_windows, tiny_model
) -> None:
    """round_inputs at teacher_precision bf16: the teacher's network in bf16, the targets
    fp32 and close to fp32's (same batch and draws), but not the same numbers."""
    from cddm.training.distill import round_inputs

    train, _ = synthetic_windows
    teacher = tiny_model.eval()
    got = {}
    for name, method, prec in (
        ("fp32", "cpd", "fp32"),
        ("bf16", "cpd", "bf16"),
        ("pd", "pd", "bf16"),
    ):
        cfg = DistillConfig(method=method, batch_size=32, teacher_precision=prec)
        gen = torch.Generator().manual_seed(5)
        conv = teacher.config.sampler
        cpu = torch.device("cpu")
        got[name] = round_inputs(cfg, teacher, train, gen, 4, conv, cpu, None, TARGETS)
    (f32, a), (f16, b) = got["fp32"], got["bf16"]
    # PD's teacher is the small model itself: fp32 whatever teacher_precision says
    assert all(torch.equal(a[t].v_teacher, got["pd"][1][t].v_teacher) for t in TARGETS)
    assert torch.equal(f32, f16)  # the context is fp32 either way
    for target in TARGETS:
        x, y = a[target].v_teacher, b[target].v_teacher
        assert y.dtype == torch.float32 and not torch.equal(x, y)
        assert torch.equal(a[target].v_true, b[target].v_true)
        assert ((x - y) ** 2).mean() < 1e-3 * (x**2).mean()


def test_cli_a_resumed_lambda_sweep_keeps_its_stop_rule_unless_told(
    tmp_path: Path, pretrained, synthetic_root
) -> None:
    common = _chain_into(tmp_path / "a", pretrained, synthetic_root)
    sweep = [*common, "--out", str(tmp_path / "sw"), "--teachers-from", str(tmp_path / "a")]
    assert main([*sweep, "--lams", "0,0.5"]) == 0
    record = tmp_path / "sw" / "config.json"
    start = json.loads(record.read_text())["distill_config"]["round_patience"]
    assert main([*sweep, "--lams", "0,0.5"]) == 0  # resumed: nothing to change
    assert main([*sweep, "--lams", "0,0.5", "--round-patience", str(start + 4)]) == 0
    assert json.loads(record.read_text())["distill_config"]["round_patience"] == start + 4
    summary = json.loads((tmp_path / "sw" / "lam0.5" / "summary.json").read_text())
    assert summary["config"]["round_patience"] == start + 4 and summary["config"]["lam"] == 0.5
    # the chain resumed under another preset patience keeps its own, and says so
    chain = [*common, "--out", str(tmp_path / "a")]
    with pytest.MonkeyPatch.context() as mp:
        from cddm.training import distill as distill_module

        smoke = distill_module.PRESETS["smoke"]
        mp.setitem(distill_module.PRESETS, "smoke", replace(smoke, round_patience=start + 9))
        assert main(chain) == 0
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["config"]["round_patience"] == start
    log = [json.loads(x) for x in (tmp_path / "sw" / "log.jsonl").read_text().splitlines()]
    assert [e["from_to"] for e in log if e["event"] == "stop_rule_changed"] == [
        {"round_patience": [start, start + 4], "round_min_delta": [0.0, 0.0]}
    ]
    # another set of lambdas is another sweep: refused with a clear error, exit code 2
    assert main([*sweep, "--lams", "0,0.25"]) == 2
