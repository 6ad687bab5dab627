"""Typed training configurations and the named presets.

Presets (sized by measured seconds per epoch, see docs/results.md):

* ``smoke``: seconds, for tests; tiny widths.
* ``cpu``: what fits a 2-core machine: H=256 teacher and H=16 student with
  few epochs over a per-epoch sample of the training windows.
* ``paper``: H=256, 128 steps, MID-scale epochs, for a GPU.
* ``full``: the paper's schedule sized for a CPU (val subset, early stopping).
* ``gpu``: ``full`` in mixed precision for a GPU (``scripts/gpu_full.sh``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from cddm.data.windows import PRED_LEN
from cddm.eval.evaluate import PRECISIONS
from cddm.model.denoiser import DenoiserConfig
from cddm.model.encoder import EncoderConfig
from cddm.model.trajectory import ModelConfig
from cddm.store.card import Role

MIRROR_SEED_OFFSET = 7919  # the mirror generator's seed: TrainConfig.seed + this


@dataclass(frozen=True)
class TrainConfig:
    """One pretraining run. Every field is checked at construction."""

    hidden: int
    epochs: int
    steps: int = 128  # K of the discrete training time grid t = i / K
    batch_size: int = 256
    lr: float = 1e-3  # AdamW, decays linearly to 0 over the run
    weight_decay: float = 0.01
    ema_decay: float = 0.999
    grad_clip: float = 1.0
    seed: int = 0
    windows_per_epoch: int | None = None  # None: every training window once per epoch
    val_windows: int = 256  # fixed seeded subset of full val windows for selection
    val_samples: int = 20
    val_steps: int = 8  # DDIM steps of the selection metric (val minADE+minFDE)
    encoder_history_hidden: int = 128
    encoder_edge_hidden: int = 64
    decoder_dropout: float = 0.1
    encoder_dropout: float = 0.25
    # Sampling precision of the val metric: fp32, bf16, or auto (bf16 where the
    # hardware has it, see cddm.eval.evaluate.resolve_precision).
    eval_precision: str = "fp32"
    # Training precision: fp32, bf16 (autocast around forward and loss; weights,
    # optimiser and EMA stay fp32) or auto (bf16 where the device has it natively).
    precision: str = "fp32"
    # Early stopping: end the run when the val score has not improved for this many
    # epochs (None: run every epoch). The learning-rate schedule still spans ``epochs``.
    patience: int | None = None
    # Score val every this many epochs (and always after the schedule's last epoch);
    # patience is still counted in epochs. A resumed run may change it (logged).
    val_every: int = 1
    # Reflect a random half of the training windows across their frame's x axis
    # (cddm.data.features.collate's ``mirror``), drawn from a generator of their own
    # (seeded seed + MIRROR_SEED_OFFSET), so every other draw is the same without it.
    mirror: bool = False

    def __post_init__(self) -> None:
        positive = (
            "hidden",
            "epochs",
            "steps",
            "batch_size",
            "val_windows",
            "val_samples",
            "val_steps",
            "encoder_history_hidden",
            "encoder_edge_hidden",
            "val_every",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"TrainConfig.lr must be > 0, got {self.lr}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"TrainConfig.ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.grad_clip <= 0:
            raise ValueError(f"TrainConfig.grad_clip must be > 0, got {self.grad_clip}")
        for name in ("precision", "eval_precision"):
            if getattr(self, name) not in PRECISIONS:
                raise ValueError(
                    f"TrainConfig.{name} must be one of {PRECISIONS}, got {getattr(self, name)!r}"
                )
        if not isinstance(self.mirror, bool):
            raise ValueError(f"TrainConfig.mirror must be a bool, got {self.mirror!r}")
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"TrainConfig.patience must be >= 1, got {self.patience}")
        if self.windows_per_epoch is not None and self.windows_per_epoch < 1:
            raise ValueError(
                f"TrainConfig.windows_per_epoch must be >= 1, got {self.windows_per_epoch}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        return cls(**d)

    def override(self, **kwargs: Any) -> TrainConfig:
        return replace(self, **{k: v for k, v in kwargs.items() if v is not None})


@dataclass(frozen=True)
class Preset:
    teacher: TrainConfig
    student: TrainConfig

    def for_role(self, role: Role) -> TrainConfig:
        return self.teacher if role == "teacher" else self.student


_SMOKE = TrainConfig(
    hidden=8,
    epochs=2,
    steps=8,
    batch_size=32,
    windows_per_epoch=128,
    val_windows=16,
    val_samples=4,
    val_steps=2,
    encoder_history_hidden=16,
    encoder_edge_hidden=8,
    ema_decay=0.9,
)

PRESETS: dict[str, Preset] = {
    "smoke": Preset(teacher=_SMOKE, student=replace(_SMOKE, hidden=4)),
    "cpu": Preset(
        teacher=TrainConfig(
            hidden=256,
            epochs=10,
            windows_per_epoch=8192,
            ema_decay=0.995,
            val_windows=128,
            eval_precision="auto",
        ),
        student=TrainConfig(
            hidden=16,
            epochs=10,
            windows_per_epoch=16384,
            ema_decay=0.995,
            val_windows=256,
        ),
    ),
    "paper": Preset(
        teacher=TrainConfig(hidden=256, epochs=90, batch_size=256),
        student=TrainConfig(hidden=16, epochs=90, batch_size=256),
    ),
    # The paper's schedule (90 epochs over every training window, AdamW 1e-3 decaying
    # linearly, EMA) sized for a CPU: the H=256 val metric on 128 windows (256 take
    # ~45 s an epoch here, a third of the epoch), bf16 sampling only where native.
    # Teachers run every epoch of the schedule: under the linear decay a teacher's val
    # can stall at mid learning rate and improve again as it falls (eth's stalled from
    # epoch 38 to 58 at lr 4e-4 and was stopped by a patience of 20; an earlier eth
    # teacher and nuScenes' were best at epoch 90), and the schedule's end is the paper's
    # budget. Students stop early after 20 epochs without a better val score (they are
    # cheap; the EMA, 0.999 over ~150 steps an epoch, averages ~7 epochs, so 20 is about
    # three of its horizons, long enough that a noisy val subset does not stop a run that
    # is still improving).
    # The teacher is scored every second epoch: its val is 15% of an epoch on 128
    # pedestrian windows and 36% on nuScenes' 512, and scores one epoch apart are of
    # nearly the same EMA (eth's and all's teachers, earlier, were scored every epoch).
    # The teacher trains in bf16 autocast where the machine has bf16 natively (AMX or
    # AVX512-BF16: its step ~3x eager fp32 at one thread, scripts/bench_train.py) and in
    # fp32 elsewhere, epoch by epoch as its state moves between machines (the check of
    # bf16 against fp32 on val: KIND=precision scripts/check_impl.sh). The students stay
    # fp32: at H = 16 bf16 is slower, and the native trunk is fp32.
    "full": Preset(
        teacher=TrainConfig(
            hidden=256,
            epochs=90,
            val_windows=128,
            eval_precision="auto",
            precision="auto",
            val_every=2,
        ),
        student=TrainConfig(hidden=16, epochs=90, val_windows=256, patience=20),
    ),
    # `full` on a GPU: mixed precision (bf16 autocast) and a larger val subset (512);
    # the same stopping rules.
    "gpu": Preset(
        teacher=TrainConfig(
            hidden=256,
            epochs=90,
            val_windows=512,
            precision="auto",
            eval_precision="auto",
        ),
        student=TrainConfig(hidden=16, epochs=90, val_windows=512, precision="auto", patience=20),
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None


def model_config(cfg: TrainConfig, model_data: dict[str, Any] | None = None) -> ModelConfig:
    """The model ``cfg`` trains; ``model_data`` the fields the dataset fixes (dt,
    history, horizon, standardisation, neighbour radius: ETH-UCY's when empty)."""
    data = dict(model_data or {})
    horizon = int(data.get("horizon", PRED_LEN))
    return ModelConfig(
        encoder=EncoderConfig(
            history_hidden=cfg.encoder_history_hidden,
            edge_hidden=cfg.encoder_edge_hidden,
            dropout=cfg.encoder_dropout,
        ),
        denoiser=DenoiserConfig(hidden=cfg.hidden, dropout=cfg.decoder_dropout, horizon=horizon),
        **data,
    )
