"""Diffusion pretraining with the v-target (``cddm train`` / ``cddm pretrain``).

Teacher (H=256): encoder and denoiser trained jointly. Student (H=16): the
teacher's encoder is copied in and frozen (eval mode, no gradient), so teacher
and student see one shared context f, which distillation needs.

Every epoch: one pass of the :class:`~cddm.training.learner.Learner` over the
(sampled) training windows; then (every ``val_every``-th epoch and after the
last) the EMA model is scored on a fixed, seeded subset of the **val** split
(minADE20 + minFDE20 with DDIM at ``val_steps``) and the best one is kept in
``best/``. The test split is never read here.
Training state (Learner state, RNG, log position) is saved in ``state/``
after every epoch, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from cddm.data.features import Batch, collate
from cddm.data.windows import WindowSet
from cddm.diffusion import losses
from cddm.eval.evaluate import autocast, evaluate_windows, resolve_precision, val_subset
from cddm.model import dropout, fused, trunk
from cddm.model.trajectory import ModelConfig, TrajectoryModel, feature_args
from cddm.store import checkpoint
from cddm.store.card import Card, Role
from cddm.training import state as run_state
from cddm.training.config import MIRROR_SEED_OFFSET, TrainConfig, model_config
from cddm.training.learner import Learner, OptimConfig, freeze

BEST_DIR = run_state.BEST_DIR
LOG_FILE = "log.jsonl"


@dataclass
class RunInfo:
    """What a finished (or resumed-and-finished) run reports."""

    best_dir: Path
    best_epoch: int
    best_val: dict[str, float]
    seconds: float
    seconds_per_epoch: float
    epochs: int  # the schedule's length
    epochs_run: int = 0  # fewer when the run stopped early
    stopped_early: bool = False
    # by this call (0: found finished, or resumed at its end); not part of the run's identity
    epochs_trained: int = field(default=0, compare=False)


@dataclass
class _Run:
    """Everything one pretraining run carries from epoch to epoch."""

    cfg: TrainConfig
    card: Card  # provenance of the checkpoints this run writes
    learner: Learner[TrajectoryModel]
    gen: torch.Generator
    mirror_gen: torch.Generator | None  # TrainConfig.mirror's draws, apart from gen's
    frozen_encoder: bool
    # the frozen encoder's context natively (cddm.model.fused.FrozenEncoder), or None:
    # the model's own encoder (a teacher's trains; bf16, CUDA or no native module)
    frozen_context: Callable[[Batch], Tensor] | None
    device: torch.device
    per_epoch: int
    batches_per_epoch: int
    val_idx: np.ndarray
    meta: dict[str, Any]
    # settings of RESUME_MAY_CHANGE this call changed from the saved state's: [had, now]
    changed: dict[str, list[Any]] = field(default_factory=dict)


def _build_model(
    cfg: TrainConfig, card: Card, encoder_from: Path | None, model_data: dict[str, Any]
) -> tuple[TrajectoryModel, Card]:
    """The model to train: a student gets the teacher's encoder, copied and frozen."""
    torch.manual_seed(cfg.seed)
    model = TrajectoryModel(model_config(cfg, model_data))
    if encoder_from is None:
        return model, card
    teacher, teacher_card = checkpoint.load_checkpoint(encoder_from)
    if _data_side(teacher.config) != _data_side(model.config):
        raise ValueError(
            f"the teacher {encoder_from} was trained for other data "
            f"({_data_side(teacher.config)}) than this run ({_data_side(model.config)})"
        )
    if teacher.config.encoder != model.config.encoder:
        model = TrajectoryModel(replace(model.config, encoder=teacher.config.encoder))
    model.encoder.load_state_dict(teacher.encoder.state_dict())
    freeze(model.encoder)
    return model, card.with_(encoder_from=teacher_card.weights_sha256)


def _data_side(config: ModelConfig) -> tuple[Any, ...]:
    return (
        config.dt,
        config.history,
        config.horizon,
        config.standardisation,
        config.neighbour_radius,
        config.frame,
        config.cv_residual,
    )


def _start(
    cfg: TrainConfig,
    card: Card,
    train_set: WindowSet,
    val_set: WindowSet,
    out: Path,
    encoder_from: Path | None,
    device: torch.device,
    model_data: dict[str, Any],
) -> _Run:
    model, card = _build_model(cfg, card, encoder_from, model_data)
    model.to(device)
    per_epoch = (
        len(train_set)
        if cfg.windows_per_epoch is None
        else min(cfg.windows_per_epoch, len(train_set))
    )
    batches = max(1, per_epoch // cfg.batch_size)
    optim = OptimConfig(
        lr=cfg.lr,
        weight_decay=cfg.weight_decay,
        grad_clip=cfg.grad_clip,
        ema_decay=cfg.ema_decay,
        total_steps=cfg.epochs * batches,
    )
    run = _Run(
        cfg=cfg,
        card=card,
        learner=Learner(model, optim),
        gen=torch.Generator().manual_seed(cfg.seed),
        mirror_gen=(
            torch.Generator().manual_seed(cfg.seed + MIRROR_SEED_OFFSET) if cfg.mirror else None
        ),
        frozen_encoder=encoder_from is not None,
        frozen_context=None,  # set below, from the weights the run trains with
        device=device,
        per_epoch=per_epoch,
        batches_per_epoch=batches,
        val_idx=val_subset(val_set, cfg.val_windows, cfg.seed),
        meta={"epoch": 0, "best_score": None, "best_epoch": -1, "best_val": None, "seconds": 0.0},
    )
    where = run_state.latest_state(out)
    if where is not None:
        tensors, meta = run_state.load_state(where)
        if "learner" not in meta:
            raise ValueError(
                f"{where} is training state of an older layout (before the Learner); "
                "start a new --out directory"
            )
        wanted = cfg.to_dict()
        # a state from before a setting existed has its default (val_every: 1)
        had = {**_DEFAULTS, **meta.get("train_config", wanted)}
        if _without(had, RESUME_MAY_CHANGE) != _without(wanted, RESUME_MAY_CHANGE):
            raise ValueError(
                f"{out} holds a run with another training configuration; use a new --out directory"
            )
        _check_patience(had["patience"], wanted["patience"], out)
        run.changed = {k: [had[k], wanted[k]] for k in RESUME_MAY_CHANGE if had[k] != wanted[k]}
        if "epochs_by_precision" not in meta and int(meta["epoch"]) > 0:
            # a state from before the count: its log's epoch lines say how each epoch ran
            meta["epochs_by_precision"] = _logged_precisions(out, int(meta["epoch"]), had)
        run.learner.load_state(tensors, meta.pop("learner"))
        run.gen.set_state(tensors["rng"])
        if run.mirror_gen is not None:
            if "mirror_rng" not in tensors:
                raise ValueError(
                    f"{where} holds no state of the mirror's generator (a run of before "
                    "TrainConfig.mirror); start a new --out directory"
                )
            run.mirror_gen.set_state(tensors["mirror_rng"])
        if "global_rng" in tensors:  # dropout's generator
            torch.set_rng_state(tensors["global_rng"])
        run.meta = {k: v for k, v in meta.items() if k != "train_config"}
    run_state.settle_best(out, int(run.meta["best_epoch"]))  # what a kill left
    how_trunk = trunk.impl_for(model.denoiser, device, resolve_precision(cfg.precision, device))
    card = card.with_(precision={**(card.precision or {}), "trunk": how_trunk})
    run.card = card
    if encoder_from is not None:  # after the state: the encoder it holds is the one to fold
        run.frozen_context = fused.frozen_context(
            model.encoder, device, resolve_precision(cfg.precision, device)
        )
        how = "native" if run.frozen_context is not None else "torch"
        run.card = card.with_(precision={**(card.precision or {}), "frozen_encoder": how})
    return run


# What a resumed run may change: when val is scored and when the run stops (the epochs
# trained so far are what they are; the change is logged and recorded in the state and
# the cards). A run stopped early under a patience that the new one would not have
# stopped it at goes on from its saved state.
#
# And the training precision: "auto" trains each epoch in bf16 where the machine has it
# natively and in fp32 elsewhere (a run's state moves between machines, and bf16 without
# native support is ~10x slower), so a run may change precision at a resume. Weights,
# optimiser and EMA are fp32 either way; each epoch's log line says how it was trained,
# and the state and the best checkpoint's card count the epochs of each
# (``epochs_by_precision``; bf16 against fp32 on val: KIND=precision scripts/check_impl.sh).
RESUME_MAY_CHANGE = ("val_every", "patience", "precision")


_DEFAULTS = {f.name: f.default for f in fields(TrainConfig) if f.default is not MISSING}


def _without(cfg: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: v for k, v in cfg.items() if k not in keys}


def _logged_precisions(out: Path, epochs: int, had: dict[str, Any]) -> dict[str, int]:
    """Epochs 1..``epochs`` of the run in ``out`` counted by the precision each epoch's
    log line records (the last line of an epoch logged twice: one rerun after a kill);
    an epoch without a line counts at the state's own precision ("auto" as fp32: before
    the count, "auto" ran in fp32 on every CPU that trained these runs)."""
    logged: dict[int, str] = {}
    log = out / LOG_FILE
    if log.is_file():
        for line in log.read_text().splitlines():
            rec = json.loads(line) if line.strip() else {}
            if rec.get("event") == "epoch" and "precision" in rec and rec["epoch"] <= epochs:
                logged[int(rec["epoch"])] = str(rec["precision"])
    fallback = "fp32" if had["precision"] == "auto" else str(had["precision"])
    counts: dict[str, int] = {}
    for epoch in range(1, epochs + 1):
        p = logged.get(epoch, fallback)
        counts[p] = counts.get(p, 0) + 1
    return counts


def _validates(cfg: TrainConfig, epoch: int) -> bool:
    """Whether ``epoch`` (from 0) ends with a val score: every ``val_every``-th and the last."""
    return (epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs


def _save(run: _Run, out: Path) -> None:
    tensors, learner_meta = run.learner.state()
    tensors["rng"] = run.gen.get_state()
    if run.mirror_gen is not None:
        tensors["mirror_rng"] = run.mirror_gen.get_state()
    tensors["global_rng"] = torch.get_rng_state()  # dropout draws from torch's global generator
    meta = {**run.meta, "train_config": run.cfg.to_dict(), "learner": learner_meta}
    run_state.save_state(out, tensors, meta)


def _train_epoch(
    run: _Run, train_set: WindowSet, epoch: int, log: IO[str], progress: bool
) -> float:
    """One epoch of v-loss steps; returns the mean training loss."""
    cfg, learner, gen = run.cfg, run.learner, run.gen
    model = learner.model
    model.train()
    if run.frozen_encoder:
        model.encoder.eval()
    order = torch.randperm(len(train_set), generator=gen).numpy()[: run.per_epoch]
    bar = tqdm(
        range(run.batches_per_epoch),
        desc=f"{run.card.role} epoch {epoch + 1}/{cfg.epochs}",
        disable=not progress,
        leave=False,
    )
    loss_sum = 0.0
    for b in bar:
        step, lr = learner.step_count, learner.lr
        idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
        # Random draws on the CPU generator, then moved: one stream on every device.
        batch = collate(
            train_set,
            idx,
            rotate=True,
            generator=gen,
            mirror=run.mirror_gen,
            **feature_args(model.config),
        ).to(run.device)
        t = losses.discrete_times(len(idx), cfg.steps, gen).to(run.device)
        eps = torch.randn(batch.fut_vel.shape, generator=gen).to(run.device)
        with autocast(cfg.precision, run.device):
            if run.frozen_context is not None:
                f = run.frozen_context(batch)
            else:
                with torch.set_grad_enabled(not run.frozen_encoder):
                    f = model.encode(batch)
            loss = losses.v_loss(model.velocity, batch.fut_vel, f, t, eps)
        grad_norm = learner.step(loss)
        loss_sum += loss.item()
        bar.set_postfix(loss=f"{loss.item():.4f}", lr=f"{lr:.2e}")
        if step % 50 == 0:
            rec = {"event": "step", "epoch": epoch, "step": step, "loss": loss.item()}
            log.write(json.dumps({**rec, "grad_norm": grad_norm, "lr": lr}) + "\n")
    return loss_sum / run.batches_per_epoch


def _select(run: _Run, val_set: WindowSet, epoch: int, out: Path) -> tuple[dict[str, float], bool]:
    """Score the EMA model on the val subset; stage it for ``best/`` if it is the best so far."""
    cfg = run.cfg
    val = evaluate_windows(
        run.learner.ema,
        val_set,
        run.val_idx,
        num_samples=cfg.val_samples,
        steps=cfg.val_steps,
        seed=cfg.seed,
        precision=cfg.eval_precision,
    )
    score = val["min_ade"] + val["min_fde"]
    improved = run.meta["best_score"] is None or score < run.meta["best_score"]
    if improved:
        run.meta.update(best_score=score, best_epoch=epoch, best_val=val)
        metrics = {f"val_{k}@{cfg.val_steps}": v for k, v in val.items()}
        card = run.card.with_(
            precision={**(run.card.precision or {}), "epochs": _epochs_by_precision(run.meta)},
            epoch=epoch + 1,
            metrics=metrics | {"val_windows": len(run.val_idx), "val_samples": cfg.val_samples},
        )
        # staged: best/ changes only once the state naming this epoch is saved (_epochs)
        checkpoint.save_checkpoint(run_state.stage_best(out), run.learner.ema, card)
    return val, improved


def _epochs_by_precision(meta: dict[str, Any]) -> dict[str, int]:
    """The epochs trained so far in each precision, the one being scored included."""
    return dict(meta.get("epochs_by_precision", {}))


def _lifted(cfg: TrainConfig, meta: dict[str, Any]) -> bool:
    """Whether a run that stopped early goes on under ``cfg``: its schedule has epochs
    left and ``cfg.patience`` would not have stopped it where it stopped."""
    stopped = meta.get("stopped_early") is not None
    return stopped and int(meta["epoch"]) < cfg.epochs and not _patience_ran_out(cfg, meta)


def _check_patience(had: int | None, wanted: int | None, out: Path) -> None:
    """A resumed run may raise its patience (or drop it: None), not lower it: under a
    lower one it might have stopped before the epochs it has run, with another best."""
    if wanted is not None and (had is None or wanted < had):
        raise ValueError(
            f"{out} trains under patience {had}; a lower patience ({wanted}) could have "
            "stopped it earlier than it has run: train it anew in another --out directory"
        )


def _patience_ran_out(cfg: TrainConfig, meta: dict[str, Any]) -> bool:
    """No val improvement in the last ``cfg.patience`` epochs (epochs counted from 1)."""
    if cfg.patience is None:
        return False
    return int(meta["epoch"]) - (int(meta["best_epoch"]) + 1) >= cfg.patience


def _card(
    cfg: TrainConfig, role: Role, data: dict[str, Any], preset: str | None, device: str
) -> Card:
    """What every checkpoint of the run records (its epoch and metrics are added later)."""
    return Card(
        role=role,
        steps=cfg.steps,
        method="pretrain",
        data=data,
        preset=preset,
        train_config=cfg.to_dict(),
        ema_warmup=True,  # cards without this key predate the EMA warm-up
        precision={
            "train": resolve_precision(cfg.precision, device),
            "val": resolve_precision(cfg.eval_precision, device),
            "compile": "eager",  # torch.compile was no faster here (results/bench_train.json)
            "dropout": dropout.impl_for(device, resolve_precision(cfg.precision, device)),
            # where the masks are native, the attention weights are dropped by them too
            "attention_dropout": dropout.impl_for(device, resolve_precision(cfg.precision, device)),
        },
    )


def pretrain(
    cfg: TrainConfig,
    *,
    role: Role,
    train_set: WindowSet,
    val_set: WindowSet,
    out: Path,
    data: dict[str, Any],
    preset: str | None = None,
    encoder_from: Path | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    device: str = "cpu",
    model_data: dict[str, Any] | None = None,
) -> RunInfo:
    """Train one model; resumes from ``out/state`` if present. Returns the best run info.

    ``data`` describes the training data for the card (dataset, scene, splits,
    window counts). ``stop_after`` ends the call after that many epochs in
    total (the schedule still spans ``cfg.epochs``), like an interruption;
    calling again resumes. ``device``: where the model trains ("cpu", "cuda").
    ``model_data``: the model fields the dataset fixes (:class:`cddm.training.data.
    TrainingData`; ETH-UCY's defaults when None).
    """
    if role == "student" and encoder_from is None:
        raise ValueError(
            "a student needs encoder_from= (the teacher checkpoint whose encoder it shares)"
        )
    with run_state.exclusive(out):
        done = _finished(cfg, out)
        if done is not None:
            return done
        card = _card(cfg, role, data, preset, device)
        run = _start(
            cfg, card, train_set, val_set, out, encoder_from, torch.device(device), model_data or {}
        )
        t_run = time.perf_counter() - float(run.meta["seconds"])
        first_epoch = int(run.meta["epoch"])
        last_epoch = cfg.epochs if stop_after is None else min(stop_after, cfg.epochs)
        if _lifted(cfg, run.meta):
            # stopped under a shorter patience, which this one would not have: it goes on.
            # Logged and saved at once: a park or a kill before the next epoch ends must
            # not find the state still saying it stopped (nor lift it twice)
            with (out / LOG_FILE).open("a") as log:
                if run.changed:
                    event = {"event": "config_changed", "epoch": run.meta["epoch"]}
                    log.write(json.dumps({**event, "from_to": run.changed}) + "\n")
                event = {"event": "early_stop_lifted", "epoch": run.meta["epoch"]}
                log.write(json.dumps({**event, "patience": cfg.patience}) + "\n")
            run.changed = {}
            del run.meta["stopped_early"]
            (out / FINISHED_FILE).unlink(missing_ok=True)  # not finished until it is again
            _save(run, out)  # after the record is gone: a state beside it counts as done
        if run.meta.get("stopped_early"):  # resumed after an early stop: nothing left to do
            last_epoch = 0
        _epochs(run, train_set, val_set, out, last_epoch, t_run, progress)
        trained = int(run.meta["epoch"]) - first_epoch
        ended = run.meta.get("stopped_early") or int(run.meta["epoch"]) >= cfg.epochs
        if ended and (trained or not (out / FINISHED_FILE).is_file()):
            # (a call that trained nothing leaves the record of the call that did alone)
            finished = {**run.meta, "train_config": run.cfg.to_dict()}
            tmp = out / (FINISHED_FILE + ".tmp")
            tmp.write_text(json.dumps(finished, indent=2) + "\n")
            tmp.replace(out / FINISHED_FILE)
        return replace(_info(cfg, out, run.meta), epochs_trained=trained)


def _epochs(
    run: _Run,
    train_set: WindowSet,
    val_set: WindowSet,
    out: Path,
    last_epoch: int,
    t_run: float,
    progress: bool,
) -> None:
    """Train, score and save epoch by epoch up to ``last_epoch`` or an early stop."""
    cfg = run.cfg
    with (out / LOG_FILE).open("a") as log:
        for epoch in range(int(run.meta["epoch"]), last_epoch):
            if run.changed:  # logged once, where the changed run trains on (then saved)
                event = {"event": "config_changed", "epoch": epoch, "from_to": run.changed}
                log.write(json.dumps(event) + "\n")
                run.changed = {}
            t0 = time.perf_counter()
            train_loss = _train_epoch(run, train_set, epoch, log, progress)
            train_seconds = time.perf_counter() - t0
            trained_in = resolve_precision(cfg.precision, run.device)
            by = run.meta.setdefault("epochs_by_precision", {})
            by[trained_in] = by.get(trained_in, 0) + 1
            scored = _validates(cfg, epoch)
            val, improved = _select(run, val_set, epoch, out) if scored else ({}, False)
            record = {
                "event": "epoch",
                "epoch": epoch + 1,
                "train_loss": train_loss,
                "seconds": train_seconds,
                "val_seconds": time.perf_counter() - t0 - train_seconds,
                "validated": scored,
                **{f"val_{k}": v for k, v in val.items()},
                "precision": trained_in,
                "val_precision": resolve_precision(cfg.eval_precision, run.device),
                "dropout": dropout.impl_for(
                    run.device, resolve_precision(cfg.precision, run.device)
                ),
                "trunk": trunk.impl_for(
                    run.learner.model.denoiser,
                    run.device,
                    resolve_precision(cfg.precision, run.device),
                ),
                "best": improved,
                # what the epoch's seconds were measured under (a run's calls may differ)
                "threads": torch.get_num_threads(),
            }
            log.write(json.dumps(record) + "\n")
            log.flush()
            if progress:
                tqdm.write(json.dumps(record))
            run.meta["epoch"] = epoch + 1
            run.meta["seconds"] = time.perf_counter() - t_run
            if scored and epoch + 1 < cfg.epochs and _patience_ran_out(cfg, run.meta):
                run.meta["stopped_early"] = epoch + 1
                log.write(json.dumps({"event": "early_stop", "epoch": epoch + 1}) + "\n")
            _save(run, out)
            run_state.promote_best(out)
            if run.meta.get("stopped_early"):
                break


# A finished run's record (``out/finished.json``): the run's progress record and
# config, written when its last epoch (or its early stop) is saved. With it a
# finished run is known as finished without its training state, which is the size
# of four models and is not carried between machines (scripts/full_queue.py --park).
FINISHED_FILE = "finished.json"


def _finished(cfg: TrainConfig, out: Path) -> RunInfo | None:
    """The finished run in ``out`` when it has no training state left, else None."""
    if run_state.latest_state(out) is not None or not (out / FINISHED_FILE).is_file():
        return None
    meta: dict[str, Any] = json.loads((out / FINISHED_FILE).read_text())
    had = {**_DEFAULTS, **meta["train_config"]}
    if _without(had, RESUME_MAY_CHANGE) != _without(cfg.to_dict(), RESUME_MAY_CHANGE):
        raise ValueError(
            f"{out} holds a run with another training configuration; use a new --out directory"
        )
    if not (out / BEST_DIR).is_dir():
        raise ValueError(f"{out} says it finished, but its {BEST_DIR}/ checkpoint is missing")
    _check_patience(had.get("patience"), cfg.patience, out)
    if _lifted(cfg, meta):
        raise ValueError(
            f"{out} stopped early at epoch {meta['epoch']} under patience "
            f"{had['patience']}; under patience {cfg.patience} it would go on, but its "
            "training state is gone: train it anew in another --out directory"
        )
    return _info(cfg, out, meta)


def _info(cfg: TrainConfig, out: Path, meta: dict[str, Any]) -> RunInfo:
    seconds = float(meta["seconds"])
    epochs_run = int(meta["epoch"])
    return RunInfo(
        best_dir=out / BEST_DIR,
        best_epoch=int(meta["best_epoch"]) + 1,
        best_val=meta["best_val"] or {},
        seconds=seconds,
        seconds_per_epoch=seconds / max(epochs_run, 1),
        epochs=cfg.epochs,
        epochs_run=epochs_run,
        stopped_early=meta.get("stopped_early") is not None,
    )
