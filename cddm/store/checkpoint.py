"""Self-describing checkpoints: ``weights.safetensors`` + ``card.json``.

No pickle anywhere. The card carries the model config, so a checkpoint
rebuilds its own model; the sha256 of the weights file is checked on load.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from cddm import __version__
from cddm.model.trajectory import TrajectoryModel
from cddm.store.card import Card, CardError
from cddm.store.durable import write_text_atomic

WEIGHTS = "weights.safetensors"
CARD = "card.json"
MANIFEST = "manifest.json"  # sha256 of the card and the weights: nothing served is unhashed


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete or corrupt."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(directory: Path, model: TrajectoryModel, card: Card) -> Card:
    """Write weights + card into ``directory`` (created). Returns the completed card
    (model config, hidden size, parameter counts, package version, weights sha256)."""
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(state, str(directory / WEIGHTS))
    full = card.with_(
        config=model.config,
        hidden=model.config.denoiser.hidden,
        parameters={
            "encoder": sum(p.numel() for p in model.encoder.parameters()),
            "denoiser": sum(p.numel() for p in model.denoiser.parameters()),
        },
        package_version=__version__,
        weights_sha256=sha256_file(directory / WEIGHTS),
    )
    write_text_atomic(directory / CARD, full.to_json())
    write_manifest(directory)
    return full


def write_manifest(directory: Path) -> dict[str, str]:
    """Hash the card and the weights of ``directory`` into its manifest."""
    files = {name: sha256_file(directory / name) for name in (CARD, WEIGHTS)}
    write_text_atomic(directory / MANIFEST, json.dumps({"sha256": files}, indent=2, sort_keys=True))
    return files


def read_manifest(directory: Path) -> dict[str, str]:
    """The manifest's hashes by file name; CheckpointError where it is missing or unreadable."""
    path = directory / MANIFEST
    if not path.is_file():
        raise CheckpointError(f"{path}: no manifest (card and weights are not covered by a hash)")
    try:
        files = json.loads(path.read_text())["sha256"]
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: unreadable manifest ({exc})") from exc
    if not isinstance(files, dict) or set(files) != {CARD, WEIGHTS}:
        raise CheckpointError(f"{path}: the manifest must hash {CARD} and {WEIGHTS}")
    return {str(k): str(v) for k, v in files.items()}


def read_card(directory: Path) -> Card:
    path = directory / CARD
    if not path.is_file():
        raise CheckpointError(f"{path}: no card.json")
    try:
        return Card.from_json(path.read_text())
    except CardError as exc:
        raise CheckpointError(f"{path}: {exc}") from exc


def load_checkpoint(directory: Path, *, verify: bool = True) -> tuple[TrajectoryModel, Card]:
    """Rebuild the model from its card and load its weights (eval mode)."""
    card = read_card(directory)
    weights = directory / WEIGHTS
    if not weights.is_file():
        raise CheckpointError(f"{weights}: missing")
    if verify:
        digest = sha256_file(weights)
        if digest != card.weights_sha256:
            raise CheckpointError(
                f"{weights}: sha256 {digest} does not match the card's {card.weights_sha256}"
            )
    if card.config is None:
        raise CheckpointError(f"{directory / CARD}: no model config")
    model = TrajectoryModel(card.config)
    model.load_state_dict(load_file(str(weights)))
    model.eval()
    return model, card


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(path))


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))
