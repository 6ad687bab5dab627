"""Carry a long training run across machines: a compact snapshot of its state.

A run's ``state/`` (weights, EMA, AdamW moments, RNG, schedule; about 88 MB
for an H=256 teacher) is exact but too large to keep in the repository, and a
CPU run of the paper's budget outlasts one session on one machine. A snapshot
keeps what the run cannot do without (~32 MB for an H=256 teacher). A new
checkout of main is all that reaches the next machine, so ``scripts/full_queue.py
--park`` commits the snapshot of an unfinished H=256 run under ``parked/``, where
git keeps every parked version for good. It holds:

* the model and its EMA in fp16 (rounded: ~5e-4 relative, far below what one
  training step changes), the RNG state, the epoch/selection metadata and the
  learning-rate schedule's position;
* the best checkpoint so far (``best/``), also in fp16, and the run's log;
* not the AdamW moments: the restored run starts them afresh, as a warm
  restart at the learning rate the schedule has reached (AdamW's bias
  correction makes the first steps well scaled).

The state of a distillation round in progress is compacted the same way
(:func:`compact_round_state`, about 33 MB for a CPD round instead of 110).

``python -m cddm.training.snapshot save RUN DEST`` / ``restore DEST RUN``.
A restored run is marked (``restored_from_snapshot`` in its state metadata and
log), so its results say it was continued this way.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from cddm.store import checkpoint
from cddm.training import state as run_state

SNAPSHOT = "snapshot.safetensors"
META = "snapshot.json"
BEST = "best"
LOG = "log.jsonl"
KEPT_PREFIXES = ("model.", "ema.")
_MOMENTS = re.compile(r"(^|\.)opt\.\d+\.")
KEPT_KEYS = ("rng", "mirror_rng", "global_rng", "ema_updates")


def _fp16(tensors: dict[str, torch.Tensor], keep: Callable[[str], bool]) -> dict[str, torch.Tensor]:
    """The tensors ``keep`` names, floating ones rounded to fp16 (generators exact)."""
    return {k: (v.half() if v.is_floating_point() else v) for k, v in tensors.items() if keep(k)}


def save_snapshot(run: Path, dest: Path) -> Path:
    """Write the snapshot of the run in ``run`` to ``dest`` (replaced)."""
    where = run_state.latest_state(run)
    if where is None:
        raise FileNotFoundError(f"{run}: no training state to snapshot")
    tensors, meta = run_state.load_state(where)
    kept = _fp16(tensors, lambda k: k.startswith(KEPT_PREFIXES) or k in KEPT_KEYS)
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    checkpoint.save_tensors(tmp / SNAPSHOT, kept)
    (tmp / META).write_text(json.dumps(meta, indent=2) + "\n")
    if (run / LOG).is_file():
        shutil.copyfile(run / LOG, tmp / LOG)
    best = run_state.best_for(run, int(meta.get("best_epoch", -1)))  # the state's own best
    if best is not None:
        model, card = checkpoint.load_checkpoint(best)
        # marked: its weights are rounded (its val metrics were measured before)
        card = card.with_(extra={**card.extra, "rounded_by_snapshot": "fp16"})
        checkpoint.save_checkpoint(tmp / BEST, model.half(), card)
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)
    return dest


def compact_round_state(rdir: Path, dest: Path) -> int:
    """Write the state of a distillation round in progress (``rdir``) to ``dest`` as a
    snapshot would keep it: every learner's weights and EMA and the stop rule's best EMAs
    in fp16, no AdamW moments (a warm restart where the schedule is, as for a restored
    pretraining run), the generators exact. The resumed round logs ``compacted_at``.
    Returns the iterations the state had done."""
    where = run_state.latest_state(rdir)
    if where is None:
        raise FileNotFoundError(f"{rdir}: no round state to compact")
    tensors, meta = run_state.load_state(where)
    # AdamW's moments are <learner>.opt.<p>.<m>, and a sweep's learner names hold dots
    # of their own (lam0.25): matched by the component, not by the position
    kept = _fp16(tensors, lambda k: _MOMENTS.search(k) is None)
    extra = meta["extra"]
    extra["compacted_at"] = [*extra.get("compacted_at", []), int(meta["done"])]
    run_state.save_state(dest, kept, meta)
    return int(meta["done"])


def restore_snapshot(dest: Path, run: Path) -> Path:
    """Recreate ``run``'s ``state/`` (and ``best/``) from a snapshot; refuses a run with state."""
    if run_state.latest_state(run) is not None:
        raise FileExistsError(f"{run} already has training state; not overwriting it")
    tensors = checkpoint.load_tensors(dest / SNAPSHOT)
    meta: dict[str, Any] = json.loads((dest / META).read_text())
    restored = {k: (v.float() if v.is_floating_point() else v) for k, v in tensors.items()}
    meta["restored_from_snapshot"] = [*meta.get("restored_from_snapshot", []), int(meta["epoch"])]
    run.mkdir(parents=True, exist_ok=True)
    if (dest / BEST).is_dir():  # staged first: a kill before the state leaves no state
        model, card = checkpoint.load_checkpoint(dest / BEST)
        checkpoint.save_checkpoint(run_state.stage_best(run), model.float(), card)
    run_state.save_state(run, restored, meta)
    run_state.promote_best(run)  # (or the resumed run does: settle_best)
    if (dest / LOG).is_file():
        shutil.copyfile(dest / LOG, run / LOG)
    with (run / LOG).open("a") as log:
        event = {"event": "restored_from_snapshot", "epoch": int(meta["epoch"])}
        log.write(json.dumps(event) + "\n")
    return run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cddm.training.snapshot", description=__doc__)
    p.add_argument("action", choices=("save", "restore"))
    p.add_argument("source", help="save: the run directory; restore: the snapshot")
    p.add_argument("dest", help="save: the snapshot directory; restore: the run directory")
    args = p.parse_args(argv)
    src, dst = Path(args.source), Path(args.dest)
    try:
        out = save_snapshot(src, dst) if args.action == "save" else restore_snapshot(src, dst)
    except (FileNotFoundError, FileExistsError) as exc:
        print(f"snapshot: error: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main())
