"""The data a training or distillation run reads: train windows (short histories
allowed, at least ``MIN_OBS`` observed steps) and full val windows for selection,
with the description every card records. The test split is never read here."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cddm.data.windows import WindowSet, load_windows


@dataclass(frozen=True)
class TrainingData:
    train: WindowSet
    val: WindowSet
    info: dict[str, Any]  # the card's ``data`` entry


def load_training_data(root: Path, scene: str) -> TrainingData:
    """Train and val windows of a leave-one-out scene (or ``all``) under ETH-UCY ``root``."""
    train = load_windows(root, scene, "train", full_only=False)
    val = load_windows(root, scene, "val", full_only=True)
    info = {
        "dataset": "eth_ucy",
        "scene": scene,
        "train_split": "train",
        "selection_split": "val",
        "train_windows": len(train),
        "val_windows": len(val),
    }
    return TrainingData(train, val, info)
