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

from cddm.model.cost import count_flops
from cddm.model.trajectory import TrajectoryModel
from cddm.store import checkpoint
from cddm.store.card import Card
from cddm.store.durable import fsync_dir as _fsync_dir
from cddm.store.durable import fsync_file as _fsync_file

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
TMP_PREFIX = ".tmp-"


class RegistryError(RuntimeError):
    """Unknown model or version, bad name, or a version that fails verification."""


def _check_name(kind: str, name: str) -> None:
    if not _NAME.match(name):
        raise RegistryError(
            f"invalid {kind} name {name!r}: use letters, digits, '.', '_' or '-' (max 128)"
        )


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
            standardisation=model.config.standardisation.to_dict(),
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
        """Load a version; refuses one that fails any check of :meth:`check`."""
        path = self._path(model_name, version)
        problems, loaded = self._check(model_name, version)
        if problems or loaded is None:
            raise RegistryError(f"{path}: {'; '.join(problems)}")
        return loaded

    def check(self, model_name: str, version: str) -> list[str]:
        """What is wrong with one version, for serving: [] when nothing is.

        Its folder and files are regular files inside the root (no symlink out of it);
        the manifest's hashes match the card and the weights (so an edited ``steps`` or
        ``dt`` is caught); the card has its serving fields; the weights load into the
        card's model configuration (shapes and names); the card's dt / history /
        horizon are the configuration's."""
        return self._check(model_name, version)[0]

    def _check(
        self, model_name: str, version: str
    ) -> tuple[list[str], tuple[TrajectoryModel, Card] | None]:
        path = self._path(model_name, version)
        root = self.root.resolve()
        files = [path, *(path / n for n in (checkpoint.CARD, checkpoint.WEIGHTS))]
        for f in files:
            if f.is_symlink():
                return [f"unsafe: {f.name} is a symbolic link (versions hold regular files)"], None
            if not f.resolve().is_relative_to(root):
                return [f"unsafe: {f.name} lies outside the registry root"], None
        for f in files[1:]:
            if not f.is_file():
                return [f"incomplete: {f.name} is missing"], None
        try:
            manifest = checkpoint.read_manifest(path)
        except checkpoint.CheckpointError as exc:
            return [f"unsealed: {str(exc).split(': ', 1)[-1]}"], None
        for name, want in manifest.items():
            got = checkpoint.sha256_file(path / name)
            if got != want:
                why = f"{name} changed since it was published: sha256 {got[:12]}... != manifest"
                return [f"corrupt: {why} {want[:12]}..."], None
        try:
            card = checkpoint.read_card(path)
        except checkpoint.CheckpointError as exc:
            return [f"invalid: {str(exc).split(': ', 1)[-1]}"], None
        problems = []
        if not isinstance(card.steps, int) or isinstance(card.steps, bool) or card.steps < 1:
            problems.append(f"invalid: card steps {card.steps!r} is not a step count >= 1")
        if card.config is None:
            return [*problems, "invalid: card has no model config"], None
        try:
            loaded = checkpoint.load_checkpoint(path, verify=True)
        except (checkpoint.CheckpointError, RuntimeError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0][:300]
            why = f"invalid: the weights do not fit the card's model config: {first}"
            return [*problems, why], None
        cfg = card.config
        wanted: dict[str, object] = {"dt": cfg.dt, "history": cfg.history, "horizon": cfg.horizon}
        for field_name, expected in wanted.items():
            actual = getattr(card, field_name, None)
            if actual is not None and actual != expected:
                problems.append(
                    f"invalid: card {field_name} {actual!r} is not the model config's {expected!r}"
                )
        return problems, None if problems else loaded

    def seal(self, model_name: str, version: str) -> bool:
        """Write the manifest of a version published before manifests existed; False
        where it has one. Refuses a version whose weights do not match its card's
        sha256 or do not load into its configuration: only what verified is sealed."""
        path = self._path(model_name, version)
        if (path / checkpoint.MANIFEST).exists():
            return False
        try:
            checkpoint.load_checkpoint(path, verify=True)
        except (checkpoint.CheckpointError, RuntimeError, ValueError) as exc:
            raise RegistryError(f"{model_name}/{version}: not sealed: {exc}") from exc
        checkpoint.write_manifest(path)
        return True

    def servable_report(
        self, model_name: str, *, check: bool = False
    ) -> tuple[dict[int, str], dict[str, str]]:
        """:meth:`servable`, and the versions left out with the reason: a card that
        cannot be read, a step count that is none, and with ``check`` every version
        failing :meth:`check` (then the newest *healthy* version serves each step
        count, and every broken one is named, served or not)."""
        chosen, refused = self._select(model_name, check=check)
        return {k: v for k, (v, _) in chosen.items()}, refused

    def load_servable(
        self, model_name: str
    ) -> tuple[dict[int, tuple[str, TrajectoryModel, Card]], dict[str, str]]:
        """``servable_report(check=True)`` with the chosen versions loaded by the check
        itself (each version is read and hashed once): steps -> (version, model, card)."""
        chosen, refused = self._select(model_name, check=True)
        return {k: (v, *loaded) for k, (v, loaded) in chosen.items() if loaded}, refused

    def _select(
        self, model_name: str, *, check: bool
    ) -> tuple[dict[int, tuple[str, tuple[TrajectoryModel, Card] | None]], dict[str, str]]:
        refused: dict[str, str] = {}
        best: dict[int, tuple[tuple[str, str], tuple[TrajectoryModel, Card] | None]] = {}
        for v in self.versions(model_name):
            loaded = None
            if check:
                problems, loaded = self._check(model_name, v)
                if problems:
                    refused[v] = "; ".join(problems)
                    continue
            try:
                card = self.card(model_name, v)
            except RegistryError as exc:
                refused[v] = str(exc)
                continue
            if card.role != "student":
                continue
            steps = card.steps
            if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
                refused[v] = f"card steps {steps!r} is not a step count >= 1"
                continue
            key = (card.created or "", v)
            if steps not in best or key > best[steps][0]:
                best[steps] = (key, loaded)  # the older one (and its weights) let go
        return {k: (best[k][0][1], best[k][1]) for k in sorted(best, reverse=True)}, refused

    def servable(self, model_name: str) -> dict[int, str]:
        """Step count -> the student version that serves it (the newest, if several)."""
        return self.servable_report(model_name)[0]

    def verify(self) -> list[Problem]:
        """Everything serving depends on: every version's :meth:`check`, leftover
        temporary directories, model folders that are links, and per model the
        students' step counts unique and their dt / history / horizon one contract."""
        problems: list[Problem] = []
        root = self.root.resolve()
        for m in self.models():
            if (self.root / m).is_symlink() or not (self.root / m).resolve().is_relative_to(root):
                problems.append(Problem(m, "-", "model folder is a link out of the root"))
                continue
            for tmp in sorted((self.root / m).glob(f"{TMP_PREFIX}*")):
                problems.append(
                    Problem(
                        m,
                        tmp.name,
                        "leftover temporary directory (an interrupted publish); safe to delete",
                    )
                )
            steps: dict[int, list[str]] = {}
            contract: dict[tuple[object, ...], list[str]] = {}
            for v in self.versions(m):
                found = self.check(m, v)
                problems += [Problem(m, v, why) for why in found]
                if found:
                    continue
                card = self.card(m, v)
                if card.role == "student":
                    steps.setdefault(card.steps, []).append(v)
                    contract.setdefault((card.dt, card.history, card.horizon), []).append(v)
            for k, vs in sorted(steps.items()):
                if len(vs) > 1:
                    problems.append(
                        Problem(m, ",".join(vs), f"{len(vs)} student versions serve {k} steps")
                    )
            if len(contract) > 1:
                shown = "; ".join(f"dt/history/horizon {c} in {vs}" for c, vs in contract.items())
                problems.append(Problem(m, "-", f"students disagree on the contract: {shown}"))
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
