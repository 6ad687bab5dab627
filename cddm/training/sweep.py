"""CPD's lambda chosen on val: one teacher chain, one student per lambda, trained together.

For a fixed distillation target, an iteration's teacher work (a batch and the
frozen teacher's two DDIM half-steps, :func:`cddm.training.distill.round_inputs`)
does not depend on lambda, so the students of every lambda in a sweep regress
the same targets of the same batches: one pair of teacher passes per iteration
serves them all. The teachers are the accelerated teachers of an earlier CPD
run (``teachers_from``), one per round, as ``cddm distill --teachers-from`` uses
them. Every lambda's rounds are written like a run of its own
(``out/lam<lambda>/round<n>-k<K>/{student, report.json, rng.safetensors}``), so
``tools.rounds``, ``cddm evaluate`` and the manifest treat each as a run.

Dropout draws each student's masks from torch's one global generator in turn,
so a lambda's student is not bit-identical to a run of that lambda alone (the
same data, times, noise and teacher targets; other dropout masks).
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from cddm.data.windows import WindowSet
from cddm.eval.evaluate import autocast, val_subset
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.training.distill import (
    DistillConfig,
    Provenance,
    RoundStop,
    card_template,
    check_record,
    clear_round_state,
    frozen_copy,
    frozen_encode,
    load_round_state,
    make_learner,
    round_dir,
    round_inputs,
    round_schedule,
    save_every,
    save_round_state,
    trainable_copy,
    trained_card,
    val_metrics,
)
from cddm.training.state import exclusive


def lam_dir(out: Path, lam: float) -> Path:
    return out / f"lam{lam:g}"


def _round(
    cfgs: dict[float, DistillConfig],
    teacher: TrajectoryModel,
    students: dict[float, TrajectoryModel],
    k: int,
    train_set: WindowSet,
    gen: torch.Generator,
    scores: dict[float, Any],
    log: IO[str],
    state_dir: Path | None = None,
) -> tuple[dict[float, TrajectoryModel], dict[float, dict[str, float]]]:
    """One round for every lambda on shared batches and targets; each stops on its own.

    With ``state_dir``, progress is saved there every ``save_every`` iterations
    and an interrupted round continues from its last save."""
    any_cfg = next(iter(cfgs.values()))
    device = next(teacher.parameters()).device
    learners = {lam: make_learner(m, cfgs[lam]) for lam, m in students.items()}
    stops = {
        lam: RoundStop(cfgs[lam], scores[lam], learners[lam], tag={"lam": lam}) for lam in students
    }
    sums = {lam: 0.0 for lam in students}
    done = {lam: 0 for lam in students}
    active = set(students)
    encode = frozen_encode(teacher)
    start, before, t0 = 0, 0.0, time.perf_counter()
    names = {f"lam{lam:g}": lam for lam in students}
    if state_dir is not None:
        resumed = load_round_state(
            state_dir,
            learners={n: learners[lam] for n, lam in names.items()},
            stops={n: stops[lam] for n, lam in names.items()},
            gen=gen,
        )
        if resumed is not None:
            start, extra = resumed
            sums = {names[n]: v for n, v in extra["sums"].items()}
            done = {names[n]: v for n, v in extra["done"].items()}
            active = {names[n] for n in extra["active"]}
            before = extra["seconds"]
            log.write(json.dumps({"event": "resume", "steps": k, "iter": start}) + "\n")
    for it in range(start, any_cfg.iterations):
        if not active:
            break
        f, tgt = round_inputs(
            any_cfg, teacher, train_set, gen, k, teacher.config.sampler, device, encode
        )
        for lam in sorted(active):
            with autocast(any_cfg.precision, device):
                v_s = students[lam].velocity(tgt.z_t, tgt.label, f)
            l_teacher = torch.mean((v_s.float() - tgt.v_teacher) ** 2)
            l_true = torch.mean((v_s.float() - tgt.v_true) ** 2)
            loss = (1.0 - lam) * l_teacher + lam * l_true
            learners[lam].step(loss)
            sums[lam] += loss.item()
            done[lam] = it + 1
            if stops[lam].check(it + 1, log):
                active.discard(lam)
        if state_dir is not None and active and (it + 1) % save_every(any_cfg) == 0:
            by_name = {lam: n for n, lam in names.items()}
            extra = {
                "sums": {by_name[lam]: v for lam, v in sums.items()},
                "done": {by_name[lam]: v for lam, v in done.items()},
                "active": sorted(by_name[lam] for lam in active),
                "seconds": before + time.perf_counter() - t0,
            }
            save_round_state(
                state_dir,
                done=it + 1,
                learners={n: learners[lam] for n, lam in names.items()},
                stops={n: stops[lam] for n, lam in names.items()},
                extra=extra,
                gen=gen,
            )
            log.flush()  # the log on disk reaches as far as the state a resume takes
    for stop in stops.values():
        stop.restore_best()
    means = {
        lam: {"student": sums[lam] / max(done[lam], 1), "iterations": done[lam]} for lam in sums
    }
    for m in means.values():
        m["seconds"] = before + time.perf_counter() - t0
    return {lam: learners[lam].ema for lam in students}, means


def _resume(
    dirs: dict[float, Path],
    students: dict[float, TrajectoryModel],
    parent: dict[float, str | None],
    reports: dict[float, list[dict[str, Any]]],
    gen: torch.Generator,
    conv: str,
    device: str,
) -> None:
    """Pick up every lambda after a round finished earlier, as if it had just run."""
    for lam, d in dirs.items():
        done = json.loads((d / "report.json").read_text())
        parent[lam] = done["parents_after"]["student"]
        model = checkpoint.load_checkpoint(d / "student")[0]
        students[lam] = trainable_copy(model, conv).to(device)
        reports[lam].append(done)
    rng = checkpoint.load_tensors(next(iter(dirs.values())) / "rng.safetensors")
    gen.set_state(rng["rng"])
    torch.set_rng_state(rng["global_rng"])


def distill_lambdas(
    cfg: DistillConfig,
    *,
    lams: list[float],
    teacher_card: Card,
    student: TrajectoryModel,
    teachers_from: Path,
    train_set: WindowSet,
    val_set: WindowSet,
    out: Path,
    provenance: Provenance | None = None,
    device: str = "cpu",
    keep_stop_rule: bool = True,
) -> dict[float, list[dict[str, Any]]]:
    """Distil one student per lambda through every round of ``teachers_from``'s chain.

    Rounds finished earlier (every lambda's ``report.json``) are skipped; a resumed
    sweep refuses another configuration and keeps the stop rule it started with
    (``keep_stop_rule``, :func:`cddm.training.distill.check_record`).
    Returns each lambda's round reports.
    """
    if not lams or len(set(lams)) != len(lams) or not all(0.0 <= lam <= 1.0 for lam in lams):
        raise ValueError(f"lambdas must be distinct values in [0, 1], got {lams}")
    if cfg.method != "cpd":
        raise ValueError("a lambda sweep distils the small model with CPD's targets")
    out.mkdir(parents=True, exist_ok=True)
    with exclusive(out), (out / "log.jsonl").open("a") as log:
        record = {
            "distill_config": cfg.to_dict(),  # its lam unused: each student has one of lams
            "lams": lams,
            "teacher": teacher_card.weights_sha256,
            "teachers_from": str(teachers_from),
        }
        cfg = replace(cfg, **check_record(out, record, keep_stop_rule=keep_stop_rule))
        torch.manual_seed(cfg.seed)
        origin = provenance or Provenance()
        cfgs = {lam: replace(cfg, lam=lam) for lam in lams}
        conv = "paper" if cfg.target == "paper" else "standard"
        students = {lam: trainable_copy(student, conv).to(device) for lam in lams}
        gen = torch.Generator().manual_seed(cfg.seed)
        val_idx = val_subset(val_set, cfg.val_windows, cfg.seed)
        select_idx = val_subset(val_set, cfg.val_windows, cfg.seed + 1)
        parent = {lam: origin.student_parent for lam in lams}
        reports: dict[float, list[dict[str, Any]]] = {lam: [] for lam in lams}
        for n, k in enumerate(round_schedule(teacher_card.steps, cfg.final_steps), start=1):
            dirs = {lam: round_dir(lam_dir(out, lam), n, k) for lam in lams}
            if all((d / "report.json").is_file() for d in dirs.values()):  # resume after it
                _resume(dirs, students, parent, reports, gen, conv, device)
                continue
            path = teachers_from / round_dir(teachers_from, n, k).name / "teacher"
            teacher = frozen_copy(checkpoint.load_checkpoint(path)[0]).to(device)

            def scorer(k: int = k) -> Any:
                def score(model: TrajectoryModel) -> float:
                    res = val_metrics(model, val_set, select_idx, k, cfg, "fp32")
                    return res["min_ade"] + res["min_fde"]

                return score if cfg.val_every is not None else None

            shared = round_dir(out, n, k)  # the round's mid-round state, shared by the lambdas
            emas, means = _round(
                cfgs,
                teacher,
                students,
                k,
                train_set,
                gen,
                {lam: scorer() for lam in lams},
                log,
                state_dir=shared,
            )
            seconds = means[lams[0]]["seconds"]  # training time, across restarts
            for lam in lams:
                rep = _save_lambda_round(
                    cfgs[lam],
                    origin,
                    teacher_card,
                    emas[lam],
                    n,
                    k,
                    dirs[lam],
                    val=(val_set, val_idx),
                    parent=parent[lam],
                    device=device,
                )
                rep.update(seconds=seconds, iterations=means[lam]["iterations"])
                rep["losses"] = {"student": means[lam]["student"]}
                parent[lam] = rep["parents_after"]["student"]
                (dirs[lam] / "report.json").write_text(json.dumps(rep, indent=2) + "\n")
                checkpoint.save_tensors(
                    dirs[lam] / "rng.safetensors",
                    {"rng": gen.get_state(), "global_rng": torch.get_rng_state()},
                )
                reports[lam].append(rep)
                students[lam] = trainable_copy(emas[lam], conv)
            clear_round_state(shared)
            log.write(json.dumps({"event": "round", "round": n, "steps": k}) + "\n")
            log.flush()
    return reports


def _save_lambda_round(
    cfg: DistillConfig,
    origin: Provenance,
    teacher_card: Card,
    ema: TrajectoryModel,
    n: int,
    k: int,
    rdir: Path,
    *,
    val: tuple[WindowSet, np.ndarray],
    parent: str | None,
    device: str,
) -> dict[str, Any]:
    """Evaluate a lambda's EMA student on the val subset and save its checkpoint."""
    s_val = val_metrics(ema, val[0], val[1], k, cfg, "fp32")
    card = card_template(cfg, origin, teacher_card.steps, device, ema).with_(  # its encoder
        round=n,
        steps=k,
        parent=parent,
        metrics={f"val_{m}@{k}": v for m, v in s_val.items()},
    )
    full = checkpoint.save_checkpoint(rdir / "student", ema, trained_card(card, ema, cfg, device))
    return {
        "round": n,
        "steps": k,
        "lambda": cfg.lam,
        "student_val": s_val,
        "versions": {"student": full.version_name()},
        "parents_after": {"student": full.weights_sha256, "teacher": None},
    }
