"""Model lifecycle over the registry, one model at a time: register (LOADING),
load every servable version, warm up one dummy batch per step count
(WARMING), then swap it in (READY); a model that cannot be loaded is FAILED
with the reason and the others are served regardless. A model loaded again
(a reload) keeps serving its previous versions until the new ones are warm."""

from __future__ import annotations

import enum
import logging
import threading
from dataclasses import dataclass
from typing import Any

import torch

from cddm.data.terms import data_terms
from cddm.model.cost import example_batch
from cddm.model.fused import make_plan
from cddm.model.inference import InferencePlan
from cddm.store.card import Card
from cddm.store.registry import Registry, RegistryError
from service.errors import ServiceError, shown
from service.schemas import ModelSummary

log = logging.getLogger("cddm.service")

PREFERRED_DEFAULT_STEPS = 4  # the paper's headline student; else the fewest served


class ModelState(enum.Enum):
    LOADING = "loading"
    WARMING = "warming"
    READY = "ready"
    FAILED = "failed"


@dataclass(frozen=True)
class ModelStatus:
    state: ModelState
    reason: str | None = None  # why it FAILED


@dataclass
class LoadedModel:
    summary: ModelSummary
    by_steps: dict[int, tuple[str, InferencePlan]]  # steps -> (version, frozen sampler)


def _card_metrics(card: Card) -> dict[str, Any]:
    """The validation metrics of a registry card (the only field the service reads
    from a card: the serving contract comes from the model's own config)."""
    return dict(card.metrics or {})


def _warm_up(loaded: LoadedModel) -> None:
    """One dummy batch per step count (first-call allocations and kernel choices)."""
    for steps, (_, plan) in loaded.by_steps.items():
        plan.sample(example_batch(5), steps=steps, noise=torch.randn(1, 20, plan.config.horizon, 2))


class ModelStore:
    """Every model of a registry, loaded once and shared by both front ends.

    ``models`` holds the served models only (swapped in when READY); ``status``
    the lifecycle state of every model the store has tried to load. Both are
    replaced, never mutated, so the event loop can read them while the compute
    thread loads."""

    def __init__(
        self, registry: Registry, *, default_model: str | None = None, sampler: str = "auto"
    ) -> None:
        self.registry = registry
        self.default_model = default_model
        self.sampler = sampler  # auto, fused or torch (cddm.model.fused.make_plan)
        self.models: dict[str, LoadedModel] = {}
        self.status: dict[str, ModelStatus] = {}
        self.refused: dict[str, dict[str, str]] = {}  # model -> version -> why
        # model -> its histories' spacing (s) from its cards, whether or not it loaded: a
        # request without dt is taken at the default model's rate even while that model
        # is down (service.validation)
        self.rates: dict[str, float] = {}
        self.loaded = False  # a load pass (load_all) has finished
        self._lock = threading.Lock()

    # -- lifecycle ---------------------------------------------------------
    def _set(self, name: str, state: ModelState, reason: str | None = None) -> None:
        with self._lock:
            self.status = {**self.status, name: ModelStatus(state, reason)}

    def load_model(self, name: str, *, warmup: bool = True) -> LoadedModel | None:
        """Load and warm up every servable version of ``name``, then serve it.

        The previous versions of ``name`` (if any) keep serving until the new
        ones are READY. Returns None (and serves nothing new) when the registry
        has no student version of ``name``; raises, with the model FAILED,
        when loading or warming up fails.
        """
        self._set(name, ModelState.LOADING)
        self._record_rate(name)
        try:
            loaded = self._load(name)
            if loaded is not None:
                self._set(name, ModelState.WARMING)
                if warmup:
                    _warm_up(loaded)
        except Exception as exc:
            self._set(name, ModelState.FAILED, f"{type(exc).__name__}: {exc}")
            raise
        with self._lock:
            if loaded is not None:
                self.models = {**self.models, name: loaded}
            if name in self.models:  # the new versions, or the old ones if none is servable
                self.status = {**self.status, name: ModelStatus(ModelState.READY)}
            else:  # nothing servable: not a model of this store
                self.status = {k: v for k, v in self.status.items() if k != name}
        if loaded is not None:
            log.info(
                "loaded %s: steps %s, %s sampler",
                name,
                sorted(loaded.by_steps),
                loaded.summary.sampler,
            )
        return loaded

    def load_all(self, *, warmup: bool = True) -> None:
        """Load every model of the registry; a model that fails is logged and
        recorded as FAILED, and the others are loaded regardless."""
        names = self.registry.models()
        if not names:
            log.error(
                "registry %s holds no model (a missing, empty or wrong path?): nothing is served",
                self.registry.root,
            )
        for name in names:  # registered, not ready
            if name not in self.status:
                self._set(name, ModelState.LOADING)
        for name in names:
            try:
                self.load_model(name, warmup=warmup)
            except Exception:
                still = (
                    "still serving its previous versions" if name in self.models else "not served"
                )
                log.exception("model %s failed to load; %s", name, still)
        self.loaded = True

    def reload(self) -> dict[str, str]:
        """Pick up what changed in the registry since the last load (SIGHUP, the admin
        call): a model whose servable versions changed is loaded and warmed up while its
        old versions keep serving, then switched; a model gone from the registry stops
        being served; unchanged models are left alone. Requests already validated finish
        on the version they were validated against (they hold its sampler). Returns what
        happened, by model."""
        changes: dict[str, str] = {}
        names = set(self.registry.models())
        for name in sorted(names):
            try:
                want, _ = self.registry.servable_report(name)
            except Exception as exc:  # a model folder that went away meanwhile
                changes[name] = f"failed: {exc}"
                continue
            have = self.models.get(name)
            if have is not None and have.summary.servable == want and not self.refused.get(name):
                continue
            try:
                self.load_model(name)
                changes[name] = "loaded" if name in self.models else "nothing servable"
            except Exception as exc:
                still = "previous versions still serve" if name in self.models else "not served"
                log.exception("reload of %s failed; %s", name, still)
                changes[name] = f"failed ({still}): {exc}"
        with self._lock:
            gone = set(self.models) - names
            if gone:
                self.models = {k: v for k, v in self.models.items() if k not in gone}
                self.status = {k: v for k, v in self.status.items() if k not in gone}
                self.refused = {k: v for k, v in self.refused.items() if k not in gone}
                self.rates = {k: v for k, v in self.rates.items() if k not in gone}
        for name in sorted(gone):
            log.info("model %s left the registry: no longer served", name)
            changes[name] = "removed"
        return changes

    def _load(self, name: str) -> LoadedModel | None:
        chosen, refused = self.registry.load_servable(name)  # each version checked once
        servable = {k: version for k, (version, _, _) in chosen.items()}
        for version, why in refused.items():
            log.error("refused %s: %s", self.registry.root / name / version, why)
        by_steps: dict[int, tuple[str, InferencePlan]] = {}
        cards = {}
        parameters = 0
        kinds = set()
        for steps, (version, model, card) in chosen.items():  # bad versions refused alone
            model.eval()
            for p in model.parameters():
                p.requires_grad_(False)
            parameters = sum(p.numel() for p in model.parameters())
            plan, kind = make_plan(model, self.sampler)
            by_steps[steps] = (version, plan)
            kinds.add(kind)
            cards[steps] = card
        self.refused = {**self.refused, name: refused}
        if not by_steps:
            if refused:
                raise RegistryError(f"every version of {name} was refused: {refused}")
            log.warning("model %s has no student versions; not served", name)
            return None
        served = sorted(by_steps)
        default = PREFERRED_DEFAULT_STEPS if PREFERRED_DEFAULT_STEPS in by_steps else served[0]
        first = next(iter(by_steps.values()))[1]
        return LoadedModel(
            summary=ModelSummary(
                name=name,
                versions=self.registry.versions(name),
                servable={k: v for k, v in servable.items() if k in by_steps},
                default_steps=default,
                dt=float(first.config.dt),
                history=int(first.config.history),
                horizon=int(first.config.horizon),
                parameters=parameters,
                metrics=_card_metrics(cards[default]),
                sampler="+".join(sorted(kinds)),
                data_terms=data_terms((cards[default].data or {}).get("dataset")),
            ),
            by_steps=by_steps,
        )

    def _record_rate(self, name: str) -> None:
        """Remember ``name``'s dt from its newest card (a registry that cannot be read
        leaves it unknown; loading then reports why)."""
        try:
            card = self.registry.card(name, self.registry.versions(name)[-1])
            dt = float(card.config.dt) if card.config is not None else None
        except Exception:
            return
        if dt is not None:
            with self._lock:
                self.rates = {**self.rates, name: dt}

    def rate(self, name: str | None) -> float | None:
        """``name``'s histories' spacing in seconds: the served model's, else its card's
        (a model that failed to load), else None."""
        if name is None:
            return None
        loaded = self.models.get(name)
        return float(loaded.summary.dt) if loaded is not None else self.rates.get(name)

    # -- state -------------------------------------------------------------
    def state(self, name: str) -> ModelState | None:
        s = self.status.get(name)
        return None if s is None else s.state

    @property
    def ready(self) -> bool:
        """The load pass has finished and the default model (else any model) is served."""
        if not self.loaded:
            return False
        if self.default_model is None:
            return bool(self.models)
        return self.default_model in self.models

    def check_available(self, name: str) -> None:
        """Raise "unavailable" when ``name`` is not served yet because it is
        loading or failed to load; unknown and served models pass (``get`` then
        answers them). Until the first load pass is over nothing is served: the
        loading runs on the one compute thread, so a request for a model that is
        already warm would wait behind the others' loading (503 + Retry-After
        at once is the better answer)."""
        if not self.loaded and name in self.models:
            raise ServiceError("unavailable", "models are still loading", retry_after_s=1.0)
        if name in self.models:
            return
        status = self.status.get(name)
        if status is not None and status.state is ModelState.FAILED:
            raise ServiceError(
                "unavailable", f"model {shown(name)} failed to load: {status.reason}"
            )
        if status is not None or not self.loaded:
            raise ServiceError("unavailable", "models are still loading", retry_after_s=1.0)

    def get(self, name: str) -> LoadedModel:
        try:
            return self.models[name]
        except KeyError:
            raise ServiceError(
                "not_found",
                f"unknown model {shown(name)}; served models: {sorted(self.models)}",
                "model",
            ) from None

    def summaries(self) -> list[ModelSummary]:
        return [m.summary for m in self.models.values()]
