"""The data a training or distillation run reads: train windows (short histories
allowed, at least ``MIN_OBS`` observed steps) and full val windows for selection,
with the description every card records and the data side of the model it trains
(dt, history, horizon, standardisation, neighbour radius). The test split is never
read here.

Datasets: ``eth_ucy`` (pedestrians, a leave-one-out scene or ``all``) and
``nuscenes`` (vehicles, the prediction split; scene ``train`` for the benchmark,
``trainval`` for the serving model).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from cddm.data import nuscenes
from cddm.data.ethucy import DataError
from cddm.data.windows import MIN_OBS, WindowSet, load_windows

DATASETS: Final = ("eth_ucy", "nuscenes")

NUSCENES_SCENES: Final = ("train", "trainval")
"""nuScenes "scenes" of a run: ``train`` trains on train (the benchmark's models), and
``trainval`` on train + val (the served ``vehicle`` model: val then no longer selects
fairly, which only the benchmark needs)."""


@dataclass(frozen=True)
class TrainingData:
    train: WindowSet
    val: WindowSet
    info: dict[str, Any]  # the card's ``data`` entry
    # ModelConfig fields the data fixes (empty: ETH-UCY's defaults)
    model_data: dict[str, Any] = field(default_factory=dict)


def load_training_data(root: Path, scene: str, dataset: str = "eth_ucy") -> TrainingData:
    """Train and val windows of ``dataset`` under ``root``: an ETH-UCY leave-one-out
    scene (or ``all``), or a nuScenes scene of :data:`NUSCENES_SCENES`."""
    if dataset == "eth_ucy":
        train = load_windows(root, scene, "train", full_only=False)
        val = load_windows(root, scene, "val", full_only=True)
        return TrainingData(train, val, _info(dataset, scene, "train", train, val))
    if dataset != "nuscenes":
        raise DataError(f"unknown dataset {dataset!r}; choose one of {DATASETS}")
    if scene not in NUSCENES_SCENES:
        raise DataError(f"nuScenes scene must be one of {NUSCENES_SCENES}, got {scene!r}")
    scenes = nuscenes.load_split(root, "train")
    val_scenes = nuscenes.load_split(root, "val")
    if scene == "trainval":
        scenes = scenes + val_scenes
    # every vehicle with a complete future is a training window (the benchmark's egos
    # are the official samples: val selects on exactly those)
    train = nuscenes.build_scene_windows(
        scenes, samples_only=False, full_only=False, min_obs=MIN_OBS
    )
    val = nuscenes.build_scene_windows(val_scenes, samples_only=True)
    std = nuscenes.standardisation_from(train)
    model_data = {
        "dt": nuscenes.DT,
        "history": nuscenes.OBS_LEN,
        "horizon": nuscenes.PRED_LEN,
        "standardisation": std,
        "neighbour_radius": nuscenes.NEIGHBOUR_RADIUS,
        "frame": nuscenes.FRAME,
        "cv_residual": nuscenes.CV_RESIDUAL,
    }
    split = "train+val" if scene == "trainval" else "train"
    info = _info(dataset, scene, split, train, val)
    info["standardisation"] = std.to_dict()  # measured on these train windows
    return TrainingData(train, val, info, model_data)


def _info(dataset: str, scene: str, split: str, train: WindowSet, val: WindowSet) -> dict[str, Any]:
    return {
        "dataset": dataset,
        "scene": scene,
        "train_split": split,
        "selection_split": "val",
        "train_windows": len(train),
        "val_windows": len(val),
    }
