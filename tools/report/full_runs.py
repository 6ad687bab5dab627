"""The progress of the paper-budget (`full` preset) runs, from their logs under
``results/full/<scene>/<role>_log.jsonl`` (copied there by ``scripts/run_full_cpu.sh``
when a model finishes, and by hand, with its snapshot, when a session ends mid-run)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cddm.training.config import get_preset

ROLES = ("teacher", "student")


def _events(log: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def _row(
    scene: str, role: str, events: list[dict[str, Any]], superseded: str | None = None
) -> str | None:
    # one record per epoch: a run killed between its log line and its state save
    # repeats that epoch when it resumes (the later record is the one that counts)
    epochs = list({e["epoch"]: e for e in events if e.get("event") == "epoch"}.values())
    if not epochs:
        return None
    cfg = get_preset("full").for_role(role)  # type: ignore[arg-type]
    scored = [e for e in epochs if "val_min_ade" in e]  # val_every > 1 skips some epochs
    per_epoch = sum(e["seconds"] + e.get("val_seconds", 0.0) for e in epochs) / len(epochs)
    # an early stop stands unless a later patience lifted it (one lift per epoch: a lift
    # logged again by a call killed before it saved is the same lift)
    stopped, again = False, None
    lifted: list[int] = []
    for e in events:
        if e.get("event") == "early_stop":
            stopped = True
            again = e["epoch"] if lifted else None
        elif e.get("event") == "early_stop_lifted":
            stopped, again = False, None
            lifted = sorted({*lifted, e["epoch"]})
    # a restore is one event per epoch it restored at (a restore that was itself
    # interrupted and run again logs the same epoch twice)
    restored = sorted({e["epoch"] for e in events if e.get("event") == "restored_from_snapshot"})
    state = "stopped early" if stopped else ("done" if len(epochs) >= cfg.epochs else "unfinished")
    if superseded is not None:  # given up for a better recipe, or lost with a machine
        unfinished = not stopped and len(epochs) < cfg.epochs
        state = f"stopped by hand: {superseded}" if unfinished else f"{state}; {superseded}"
    at = ", ".join(map(str, restored))
    note = f"; restored from a snapshot after epoch {at}" if restored else ""
    if lifted:
        at = ", ".join(map(str, lifted))
        to = "to" if len(epochs) >= cfg.epochs else "toward"
        then = f"resumed {to} the schedule's end"
        if again:
            then = f"resumed and stopped again at epoch {again}"
        note += f"; stopped early at epoch {at}, then {then}"
    if scored:
        best = min(scored, key=lambda e: e["val_min_ade"] + e["val_min_fde"])
        last = scored[-1]
        vals = (
            f"{best['epoch']} | {best['val_min_ade']:.3f} / {best['val_min_fde']:.3f} | "
            f"{last['val_min_ade']:.3f} / {last['val_min_fde']:.3f}"
        )
    else:  # trained, not scored yet
        vals = "– | – | –"
    return (
        f"| {scene} | {role} | {len(epochs)} / {cfg.epochs} ({state}) | {vals} | "
        f"{_per_epoch(per_epoch)}{note} |"
    )


def _per_epoch(seconds: float) -> str:
    """An epoch's wall time: minutes, or seconds where under a minute (an H=16 student's
    epoch over a small scene takes seconds)."""
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def _stop_rule(who: str, patience: int | None) -> str:
    if patience is None:
        return f"{who} run every epoch"
    return f"{who} stop early after {patience} epochs without a better val score"


def full_runs_section(results_root: Path) -> list[str]:
    root = results_root / "full"
    rows = []
    for scene_dir in sorted(p for p in root.glob("*") if p.is_dir()):
        for role in ROLES:
            log = scene_dir / f"{role}_log.jsonl"
            note = scene_dir / "superseded.txt"  # a run given up for a better recipe
            why = note.read_text().strip() if note.is_file() else None
            if log.is_file():
                row = _row(scene_dir.name, role, _events(log), why)
                if row is not None:
                    rows.append(row)
    if not rows:
        return []
    machine = root / "machine.json"
    where = json.loads(machine.read_text()) if machine.is_file() else {}
    teacher, student = get_preset("full").teacher, get_preset("full").student
    return [
        "",
        "## Paper-budget runs (`full` preset, issue 11)",
        "",
        f"`SCENE=<s> scripts/run_full_cpu.sh` ({teacher.epochs} epochs over every training "
        f"window; {_stop_rule('teachers', teacher.patience)}, "
        f"{_stop_rule('students', student.patience)}),",
        "one or two runs at a time (threads and load in each run's summary, "
        "`results/full/<scene>/<role>_train.json`); val = minADE20 / minFDE20 at "
        f"K={teacher.val_steps} on the fixed val subset (selection",
        "only; test numbers come once the val sweep has chosen CPD's configuration, below). "
        "Minutes per epoch include the val",
        f"metric. Machine: {where.get('cpu', 'not recorded')}, {where.get('cores', '?')} cores.",
        "",
        "| scene | model | epochs | best epoch | best val | last val | per epoch |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]
