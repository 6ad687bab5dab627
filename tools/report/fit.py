"""How closely each chain's H=16 student fits the targets it is distilled to (val).

A round's report (``results/full/<scene>/rounds/<run>/round<n>-k<K>.json``, copied from
the run by ``python scripts/full_queue.py --collect``) holds its mean training losses
and its students' val scores. With the exact target every chain regresses the same
quantity, so the losses compare across chains:

- PD: the student against its own previous round (the small model its own teacher);
- the CPD chain (lambda 0.5): the student against the co-distilled H=256 teacher's
  two half-steps (``student_teacher``; its total loss mixes in the data term), and that
  H=256 teacher against its own previous round (``accelerate``);
- the lambda = 0 student of the exact-target sweep: the H=16 student on the chain's
  teachers with no data term (its whole loss is the fit).

A student that cannot follow its teacher's targets shows a fit loss far above what the
same targets cost a model of the teacher's size. Val scores: each round's student on
the chain's val selection subset (the same windows for every chain of a scene).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

RUNS = {"pd": "pd-exact", "cpd": "cpd-exact", "lam0": "sweep-exact/lam0"}


def _rounds(run: Path) -> dict[int, dict[str, Any]]:
    """The run's round reports by K."""
    out = {}
    for path in run.glob("round*.json"):
        if re.fullmatch(r"round\d+-k\d+\.json", path.name):
            rep = json.loads(path.read_text())
            out[int(rep["steps"])] = rep
    return out


def _val(rep: dict[str, Any] | None) -> str:
    if rep is None:
        return "–"
    v = rep["student_val"]
    return f"{v['min_ade']:.3f} / {v['min_fde']:.3f}"


def _loss(rep: dict[str, Any] | None, key: str) -> float | None:
    if rep is None:
        return None
    value = rep.get("losses", {}).get(key)
    return None if value is None else float(value)


def _cell(value: float | None) -> str:
    return "–" if value is None else f"{value:.4f}"


def _cost(rep: dict[str, Any] | None) -> str:
    """A round's length and wall time (its training, across restarts; val included)."""
    if rep is None or "iterations" not in rep or "seconds" not in rep:
        return "–"
    return f"{int(rep['iterations'])}, {float(rep['seconds']) / 60:.0f} min"


def _lam(run: Path) -> str:
    """The run's lambda, from the configuration copied beside its reports."""
    record = run / "config.json"
    if not record.is_file():
        return "lambda ?"
    return f"lambda {json.loads(record.read_text())['distill_config']['lam']:g}"


def scene_lines(scene: str, rounds: Path) -> list[str]:
    """One scene's table (empty when neither chain has a finished round)."""
    runs = {name: _rounds(rounds / rel) for name, rel in RUNS.items()}
    ks = sorted({k for r in runs.values() for k in r}, reverse=True)
    if not runs["pd"] and not runs["cpd"]:
        return []
    lines = [
        f"**{scene}** (training losses: means over each round's iterations; val: minADE20 / "
        "minFDE20 of the round's student)",
        "",
        "| K | PD: student vs itself | CPD: student vs H=256 | CPD: H=256 vs itself | "
        f"lambda 0: student vs H=256 | PD val | CPD ({_lam(rounds / RUNS['cpd'])}) val | "
        "lambda 0 val | CPD iterations, wall time |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    ratios, versus = [], []
    for k in ks:
        pd, cpd, lam0 = (runs[n].get(k) for n in ("pd", "cpd", "lam0"))
        fit_pd, fit_cpd = _loss(pd, "student"), _loss(cpd, "student_teacher")
        fit_lam0 = _loss(lam0, "student")
        if fit_pd and fit_cpd:
            ratios.append((k, fit_cpd / fit_pd))
        if pd is not None and lam0 is not None:
            a, b = (sum(r["student_val"][m] for m in ("min_ade", "min_fde")) for r in (lam0, pd))
            versus.append((k, a / b - 1))
        lines.append(
            f"| {k} | {_cell(fit_pd)} | {_cell(fit_cpd)} | {_cell(_loss(cpd, 'accelerate'))} | "
            f"{_cell(fit_lam0)} | {_val(pd)} | {_val(cpd)} | {_val(lam0)} | {_cost(cpd)} |"
        )
    if ratios or versus:
        lines.append("")
    if ratios:
        lines.append(
            "- The CPD student's fit loss against the H=256 teacher, over PD's against itself: "
            + ", ".join(f"K={k} {r:.1f}x" for k, r in ratios)
            + "."
        )
    if versus:
        lines.append(
            "- Val, the lambda 0 student against PD's (minADE + minFDE, this subset): "
            + ", ".join(f"K={k} {d:+.1%}" for k, d in versus)
            + "."
        )
    return [*lines, ""]


def section(results_root: Path) -> list[str]:
    """Every scene of ``results_root/full`` with round reports."""
    scenes = sorted(p.parent.name for p in (results_root / "full").glob("*/rounds"))
    body = [line for s in scenes for line in scene_lines(s, results_root / "full" / s / "rounds")]
    if not body:
        return []
    machine = results_root / "full" / "machine.json"
    where = json.loads(machine.read_text()) if machine.is_file() else {}
    return [
        "### Distillation fit (val)",
        "",
        "From each finished round's report (`python scripts/full_queue.py --collect` copies",
        "them to `results/full/<scene>/rounds/`). With the exact target every chain regresses",
        "the same quantity, so the losses compare: PD's student against its own previous round,",
        "the CPD chain's student against the co-distilled H=256 teacher's two half-steps (its",
        "total also holds the data term), that teacher against its own previous round, and the",
        "exact-target sweep's lambda = 0 student against the same H=256 teachers. Val: the",
        "round's student on the chain's selection subset (the same windows for every chain of",
        f"a scene). Machine: {where.get('cpu', 'not recorded')}, {where.get('cores', '?')} cores;",
        "`full` preset; a round's wall time is its training's and val's, across restarts, with",
        "the queue's other run beside it (two runs at a time, one torch thread each).",
        "",
        *body,
    ]
