"""Model lifecycle over the registry: load every servable version, warm up
one dummy batch per step count, then mark ready."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from cddm.eval.cost import example_batch
from cddm.model.inference import InferencePlan
from cddm.store.registry import Registry
from service.errors import ServiceError
from service.schemas import ModelSummary

log = logging.getLogger("cddm.service")

PREFERRED_DEFAULT_STEPS = 4  # the paper's headline student; else the fewest served


@dataclass
class LoadedModel:
    summary: ModelSummary
    by_steps: dict[int, tuple[str, InferencePlan]]  # steps -> (version, frozen sampler)


class ModelStore:
    """Every model of a registry, loaded once and shared by both front ends."""

    def __init__(self, registry: Registry) -> None:
        self.registry = registry
        self.models: dict[str, LoadedModel] = {}
        self.ready = False

    def load_all(self, *, warmup: bool = True) -> None:
        models: dict[str, LoadedModel] = {}
        for name in self.registry.models():
            servable = self.registry.servable(name)
            if not servable:
                log.warning("model %s has no student versions; not served", name)
                continue
            by_steps: dict[int, tuple[str, InferencePlan]] = {}
            cards = {}
            parameters = 0
            for steps, version in servable.items():
                model, card = self.registry.load(name, version)
                model.eval()
                for p in model.parameters():
                    p.requires_grad_(False)
                parameters = sum(p.numel() for p in model.parameters())
                by_steps[steps] = (version, InferencePlan(model))
                cards[steps] = card
            default = (
                PREFERRED_DEFAULT_STEPS if PREFERRED_DEFAULT_STEPS in servable else min(servable)
            )
            card = cards[default]
            first = next(iter(by_steps.values()))[1]
            models[name] = LoadedModel(
                summary=ModelSummary(
                    name=name,
                    versions=self.registry.versions(name),
                    servable=servable,
                    default_steps=default,
                    dt=float(first.config.dt),
                    history=int(first.config.history),
                    horizon=int(first.config.horizon),
                    parameters=parameters,
                    metrics=dict(card.get("metrics", {})),
                ),
                by_steps=by_steps,
            )
            if warmup:
                for steps, (_, plan) in by_steps.items():
                    plan.sample(
                        example_batch(5),
                        steps=steps,
                        noise=torch.randn(1, 20, plan.config.horizon, 2),
                    )
            log.info("loaded %s: steps %s", name, sorted(by_steps))
        self.models = models
        self.ready = True

    def get(self, name: str) -> LoadedModel:
        try:
            return self.models[name]
        except KeyError:
            raise ServiceError(
                "not_found",
                f"unknown model {name!r}; served models: {sorted(self.models)}",
                "model",
            ) from None

    def summaries(self) -> list[ModelSummary]:
        return [m.summary for m in self.models.values()]
