"""The model card: what a checkpoint is, where it came from and how it scored.

One frozen, typed record per checkpoint, written as ``card.json`` beside the
weights. Its JSON keys are the ones every card has carried (``lambda`` for
:attr:`Card.lam`); keys this version does not know are kept in
:attr:`Card.extra` and written back unchanged. The one thing a round trip
drops is a key whose value is null (``"lambda": null`` reads as "unset" and is
not written back). Frozen means the fields are not reassigned; the dicts it
holds are shared by the copies :meth:`Card.with_` makes, so treat them as
read-only. Fields are filled in three stages:

* by training (:mod:`cddm.training`): role, steps, method, data, provenance
  and the validation metrics;
* by :func:`cddm.store.checkpoint.save_checkpoint`: the model config, hidden
  size, parameter counts, package version and the weights' sha256;
* by :meth:`cddm.store.registry.Registry.publish`: the registry model name,
  version, the serving contract (dt, history, horizon, standardisation),
  FLOPs and the creation time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from typing import Any, Final, Literal

from cddm.model.trajectory import ModelConfig

Role = Literal["teacher", "student"]
ROLES: Final = ("teacher", "student")


class CardError(ValueError):
    """A card that is not valid JSON or lacks a field every card must have."""


def version_name(round_: int, role: str, steps: int) -> str:
    """The registry version of a distillation round's checkpoint: ``r{round:02d}-{role}-k{steps}``.

    Round 0 is the pretrained small model at the teacher's step count.
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if round_ < 0 or steps < 1:
        raise ValueError(f"round must be >= 0 and steps >= 1, got {round_} and {steps}")
    return f"r{round_:02d}-{role}-k{steps}"


# JSON key of a field where it differs from the attribute name.
_JSON_KEY: Final = {"lam": "lambda"}


@dataclass(frozen=True)
class Card:
    """A checkpoint's card (see the module docstring for who fills which field).

    ``steps`` is the number of sampling steps the weights were trained (or
    distilled) for: the registry serves a version at exactly this K.
    """

    role: Role
    steps: int
    method: str  # "pretrain", "cpd" or "pd"
    data: dict[str, Any] = field(default_factory=dict)
    preset: str | None = None
    # distillation
    round: int | None = None
    parent: str | None = None  # sha256 of the weights this round started from
    lam: float | None = None
    target: str | None = None
    ablation: str | None = None
    distill_config: dict[str, Any] | None = None
    student_parent: str | None = None
    teacher_source: str | None = None
    # pretraining
    train_config: dict[str, Any] | None = None
    epoch: int | None = None
    encoder_from: str | None = None
    ema_warmup: bool | None = None
    # what training and the val metric actually ran in ("auto" resolved on the device),
    # and the compile mode
    precision: dict[str, Any] | None = None  # names; "epochs": {precision: epochs trained}
    metrics: dict[str, float] | None = None
    # save_checkpoint
    config: ModelConfig | None = None
    hidden: int | None = None
    parameters: dict[str, int] | None = None
    package_version: str | None = None
    weights_sha256: str | None = None
    # Registry.publish
    model: str | None = None
    version: str | None = None
    dt: float | None = None
    history: int | None = None
    horizon: int | None = None
    standardisation: dict[str, float] | None = None
    flops: dict[str, int] | None = None
    created: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise CardError(f"card.role must be one of {ROLES}, got {self.role!r}")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise CardError(f"card.steps must be an integer >= 1, got {self.steps!r}")
        if not isinstance(self.method, str) or not self.method:
            raise CardError(f"card.method must be a non-empty string, got {self.method!r}")

    def version_name(self) -> str:
        """This checkpoint's registry version name (needs ``round``)."""
        if self.round is None:
            raise CardError("card has no round: only distillation rounds have version names")
        return version_name(self.round, self.role, self.steps)

    def with_(self, **changes: Any) -> Card:
        """A copy with ``changes`` applied (the card is frozen)."""
        return replace(self, **changes)

    # -- JSON --------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The card as JSON-ready data; unset (None) fields are left out."""
        out: dict[str, Any] = dict(self.extra)
        for f in fields(self):
            if f.name == "extra":
                continue
            value = getattr(self, f.name)
            if value is None:
                continue
            if isinstance(value, ModelConfig):
                value = value.to_dict()
            out[_JSON_KEY.get(f.name, f.name)] = value
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Card:
        """Read a card; unknown keys go to ``extra``. Raises CardError naming a bad field."""
        if not isinstance(d, dict):
            raise CardError(f"a card is a JSON object, got {type(d).__name__}")
        keys = {_JSON_KEY.get(f.name, f.name): f.name for f in fields(cls) if f.name != "extra"}
        missing = [k for k in ("role", "steps", "method") if k not in d]
        if missing:
            raise CardError(f"card lacks {', '.join(missing)}")
        kwargs: dict[str, Any] = {}
        extra: dict[str, Any] = {}
        for key, value in d.items():
            if key in keys:
                kwargs[keys[key]] = value
            else:
                extra[key] = value
        if "config" in kwargs:
            try:
                kwargs["config"] = ModelConfig.from_dict(kwargs["config"])
            except (KeyError, TypeError, ValueError) as exc:
                raise CardError(f"card.config is not a model configuration ({exc})") from exc
        return cls(**kwargs, extra=extra)

    @classmethod
    def from_json(cls, text: str) -> Card:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CardError(f"invalid JSON ({exc})") from exc
        return cls.from_dict(data)
