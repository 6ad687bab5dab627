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

Both of CPD's targets come from the same two teacher half-steps
(:func:`cddm.diffusion.target.distillation_targets`), so a sweep over targets and
lambdas (``targets=``, ``cddm distill --targets exact,paper --lams ...``) trains every
(target, lambda) student on one pair of teacher passes per iteration. Each target's
students are written under a directory of its own, as a sweep of that target alone
would write them; the round's mid-round state is kept under the first target's.

What a student sees is not what it would see trained alone, in two ways. Dropout
draws each student's masks from torch's one global generator in turn (other masks).
And a round stopped by val runs until the last of its students stops, so the
batches, times and noise of the next round start where that one left the generator:
from round 2 on, a student's draws depend on every student of its sweep (on the
other lambdas, and in a sweep over targets on the other target's students too).
Without dropout and with rounds of a fixed length, each student ends bit for bit
where it would trained alone (tested). Every student of a sweep is trained alike, so
the comparison between them is fair; each is one draw of its configuration.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Hashable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from cddm.data.windows import WindowSet
from cddm.diffusion.target import TARGETS
from cddm.eval.evaluate import autocast, eval_sampler, resolve_precision, val_subset
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.training.distill import (
    PASSES_KEY,
    DistillConfig,
    Provenance,
    RoundStop,
    card_template,
    clear_round_state,
    frozen_copy,
    frozen_encode,
    load_round_state,
    make_learner,
    passes_so_far,
    plan_record,
    refuse_another_record,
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


def _unit_name(unit: Hashable) -> str:
    """A student's name in the round state: ``lam<l>`` (one target), ``<target>-lam<l>``."""
    if isinstance(unit, tuple):
        target, lam = unit
        return f"{target}-lam{lam:g}"
    return f"lam{unit:g}"


class _Tee:
    """The log lines every target's log gets (a round's, a resume's)."""

    def __init__(self, logs: list[IO[str]]) -> None:
        self.logs = logs

    def write(self, text: str) -> int:
        for log in self.logs:
            log.write(text)
        return len(text)

    def flush(self) -> None:
        for log in self.logs:
            log.flush()


def _round(
    cfgs: Mapping[Any, DistillConfig],
    teacher: TrajectoryModel,
    students: Mapping[Any, TrajectoryModel],
    k: int,
    train_set: WindowSet,
    gen: torch.Generator,
    scores: Mapping[Any, Any],
    log: IO[str] | _Tee,
    state_dir: Path | None = None,
    unit_logs: Mapping[Any, IO[str]] | None = None,
) -> tuple[dict[Any, TrajectoryModel], dict[Any, dict[str, float]]]:
    """One round for every student on shared batches and teacher passes; each stops on
    its own. A student's key is its lambda, or (target, lambda) where the students'
    configurations name more than one target (each regresses its own).

    With ``state_dir``, progress is saved there every ``save_every`` iterations
    and an interrupted round continues from its last save. ``unit_logs``: where each
    student's val scores go (``log`` by default)."""
    any_cfg = next(iter(cfgs.values()))
    device = next(teacher.parameters()).device
    targets = tuple(sorted({c.target for c in cfgs.values()}))
    learners = {u: make_learner(m, cfgs[u]) for u, m in students.items()}
    stops = {u: RoundStop(cfgs[u], scores[u], learners[u], tag=_tag(u)) for u in students}
    own: dict[Any, Any] = dict(unit_logs) if unit_logs else dict.fromkeys(students, log)
    sums = {u: 0.0 for u in students}
    done = {u: 0 for u in students}
    active = set(students)
    encode, conv = frozen_encode(teacher), teacher.config.sampler
    start, before, t0 = 0, 0.0, time.perf_counter()
    carried: dict[str, Any] = {}  # what a later save must keep saying about this round
    passes = resolve_precision(any_cfg.teacher_passes, device)
    ran: dict[str, int] = {}  # iterations per precision of the teacher's passes
    carried[PASSES_KEY] = ran
    names = {_unit_name(u): u for u in students}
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
            ran.update(passes_so_far(extra, start))
            event = {"event": "resume", "steps": k, "iter": start}
            if "compacted_at" in extra:  # fp16, no AdamW moments (parked): said in every save
                carried["compacted_at"] = event["compacted_at"] = extra["compacted_at"]
            log.write(json.dumps(event) + "\n")
    for it in range(start, any_cfg.iterations):
        if not active:
            break
        f, tgts = round_inputs(any_cfg, teacher, train_set, gen, k, conv, device, encode, targets)
        ran[passes] = ran.get(passes, 0) + 1
        for u in sorted(active):
            tgt, lam = tgts[cfgs[u].target], cfgs[u].lam
            with autocast(any_cfg.precision, device):
                v_s = students[u].velocity(tgt.z_t, tgt.label, f)
            l_teacher = torch.mean((v_s.float() - tgt.v_teacher) ** 2)
            l_true = torch.mean((v_s.float() - tgt.v_true) ** 2)
            loss = (1.0 - lam) * l_teacher + lam * l_true
            learners[u].step(loss)
            sums[u] += loss.item()
            done[u] = it + 1
            if stops[u].check(it + 1, own[u]):
                active.discard(u)
        if state_dir is not None and active and (it + 1) % save_every(any_cfg) == 0:
            by_name = {u: n for n, u in names.items()}
            extra = {
                "sums": {by_name[u]: v for u, v in sums.items()},
                "done": {by_name[u]: v for u, v in done.items()},
                "active": sorted(by_name[u] for u in active),
                "seconds": before + time.perf_counter() - t0,
                **carried,
            }
            save_round_state(
                state_dir,
                done=it + 1,
                learners={n: learners[u] for n, u in names.items()},
                stops={n: stops[u] for n, u in names.items()},
                extra=extra,
                gen=gen,
            )
            for out in {id(x): x for x in (log, *own.values())}.values():
                out.flush()  # the logs on disk reach as far as the state a resume takes
    for stop in stops.values():
        stop.restore_best()
    means = {u: {"student": sums[u] / max(done[u], 1), "iterations": done[u]} for u in sums}
    for m in means.values():
        m["seconds"] = before + time.perf_counter() - t0
        m |= {f"{PASSES_KEY}:{p}": float(n) for p, n in ran.items()}
    return {u: learners[u].ema for u in students}, means


def _tag(unit: Hashable) -> dict[str, Any]:
    """What a student's val scores are tagged with in the log (its target: if several)."""
    if isinstance(unit, tuple):
        return {"target": unit[0], "lam": unit[1]}
    return {"lam": unit}


def _resume(
    dirs: Mapping[Any, Path],
    students: dict[Any, TrajectoryModel],
    parent: dict[Any, str | None],
    reports: dict[Any, list[dict[str, Any]]],
    gen: torch.Generator,
    convs: Mapping[Any, str],
    device: str,
) -> None:
    """Pick up every student after a round finished earlier, as if it had just run."""
    for u, d in dirs.items():
        done = json.loads((d / "report.json").read_text())
        parent[u] = done["parents_after"]["student"]
        model = checkpoint.load_checkpoint(d / "student")[0]
        students[u] = trainable_copy(model, convs[u]).to(device)
        reports[u].append(done)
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
    out: Path | None = None,
    outs: Mapping[str, Path] | None = None,
    provenance: Provenance | None = None,
    device: str = "cpu",
    keep_stop_rule: bool = True,
) -> dict[Any, list[dict[str, Any]]]:
    """Distil one student per lambda through every round of ``teachers_from``'s chain.

    ``out``: one target (``cfg.target``), its students under ``out/lam<l>/``; the
    reports are keyed by lambda. ``outs``: a directory per target (``{"exact": ...,
    "paper": ...}``), one student per target and lambda on the same teacher passes;
    the reports are keyed by (target, lambda). Rounds finished earlier (every
    student's ``report.json``) are skipped; a resumed sweep refuses another
    configuration (a sweep of more targets than it had included) and keeps the stop
    rule it started with (``keep_stop_rule``, :func:`cddm.training.distill.check_record`).
    """
    if not lams or len(set(lams)) != len(lams) or not all(0.0 <= lam <= 1.0 for lam in lams):
        raise ValueError(f"lambdas must be distinct values in [0, 1], got {lams}")
    if cfg.method != "cpd":
        raise ValueError("a lambda sweep distils the small model with CPD's targets")
    if (out is None) == (outs is None):
        raise ValueError("give out= (the one target cfg.target) or outs= (a directory per target)")
    multi = outs is not None
    where: dict[str, Path] = dict(outs) if outs is not None else {cfg.target: Path(str(out))}
    for target in where:
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    if len({p.resolve() for p in where.values()}) != len(where):
        raise ValueError(f"each target needs a directory of its own, got {where}")
    targets = list(where)
    units: list[Any] = [(t, lam) for t in targets for lam in lams] if multi else list(lams)

    def target_of(u: Any) -> str:
        return str(u[0]) if multi else cfg.target

    def lam_of(u: Any) -> float:
        return float(u[1]) if multi else float(u)

    with contextlib.ExitStack() as stack:
        for d in where.values():  # every directory held before any is read or written
            d.mkdir(parents=True, exist_ok=True)
            stack.enter_context(exclusive(d))
        records = {
            target: {
                # its lam unused: each student has one of lams
                "distill_config": replace(cfg, target=target).to_dict(),  # type: ignore[arg-type]
                "lams": lams,
                "teacher": teacher_card.weights_sha256,
                "teachers_from": str(teachers_from),
                **({"targets": targets} if multi else {}),
            }
            for target in targets
        }
        _check_together(where, records, lams)
        # every directory checked before any is written: a refusal leaves them as they were
        plans = [
            plan_record(d, records[t], keep_stop_rule=keep_stop_rule) for t, d in where.items()
        ]
        rules = [plan.rule for plan in plans]
        if any(r != rules[0] for r in rules):
            raise ValueError(f"the targets' directories hold other stop rules: {rules}")
        for plan in plans:
            plan.apply()
        logs = {t: stack.enter_context((d / "log.jsonl").open("a")) for t, d in where.items()}
        cfg = replace(cfg, **rules[0])
        torch.manual_seed(cfg.seed)
        origin = provenance or Provenance()
        cfgs = {u: replace(cfg, target=target_of(u), lam=lam_of(u)) for u in units}  # type: ignore[arg-type]
        convs = {u: "paper" if target_of(u) == "paper" else "standard" for u in units}
        students = {u: trainable_copy(student, convs[u]).to(device) for u in units}
        gen = torch.Generator().manual_seed(cfg.seed)
        val_idx = val_subset(val_set, cfg.val_windows, cfg.seed)
        select_idx = val_subset(val_set, cfg.val_windows, cfg.seed + 1)
        parent = {u: origin.student_parent for u in units}
        reports: dict[Any, list[dict[str, Any]]] = {u: [] for u in units}
        shared_log = _Tee(list(logs.values())) if multi else logs[targets[0]]
        unit_logs = {u: logs[target_of(u)] for u in units}
        for n, k in enumerate(round_schedule(teacher_card.steps, cfg.final_steps), start=1):
            dirs = {u: round_dir(lam_dir(where[target_of(u)], lam_of(u)), n, k) for u in units}
            # the round's mid-round state, shared by the students: under the first target's
            shared = round_dir(where[targets[0]], n, k)
            if all((d / "report.json").is_file() for d in dirs.values()):  # resume after it
                _resume(dirs, students, parent, reports, gen, convs, device)
                clear_round_state(shared)  # a stop after the reports left it behind
                continue
            path = teachers_from / round_dir(teachers_from, n, k).name / "teacher"
            teacher = frozen_copy(checkpoint.load_checkpoint(path)[0]).to(device)

            def scorer(k: int = k) -> Any:
                def score(model: TrajectoryModel) -> float:
                    res = val_metrics(model, val_set, select_idx, k, cfg, "fp32")
                    return res["min_ade"] + res["min_fde"]

                return score if cfg.val_every is not None else None

            emas, means = _round(
                cfgs,
                teacher,
                students,
                k,
                train_set,
                gen,
                {u: scorer() for u in units},
                shared_log,
                state_dir=shared,
                unit_logs=unit_logs,
            )
            # training time, across restarts: the round's, shared by all its students (a
            # sweep over two targets trains eight: not comparable with a one-target sweep's)
            seconds = means[units[0]]["seconds"]
            for u in units:
                rep = _save_lambda_round(
                    cfgs[u],
                    origin,
                    teacher_card,
                    emas[u],
                    n,
                    k,
                    dirs[u],
                    val=(val_set, val_idx),
                    parent=parent[u],
                    device=device,
                )
                rep.update(seconds=seconds, iterations=means[u]["iterations"])
                rep["teacher_precision"] = resolve_precision(cfgs[u].teacher_passes, device)
                rep[PASSES_KEY] = {  # the round's iterations (shared by its students)
                    key.split(":", 1)[1]: int(v)
                    for key, v in means[u].items()
                    if key.startswith(PASSES_KEY)
                }
                rep["losses"] = {"student": means[u]["student"]}
                parent[u] = rep["parents_after"]["student"]
                (dirs[u] / "report.json").write_text(json.dumps(rep, indent=2) + "\n")
                checkpoint.save_tensors(
                    dirs[u] / "rng.safetensors",
                    {"rng": gen.get_state(), "global_rng": torch.get_rng_state()},
                )
                reports[u].append(rep)
                students[u] = trainable_copy(emas[u], convs[u])
            clear_round_state(shared)
            shared_log.write(json.dumps({"event": "round", "round": n, "steps": k}) + "\n")
            shared_log.flush()
    return reports


def _check_together(where: dict[str, Path], records: dict[str, Any], lams: list[float]) -> None:
    """Refuse, before anything is written, a sweep over targets whose directories do not
    go together: one holding another run, or one without a record beside another's
    trained rounds (the round they shared would be trained again)."""
    had = {t for t, d in where.items() if refuse_another_record(d, records[t]) is not None}
    trained = [
        p
        for d in where.values()
        for lam in lams
        for p in lam_dir(d, lam).glob("round*/report.json")
    ]
    if had and len(had) < len(where) and trained:
        missing = sorted(str(where[t]) for t in where if t not in had)
        raise ValueError(
            f"{', '.join(missing)} has no record of the sweep the other targets' directories "
            "trained rounds of: give the sweep all its directories, or use new ones"
        )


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
        "samplers": {"student_val": eval_sampler(ema)},  # cddm.eval.evaluate.eval_sampler
        "versions": {"student": full.version_name()},
        "parents_after": {"student": full.weights_sha256, "teacher": None},
    }
