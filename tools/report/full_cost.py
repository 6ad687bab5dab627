"""What the paper's budget cost here: the hours of every paper-budget (`full` preset) run,
summed from what the runs recorded under ``results/full/<scene>/`` (never typed):

* pretraining: each epoch's training and val seconds in ``<role>_log.jsonl`` (an epoch
  logged twice, by a run killed before its state save, counted once);
* distillation: each round's seconds in ``rounds/<run>/round*.json`` (training and its
  val check, across restarts): the CPD chain (``cpd-*``), the val sweep's students
  (``sweep-*``, trained together in one process: its seconds once), PD (``pd-*``) and
  the ablations' and widths' runs;
* evaluation: each evaluation's sampling seconds (``results[K].seconds``, across
  restarts), the paired diagnostic's wall time and the spread diagnostic's seconds per
  model.

A run is one process on one torch thread, two at a time on the two cores: the hours are
a run's own (core-hours), and the machine's wall time is about half their sum.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

# a run's distillation rounds by the directory under rounds/ (the first match names it)
# (the ablations' and other widths' runs are "other distillation", as are the round
# experiments' runs outside rounds/)
DISTILL_KINDS = (
    ("cpd-h", "other distillation"),
    ("abl-", "other distillation"),
    ("cpd-", "CPD chain"),
    ("sweep-", "val sweep"),
    ("pd-", "PD"),
)
COLUMNS = ("pretraining", "CPD chain", "val sweep", "PD", "other distillation", "evaluation")


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def pretraining_seconds(log: Path) -> float:
    """Training plus val seconds over the log's epochs, each epoch once (the later record
    of a repeated epoch is the one that counts)."""
    epochs: dict[int, dict[str, Any]] = {}
    for line in log.read_text().splitlines():
        if line.strip():
            e = json.loads(line)
            if e.get("event") == "epoch":
                epochs[e["epoch"]] = e
    return sum(float(e["seconds"]) + float(e.get("val_seconds", 0.0)) for e in epochs.values())


def _rounds_seconds(run: Path, seen: set[tuple[str, float]]) -> float:
    """A run's rounds' seconds. The val sweep trains all its students in one process,
    and each student's record of a round carries that process's seconds: a round's
    seconds already counted (the same round, the same float) are not counted again."""
    total = 0.0
    for rec in sorted(run.glob("round*.json")):
        d = _json(rec)
        if isinstance(d, dict) and isinstance(d.get("seconds"), int | float):
            key = (rec.name, float(d["seconds"]))
            if key not in seen:
                seen.add(key)
                total += float(d["seconds"])
    return total


def _eval_seconds(d: dict[str, Any]) -> float:
    """An evaluation's sampling seconds over its K (across restarts); a diagnostic's wall
    time; 0 where neither was recorded."""
    per_k = d.get("results")
    if isinstance(per_k, dict):
        ks = [v.get("seconds") for v in per_k.values() if isinstance(v, dict)]
        secs = [float(s) for s in ks if isinstance(s, int | float)]
        if secs and len(secs) == len(ks):
            return sum(secs)
    rows = d.get("rows")
    if (
        isinstance(rows, list)
        and rows
        and all(isinstance(r, dict) and "seconds" in r for r in rows)
    ):
        return float(sum(r["seconds"] for r in rows))  # the spread diagnostic: per model
    for key in ("wall_s", "seconds"):
        if isinstance(d.get(key), int | float):
            return float(d[key])
    return 0.0


def scene_cost(scene_dir: Path) -> dict[str, float]:
    """Seconds per column of :data:`COLUMNS` for one directory of ``results/full``."""
    cost = dict.fromkeys(COLUMNS, 0.0)
    for log in scene_dir.glob("*_log.jsonl"):
        cost["pretraining"] += pretraining_seconds(log)
    seen: set[tuple[str, float]] = set()
    runs = {rec.parent for rec in scene_dir.rglob("round*.json")}
    for run in sorted(runs):
        rel = run.relative_to(scene_dir).parts
        if rel[:1] == ("rounds",) and len(rel) > 1:
            name = rel[1]
            kind = next((k for p, k in DISTILL_KINDS if name.startswith(p)), "other distillation")
        else:  # a round experiment's run (results/full/round_schedule/<arm>/)
            kind = "other distillation"
        cost[kind] += _rounds_seconds(run, seen)
    for f in scene_dir.rglob("*.json"):
        if f.name.startswith("round") or f.name.endswith(("train.json", "_card.json")):
            continue
        if f.relative_to(scene_dir).parts[0] == "rounds":
            continue
        d = _json(f)
        if not isinstance(d, dict):
            continue
        if "results" in d or f.name in ("paired-val.json", "spread-val.json"):
            cost["evaluation"] += _eval_seconds(d)
        elif isinstance(d.get("train_seconds"), int | float) and "wall_seconds" in d:
            # a round-length experiment (scripts/round_length.py): its training and its
            # estimates, one wall time
            cost["other distillation"] += float(d["wall_seconds"])
    return cost


def _h(seconds: float) -> str:
    if seconds <= 0:
        return "–"
    if seconds < 60:
        return "< 1 min"
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def full_cost_section(results_root: Path) -> list[str]:
    root = results_root / "full"
    if not root.is_dir():
        return []
    rows, kept, lost = [], dict.fromkeys(COLUMNS, 0.0), dict.fromkeys(COLUMNS, 0.0)
    for scene_dir in sorted(p for p in root.glob("*") if p.is_dir()):
        cost = scene_cost(scene_dir)
        total = sum(cost.values())
        if total <= 0:
            continue
        note = scene_dir / "superseded.txt"  # lost with a machine, or given up
        why = note.read_text().strip() if note.is_file() else ""
        into = lost if why else kept
        for c in COLUMNS:
            into[c] += cost[c]
        cells = " | ".join(_h(cost[c]) for c in COLUMNS)
        name = f"{scene_dir.name} ({why})" if why else scene_dir.name
        rows.append(f"| {name} | {cells} | {_h(total)} |")
    if not rows:
        return []

    def total_row(label: str, cost: dict[str, float]) -> str:
        cells = " | ".join(_h(cost[c]) for c in COLUMNS)
        return f"| **{label}** | {cells} | **{_h(sum(cost.values()))}** |"

    every = {c: kept[c] + lost[c] for c in COLUMNS}
    machine = _json(root / "machine.json") or {}
    where = f"{machine['cpu']}, {machine['cores']} cores" if machine else "not recorded"
    return [
        "",
        "### What the paper's budget cost here",
        "",
        "Hours of every paper-budget run so far, summed by `python -m tools.report` from what "
        "each run recorded (pretraining: each epoch's training and val seconds in its log; "
        "distillation: each round's seconds in `results/full/<scene>/rounds/`; evaluation: "
        "each evaluation's sampling seconds and the diagnostics' wall time; where a job "
        "recorded none, it is not counted). Each run is one process on one torch thread, "
        "two at a time on the two cores, "
        "so these are a run's own hours and the machine's wall time is about half their sum. "
        "Machines: the 2-core machines of the sessions that ran them, not one machine "
        f"throughout (the latest, `results/full/machine.json`: {where}).",
        "",
        "| runs (results/full/) | " + " | ".join(COLUMNS) + " | total |",
        "|---|" + "---|" * (len(COLUMNS) + 1),
        *rows,
        total_row("total kept", kept),
        *([total_row("total lost or given up", lost)] if any(lost.values()) else []),
        total_row("total", every),
    ]
