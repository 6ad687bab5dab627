"""Resumable evaluation: what a long ``cddm evaluate`` has done so far, on disk.

The H=256 teacher at 128 steps takes hours over the nuScenes test samples on one
CPU thread, longer than a working session. Per (K, seed), a progress file holds the
per-window errors of the batches done and the sampling generator's state after them,
so a restarted evaluation continues with the same noise and ends with the same
numbers as one that was never stopped.

A file is written whole to a temporary name and renamed over the old one (at every
instant the file on disk is complete). It records what the numbers depend on (the
checkpoint's weights, the windows, N, the batch size, the precision, the device);
progress made under other settings is refused, not mixed in.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file


@dataclass(frozen=True)
class Partial:
    """The batches of one (K, seed) evaluated so far."""

    min_ade: torch.Tensor  # per window done, in order
    min_fde: torch.Tensor
    joint_fde: torch.Tensor
    generator: torch.Tensor  # the sampling generator's state after them
    seconds: float  # sampling time spent on them, summed over restarts

    @property
    def windows(self) -> int:
        return int(self.min_ade.numel())


def fingerprint(
    *,
    weights_sha256: str | None,
    dataset: str,
    scene: str,
    split: str,
    idx: np.ndarray,
    num_samples: int,
    batch_size: int,
    precision: str,
    device: str,
) -> dict[str, Any]:
    """What an evaluation's numbers depend on, besides K and the seed."""
    return {
        "weights_sha256": weights_sha256,
        "dataset": dataset,
        "scene": scene,
        "split": split,
        "windows": len(idx),
        "windows_sha256": hashlib.sha256(np.ascontiguousarray(idx, np.int64).tobytes()).hexdigest(),
        "num_samples": num_samples,
        "batch_size": batch_size,
        "precision": precision,
        "device": torch.device(device).type,
    }


def write_tensors(path: Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    """``tensors`` and the JSON ``meta`` in one safetensors file, written whole to a
    temporary name and renamed over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp), {"meta": json.dumps(meta)})
    os.replace(tmp, path)


def read_tensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """What :func:`write_tensors` wrote."""
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads((f.metadata() or {}).get("meta", "{}"))
        return {name: f.get_tensor(name) for name in f.keys()}, meta  # noqa: SIM118


class Progress:
    """The progress files of one evaluation, in ``directory`` (made on first save)."""

    def __init__(self, directory: Path, settings: dict[str, Any]) -> None:
        self.directory = directory
        self.settings = settings

    def _path(self, k: int, seed: int) -> Path:
        return self.directory / f"k{k}-seed{seed}.safetensors"

    def load(self, k: int, seed: int) -> Partial | None:
        """The saved progress of (``k``, ``seed``), or None; a ValueError names the
        setting that differs if it was made under other settings."""
        path = self._path(k, seed)
        if not path.is_file():
            return None
        tensors, meta = read_tensors(path)
        saved = meta.get("settings", {})
        for key, value in self.settings.items():
            if saved.get(key) != value:
                raise ValueError(
                    f"{path} was made with {key}={saved.get(key)!r}, this evaluation has "
                    f"{value!r}: delete {self.directory} to start over"
                )
        return Partial(
            min_ade=tensors["min_ade"],
            min_fde=tensors["min_fde"],
            joint_fde=tensors["joint_fde"],
            generator=tensors["generator"],
            seconds=float(meta["seconds"]),
        )

    def save(self, k: int, seed: int, part: Partial) -> None:
        meta = {"settings": self.settings, "k": k, "seed": seed, "seconds": part.seconds}
        tensors = {
            "min_ade": part.min_ade,
            "min_fde": part.min_fde,
            "joint_fde": part.joint_fde,
            "generator": part.generator,
        }
        write_tensors(self._path(k, seed), tensors, meta)
