"""Model registry: every distillation round's checkpoints, by model and version.

Layout (a local directory; ``file://`` URIs are accepted, other schemes are
refused with a clear error until an object-store backend is added behind the
same methods)::

    {root}/{model}/{version}/weights.safetensors
    {root}/{model}/{version}/card.json

A version is one checkpoint of one round. Publishing is atomic: the files are
written and fsynced in a hidden temporary directory next to the target, which
is then renamed into place, so a crash leaves no half-written version (only a
``.tmp-*`` directory that listing ignores and ``verify`` reports).
"""

from __future__ import annotations

import datetime as _dt
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

from cddm.data import features
from cddm.model.cost import count_flops
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
TMP_PREFIX = ".tmp-"


class RegistryError(RuntimeError):
    """Unknown model or version, bad name, or a version that fails verification."""


def standardisation() -> dict[str, float]:
    """The input/output scaling constants a model expects (recorded in every card)."""
    return {
        "pos_scale_m": features.POS_SCALE,
        "vel_scale_m_s": features.VEL_SCALE,
        "acc_scale_m_s2": features.ACC_SCALE,
        "heading_eps_m_s": features.HEADING_EPS,
        "future_vel_scale_m_s": features.FUT_VEL_SCALE,
    }


def _check_name(kind: str, name: str) -> None:
    if not _NAME.match(name):
        raise RegistryError(
            f"invalid {kind} name {name!r}: use letters, digits, '.', '_' or '-' (max 128)"
        )


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with path.open("rb+") as fh:
        os.fsync(fh.fileno())


@dataclass(frozen=True)
class Problem:
    model: str
    version: str
    message: str


class Registry:
    """A registry rooted at a local directory."""

    def __init__(self, root: str | Path) -> None:
        text = str(root)
        if "://" in text:
            scheme = text.split("://", 1)[0]
            if scheme != "file":
                raise RegistryError(
                    f"registry URI scheme {scheme!r} is not supported yet (only local paths "
                    "and file://)"
                )
            text = text.split("://", 1)[1]
        self.root = Path(text)

    # -- writing -----------------------------------------------------------
    def publish(self, model_name: str, version: str, model: TrajectoryModel, card: Card) -> Path:
        """Atomically add ``version`` of ``model_name``; refuses to overwrite one.

        The card gains the registry name and version, the serving contract
        (dt, history, horizon, standardisation), FLOPs and the creation time."""
        _check_name("model", model_name)
        _check_name("version", version)
        parent = self.root / model_name
        final = parent / version
        if final.exists():
            raise RegistryError(f"{model_name}/{version} already exists in {self.root}")
        parent.mkdir(parents=True, exist_ok=True)
        tmp = parent / f"{TMP_PREFIX}{version}-{uuid.uuid4().hex[:8]}"
        full = card.with_(
            model=model_name,
            version=version,
            dt=model.config.dt,
            history=model.config.history,
            horizon=model.config.horizon,
            standardisation=standardisation(),
            flops=count_flops(model),
            created=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        )
        try:
            checkpoint.save_checkpoint(tmp, model, full)
            _fsync_file(tmp / checkpoint.WEIGHTS)
            _fsync_dir(tmp)
            os.rename(tmp, final)
            _fsync_dir(parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return final

    # -- reading -----------------------------------------------------------
    def models(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(
            p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".")
        )

    def versions(self, model_name: str) -> list[str]:
        d = self.root / model_name
        if not d.is_dir():
            raise RegistryError(
                f"unknown model {model_name!r} in {self.root}; known: {self.models()}"
            )
        return sorted(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))

    def card(self, model_name: str, version: str) -> Card:
        path = self._path(model_name, version)
        try:
            return checkpoint.read_card(path)
        except checkpoint.CheckpointError as exc:
            raise RegistryError(str(exc)) from exc

    def load(self, model_name: str, version: str) -> tuple[TrajectoryModel, Card]:
        """Load a version; refuses one whose weights do not match the card's sha256."""
        try:
            return checkpoint.load_checkpoint(self._path(model_name, version), verify=True)
        except checkpoint.CheckpointError as exc:
            raise RegistryError(f"{model_name}/{version}: {exc}") from exc

    def servable(self, model_name: str) -> dict[int, str]:
        """Step count -> the student version that serves it (the newest, if several)."""
        best: dict[int, tuple[str, str]] = {}
        for v in self.versions(model_name):
            try:
                card = self.card(model_name, v)
            except RegistryError:
                continue
            if card.role != "student":
                continue
            steps = card.steps
            key = (card.created or "", v)
            if steps not in best or key > best[steps]:
                best[steps] = key
        return {k: best[k][1] for k in sorted(best, reverse=True)}

    def verify(self) -> list[Problem]:
        """Recompute every hash; list corrupt, incomplete and leftover temporary versions."""
        problems: list[Problem] = []
        for m in self.models():
            for tmp in sorted((self.root / m).glob(f"{TMP_PREFIX}*")):
                problems.append(
                    Problem(
                        m,
                        tmp.name,
                        "leftover temporary directory (an interrupted publish); safe to delete",
                    )
                )
            for v in self.versions(m):
                path = self.root / m / v
                try:
                    card = checkpoint.read_card(path)
                except checkpoint.CheckpointError as exc:
                    problems.append(Problem(m, v, f"incomplete: {exc}"))
                    continue
                weights = path / checkpoint.WEIGHTS
                if not weights.is_file():
                    problems.append(Problem(m, v, "incomplete: weights.safetensors missing"))
                    continue
                digest = checkpoint.sha256_file(weights)
                if digest != card.weights_sha256:
                    problems.append(
                        Problem(
                            m,
                            v,
                            f"corrupt: sha256 {digest[:12]}... != card "
                            f"{str(card.weights_sha256)[:12]}...",
                        )
                    )
        return problems

    def export(self, model_name: str, version: str, dest: str | Path) -> Path:
        """Copy one verified version, byte for byte, into the registry at ``dest``."""
        self.load(model_name, version)  # refuses a corrupt version
        target = Registry(dest)
        final = target.root / model_name / version
        if final.exists():
            raise RegistryError(f"{model_name}/{version} already exists in {target.root}")
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f"{TMP_PREFIX}{version}-{uuid.uuid4().hex[:8]}"
        try:
            shutil.copytree(self._path(model_name, version), tmp)
            for f in tmp.iterdir():
                _fsync_file(f)
            _fsync_dir(tmp)
            os.rename(tmp, final)
            _fsync_dir(final.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return final

    def _path(self, model_name: str, version: str) -> Path:
        _check_name("model", model_name)
        _check_name("version", version)
        path = self.root / model_name / version
        if not path.is_dir():
            if not (self.root / model_name).is_dir():
                raise RegistryError(
                    f"unknown model {model_name!r} in {self.root}; known: {self.models()}"
                )
            raise RegistryError(
                f"unknown version {version!r} of {model_name!r}; known: {self.versions(model_name)}"
            )
        return path
