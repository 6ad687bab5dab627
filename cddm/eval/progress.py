"""Resumable evaluation: what a long ``cddm evaluate`` has done so far, on disk.

The H=256 teacher at 128 steps takes hours over the nuScenes test samples on one
CPU thread, longer than a working session. Per (K, seed), a progress file holds the
per-window errors of the batches done and the sampling generator's state after them,
so a restarted evaluation continues with the same noise and ends with the same
numbers as one that was never stopped.

A file is written whole to a temporary name of its writer, fsynced and renamed over the
old one (:mod:`cddm.store.durable`: at every instant the file on disk is complete). It
records what the numbers depend on (the checkpoint's weights and card, which windows and
their data, N, the batch size, the precision as resolved on the device, the device);
progress made under other settings is refused, not mixed in, and every file of an
evaluation is checked before its first batch, not hours later when its (K, seed) comes
up. A damaged file is refused naming it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from cddm.store.durable import replace_synced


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
    card_sha256: str | None = None,
    data_sha256: str | None = None,
) -> dict[str, Any]:
    """What an evaluation's numbers depend on, besides K and the seed. ``precision`` is
    the resolved one (``auto`` may be bf16 on one machine and fp32 on another);
    ``card_sha256``: :func:`card_digest`; ``data_sha256``: :func:`windows_digest`."""
    return {
        "weights_sha256": weights_sha256,
        "card_sha256": card_sha256,
        "data_sha256": data_sha256,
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


def card_digest(card: dict[str, Any]) -> str:
    """SHA-256 of what in a card shapes a model's answers besides its weights: the model
    configuration and the data settings (scales, frame, target; a registry's own fields
    such as its seal do not count)."""
    keep = {k: card.get(k) for k in ("config", "data", "hidden")}
    return hashlib.sha256(json.dumps(keep, sort_keys=True, default=str).encode()).hexdigest()


def windows_digest(arrays: list[np.ndarray]) -> str:
    """SHA-256 of the window data an evaluation reads (a changed data root or reader
    changes it though the window indices stay the same)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_tensors(path: Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    """``tensors`` and the JSON ``meta`` in one safetensors file, written whole to a
    temporary name of this writer, fsynced and renamed over ``path``."""
    data = {k: v.contiguous() for k, v in tensors.items()}
    replace_synced(lambda tmp: save_file(data, str(tmp), {"meta": json.dumps(meta)}), path)


def read_tensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """What :func:`write_tensors` wrote; a ValueError naming ``path`` if it is damaged."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = json.loads((f.metadata() or {}).get("meta", "{}"))
            return {name: f.get_tensor(name) for name in f.keys()}, meta  # noqa: SIM118
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{path} is damaged ({exc}): delete it to redo its batches") from exc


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
        missing = {"min_ade", "min_fde", "joint_fde", "generator"} - set(tensors)
        if missing or "seconds" not in meta:
            raise ValueError(f"{path} is damaged (no {sorted(missing) or 'seconds'})")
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

    def check(self, steps: list[int], seeds: list[int]) -> None:
        """Load every progress file of this evaluation now: a file made under other
        settings, or damaged, is refused before the first batch (not hours in). A file
        of a (K, seed) this evaluation does not run is refused too: it would be lost."""
        for k in steps:
            for seed in seeds:
                self.load(k, seed)
        if self.directory.is_dir():
            wanted = {self._path(k, s).name for k in steps for s in seeds}
            for f in sorted(self.directory.glob("k*-seed*.safetensors")):
                if f.name not in wanted:
                    raise ValueError(
                        f"{f} is progress of another step count or seed than this "
                        f"evaluation's (K {steps}, seeds {seeds}): run those, or delete it"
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
