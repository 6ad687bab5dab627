"""Diffusion pretraining with the v-target (``cddm train``).

Teacher (H=256): encoder and denoiser trained jointly. Student (H=16): the
teacher's encoder is copied in and frozen (eval mode, no gradient), so teacher
and student see one shared context f, which distillation needs.

Every epoch: AdamW with a learning rate decaying linearly to 0, EMA of the
weights, gradient clipping; then the EMA model is scored on a fixed, seeded
subset of the **val** split (minADE20 + minFDE20 with DDIM at ``val_steps``)
and the best one is kept in ``best/``. The test split is never read here.
Training state (weights, EMA, optimiser, RNG, log position) is saved in
``state/`` after every epoch, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import copy
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from cddm.data.ethucy import DT
from cddm.data.features import collate
from cddm.data.windows import WindowSet
from cddm.diffusion import losses
from cddm.eval.evaluate import evaluate_windows, val_subset
from cddm.model.trajectory import ModelConfig, TrajectoryModel
from cddm.store import checkpoint
from cddm.training.config import Role, TrainConfig, model_config

STATE_DIR = "state"
BEST_DIR = "best"
LOG_FILE = "log.jsonl"


def ema_decay_at(decay: float, step: int) -> float:
    """EMA decay with warm-up: min(decay, (1 + n) / (10 + n)) after n updates.

    Without it the average keeps decay^n of its starting weights: 0.995^320
    ~ 20% of the random initialisation after a `cpu`-preset teacher run, which
    cost ~20% val minADE (docs/results.md, "EMA warm-up"). With it the early
    updates move the average quickly and the nominal decay takes over later.
    """
    return min(decay, (1.0 + step) / (10.0 + step))


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, decay: float, step: int) -> None:
    """ema <- d ema + (1 - d) model with d = ema_decay_at(decay, step)."""
    d = ema_decay_at(decay, step)
    for e, p in zip(ema.parameters(), model.parameters(), strict=True):
        e.lerp_(p, 1.0 - d)


@dataclass
class RunInfo:
    """What a finished (or resumed-and-finished) run reports."""

    best_dir: Path
    best_epoch: int
    best_val: dict[str, float]
    seconds: float
    seconds_per_epoch: float
    epochs: int


def _save_state(
    out: Path,
    model: TrajectoryModel,
    ema: TrajectoryModel,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    meta: dict[str, Any],
) -> None:
    tensors: dict[str, torch.Tensor] = {}
    for k, v in model.state_dict().items():
        tensors[f"model.{k}"] = v
    for k, v in ema.state_dict().items():
        tensors[f"ema.{k}"] = v
    opt_state = opt.state_dict()
    for pid, st in opt_state["state"].items():
        for name, val in st.items():
            tensors[f"opt.{pid}.{name}"] = val if torch.is_tensor(val) else torch.tensor(val)
    tensors["rng"] = gen.get_state()
    tmp = out / (STATE_DIR + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)  # a save interrupted earlier
    tmp.mkdir(parents=True)
    checkpoint.save_tensors(tmp / "state.safetensors", tensors)
    meta = {**meta, "param_groups": opt_state["param_groups"]}
    (tmp / "state.json").write_text(json.dumps(meta, indent=2) + "\n")
    # Swap in the new state; at every instant either state/ or state.old/ is complete
    # (_state_dir picks the one to resume from).
    final, old = out / STATE_DIR, out / (STATE_DIR + ".old")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def _state_dir(out: Path) -> Path | None:
    """The complete training state to resume from, if any."""
    for name in (STATE_DIR, STATE_DIR + ".old"):
        if (out / name / "state.json").is_file() and (out / name / "state.safetensors").is_file():
            return out / name
    return None


def _load_state(
    out: Path,
    model: TrajectoryModel,
    ema: TrajectoryModel,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
) -> dict[str, Any]:
    where = _state_dir(out)
    assert where is not None
    tensors = checkpoint.load_tensors(where / "state.safetensors")
    meta: dict[str, Any] = json.loads((where / "state.json").read_text())
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    ema.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
    state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    gen.set_state(tensors["rng"])
    return meta


def _freeze(module: nn.Module) -> None:
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)


def pretrain(
    cfg: TrainConfig,
    *,
    role: Role,
    train_set: WindowSet,
    val_set: WindowSet,
    out: Path,
    card: dict[str, Any],
    encoder_from: Path | None = None,
    progress: bool = True,
    stop_after: int | None = None,
) -> RunInfo:
    """Train one model; resumes from ``out/state`` if present. Returns the best run info.

    ``stop_after`` ends the call after that many epochs in total (the schedule
    still spans ``cfg.epochs``), like an interruption; calling again resumes.
    """
    if role == "student" and encoder_from is None:
        raise ValueError(
            "a student needs encoder_from= (the teacher checkpoint whose encoder it shares)"
        )
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model = TrajectoryModel(model_config(cfg))
    if encoder_from is not None:
        teacher, teacher_card = checkpoint.load_checkpoint(encoder_from)
        if teacher.config.encoder != model.config.encoder:
            model = TrajectoryModel(ModelConfig(teacher.config.encoder, model.config.denoiser, DT))
        model.encoder.load_state_dict(teacher.encoder.state_dict())
        card = {**card, "encoder_from": teacher_card.get("weights_sha256")}
    frozen_encoder = encoder_from is not None
    if frozen_encoder:
        _freeze(model.encoder)
    ema = copy.deepcopy(model)
    _freeze(ema)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)

    per_epoch = (
        len(train_set)
        if cfg.windows_per_epoch is None
        else min(cfg.windows_per_epoch, len(train_set))
    )
    batches_per_epoch = max(1, per_epoch // cfg.batch_size)
    total_steps = cfg.epochs * batches_per_epoch
    val_idx = val_subset(val_set, cfg.val_windows, cfg.seed)

    meta: dict[str, Any] = {
        "epoch": 0,
        "step": 0,
        "best_score": None,
        "best_epoch": -1,
        "best_val": None,
        "seconds": 0.0,
    }
    if _state_dir(out) is not None:
        meta = _load_state(out, model, ema, opt, gen)
    log = (out / LOG_FILE).open("a")
    t_run = time.perf_counter() - float(meta["seconds"])
    last_epoch = cfg.epochs if stop_after is None else min(stop_after, cfg.epochs)
    for epoch in range(int(meta["epoch"]), last_epoch):
        model.train()
        if frozen_encoder:
            model.encoder.eval()
        t0 = time.perf_counter()
        order = torch.randperm(len(train_set), generator=gen).numpy()[:per_epoch]
        bar = tqdm(
            range(batches_per_epoch),
            desc=f"{role} epoch {epoch + 1}/{cfg.epochs}",
            disable=not progress,
            leave=False,
        )
        loss_sum = 0.0
        for b in bar:
            step = int(meta["step"])
            lr = cfg.lr * (1.0 - step / total_steps)
            for g in opt.param_groups:
                g["lr"] = lr
            idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            batch = collate(train_set, idx, rotate=True, generator=gen)
            if frozen_encoder:
                with torch.no_grad():
                    f = model.encode(batch)
            else:
                f = model.encode(batch)
            t = losses.discrete_times(len(idx), cfg.steps, gen)
            eps = torch.randn(batch.fut_vel.shape, generator=gen)
            loss = losses.v_loss(model.velocity, batch.fut_vel, f, t, eps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            ema_update(ema, model, cfg.ema_decay, step)
            meta["step"] = step + 1
            loss_sum += loss.item()
            bar.set_postfix(loss=f"{loss.item():.4f}", lr=f"{lr:.2e}")
            if step % 50 == 0:
                log.write(
                    json.dumps(
                        {
                            "event": "step",
                            "epoch": epoch,
                            "step": step,
                            "loss": loss.item(),
                            "grad_norm": float(grad_norm),
                            "lr": lr,
                        }
                    )
                    + "\n"
                )
        train_seconds = time.perf_counter() - t0
        val = evaluate_windows(
            ema,
            val_set,
            val_idx,
            num_samples=cfg.val_samples,
            steps=cfg.val_steps,
            seed=cfg.seed,
            precision=cfg.eval_precision,
        )
        score = val["min_ade"] + val["min_fde"]
        improved = meta["best_score"] is None or score < meta["best_score"]
        if improved:
            meta.update(best_score=score, best_epoch=epoch, best_val=val)
            best_card = {
                **card,
                "role": role,
                "steps": cfg.steps,
                "train_config": cfg.to_dict(),
                "ema_warmup": True,  # cards without this key predate the EMA warm-up
                "epoch": epoch + 1,
                "metrics": {f"val_{k}@{cfg.val_steps}": v for k, v in val.items()}
                | {"val_windows": len(val_idx), "val_samples": cfg.val_samples},
            }
            checkpoint.save_checkpoint(out / BEST_DIR, ema, best_card)
        record = {
            "event": "epoch",
            "epoch": epoch + 1,
            "train_loss": loss_sum / batches_per_epoch,
            "seconds": train_seconds,
            "val_seconds": time.perf_counter() - t0 - train_seconds,
            **{f"val_{k}": v for k, v in val.items()},
            "best": improved,
        }
        log.write(json.dumps(record) + "\n")
        log.flush()
        if progress:
            tqdm.write(json.dumps(record))
        meta["epoch"] = epoch + 1
        meta["seconds"] = time.perf_counter() - t_run
        _save_state(out, model, ema, opt, gen, meta)
    log.close()
    seconds = float(meta["seconds"])
    return RunInfo(
        best_dir=out / BEST_DIR,
        best_epoch=int(meta["best_epoch"]) + 1,
        best_val=meta["best_val"] or {},
        seconds=seconds,
        seconds_per_epoch=seconds / max(cfg.epochs, 1),
        epochs=cfg.epochs,
    )
