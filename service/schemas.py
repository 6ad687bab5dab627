"""Protocol-free request, work and response types of the core."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class PredictRequest:
    """A request as the protocol adapters hand it over (not yet validated).

    ``agents``: (id, history) pairs; a history is a [T, 2] sequence of [x, y]
    (REST) or a flat [x0, y0, x1, y1, ...] sequence (gRPC), metres, oldest first.
    ``None`` (or 0 from gRPC, mapped by the adapter) means "the default".
    """

    agents: Sequence[tuple[Any, Any]]
    model: str | None = None
    steps: int | None = None
    num_samples: int | None = None
    seed: int | None = None
    targets: Sequence[Any] | None = None
    deadline: float | None = None  # time.monotonic() by which compute must start
    dt: float | None = None  # the client's history spacing (s), checked against the model's


@dataclass(frozen=True)
class Piece:
    """Rows ``[row, stop_row)`` of a request over steps ``[start, stop)`` of its K."""

    row: int
    stop_row: int
    start: int
    stop: int


@dataclass
class Work:
    """A validated request, ready to be merged into a sampler call.

    ego: float32 [A, T, 2] target histories (left-padded to the model's
    history length T), ego_mask bool [A, T]; nbr float32 [A, M, T, 2] the
    other agents within the neighbour radius, nbr_mask bool [A, M, T];
    seed: the client's noise seed: the noise [A, N, P, 2] is drawn from it alone,
    in the compute thread; None: from the service's own random stream.
    """

    model: str
    version: str
    steps: int
    num_samples: int
    target_ids: list[str]
    ego: np.ndarray
    ego_mask: np.ndarray
    nbr: np.ndarray
    nbr_mask: np.ndarray
    seed: int | None
    deadline: float | None = None
    enqueued: float = 0.0
    alive: Callable[[], bool] | None = None  # False once the client has gone
    plan: Any = None  # the version's sampler, taken at validation: a reload does not move it
    pieces_state: Any = None  # a large request's noise and state between pieces

    @property
    def cost(self) -> int:
        """agents x samples x steps: what admission and the pieces count."""
        return self.agents * self.num_samples * self.steps

    @property
    def agents(self) -> int:
        return len(self.target_ids)

    @property
    def seeded(self) -> bool:
        return self.seed is not None


@dataclass(frozen=True)
class PredictResult:
    model: str
    version: str
    steps: int
    num_samples: int
    dt: float
    horizon: int
    ids: list[str]
    samples: np.ndarray  # float32 [A, N, P, 2], world metres


@dataclass(frozen=True)
class ModelSummary:
    name: str
    versions: list[str]
    servable: dict[int, str]
    default_steps: int
    dt: float
    history: int
    horizon: int
    parameters: int
    metrics: dict[str, Any] = field(default_factory=dict)
    sampler: str = "torch"  # which sampler serves it: fused (native) or torch
    data_terms: str = ""  # the training data's terms (cddm.data.terms), from the card
