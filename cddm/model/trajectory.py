"""The full predictor: context encoder + v-prediction denoiser + DDIM sampler
+ single-integrator dynamics back to world positions."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor, nn

from cddm.data.ethucy import DT
from cddm.data.features import FRAMES, PEDESTRIAN, Batch, Standardisation, integrate_velocity
from cddm.data.neighbours import NEIGHBOUR_RADIUS
from cddm.data.windows import OBS_LEN, PRED_LEN
from cddm.diffusion import sampler
from cddm.model.denoiser import Denoiser, DenoiserConfig
from cddm.model.encoder import ContextEncoder, EncoderConfig


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a model from its card."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    dt: float = DT
    history: int = OBS_LEN
    horizon: int = PRED_LEN
    sampler: str = "standard"  # DDIM convention the weights were trained for
    # the serving contract's data side (pedestrians' unless the dataset says otherwise)
    standardisation: Standardisation = PEDESTRIAN
    neighbour_radius: float = NEIGHBOUR_RADIUS  # metres, at the current step
    frame: str = "world"  # cddm.data.features.FRAMES: the frame each agent is seen in
    # the diffusion target: future velocities (False) or their deviation from holding
    # the last observed step (True; cddm.data.features.last_step)
    cv_residual: bool = False

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {self.frame!r}")
        if self.sampler not in sampler.CONVENTIONS:
            raise ValueError(f"sampler must be one of {sampler.CONVENTIONS}, got {self.sampler!r}")
        if self.encoder.context_dim != self.denoiser.context_dim:
            raise ValueError(
                f"encoder.context_dim={self.encoder.context_dim} != "
                f"denoiser.context_dim={self.denoiser.context_dim}"
            )
        if self.denoiser.horizon != self.horizon:
            raise ValueError(f"denoiser.horizon={self.denoiser.horizon} != horizon={self.horizon}")
        if self.dt <= 0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        if self.history < 1:
            raise ValueError(f"history must be >= 1, got {self.history}")
        if not self.neighbour_radius >= 0:
            raise ValueError(f"neighbour_radius must be >= 0, got {self.neighbour_radius}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "encoder": self.encoder.to_dict(),
            "denoiser": self.denoiser.to_dict(),
            "dt": self.dt,
            "history": self.history,
            "horizon": self.horizon,
            "sampler": self.sampler,
            "standardisation": self.standardisation.to_dict(),
            "neighbour_radius": self.neighbour_radius,
            "frame": self.frame,
            "cv_residual": self.cv_residual,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return cls(
            encoder=EncoderConfig(**d["encoder"]),
            denoiser=DenoiserConfig(**d["denoiser"]),
            dt=float(d["dt"]),
            history=int(d["history"]),
            horizon=int(d["horizon"]),
            sampler=str(d.get("sampler", "standard")),
            # cards written before vehicles existed are pedestrians'
            standardisation=Standardisation.from_dict(d["standardisation"])
            if "standardisation" in d
            else PEDESTRIAN,
            neighbour_radius=float(d.get("neighbour_radius", NEIGHBOUR_RADIUS)),
            frame=str(d.get("frame", "world")),  # cards before the heading frame: world
            cv_residual=bool(d.get("cv_residual", False)),
        )

    def with_hidden(self, hidden: int) -> ModelConfig:
        """Same model with another denoiser width H (the student of this model)."""
        return replace(self, denoiser=replace(self.denoiser, hidden=hidden))


def feature_args(config: ModelConfig) -> dict[str, Any]:
    """The data side of ``config`` as :func:`cddm.data.features.collate` takes it: the
    features and targets of a model are built by its own dt, standardisation, frame
    and target."""
    return {
        "dt": config.dt,
        "std": config.standardisation,
        "frame": config.frame,
        "cv_residual": config.cv_residual,
    }


class TrajectoryModel(nn.Module):
    """F_phi (encoder) + F_theta (denoiser)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ContextEncoder(config.encoder)
        self.denoiser = Denoiser(config.denoiser)

    def encode(self, batch: Batch) -> Tensor:
        """Context f [B, F]; run once per agent, never per sample or step."""
        return self.encoder(batch)

    def velocity(self, y: Tensor, t: Tensor, f: Tensor) -> Tensor:
        """v_hat for noisy standardised future velocities y [B, S, P, 2] at times t [B]."""
        return self.denoiser(y, t, f)

    @torch.no_grad()
    def sample(
        self,
        batch: Batch,
        *,
        num_samples: int,
        steps: int,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        context: Tensor | None = None,
    ) -> Tensor:
        """Draw futures with K-step DDIM: returns world positions [B, N, P, 2] (metres).

        ``noise`` [B, N, P, 2] overrides the generator (the service draws it per
        request so results do not depend on what else was batched).
        """
        f = self.encode(batch) if context is None else context
        b = f.shape[0]
        shape = (b, num_samples, self.config.horizon, 2)
        if noise is None:
            # Drawn where the generator lives (the CPU's in training and evaluation), so a
            # seed gives the same samples on every device.
            gen_device = generator.device if generator is not None else f.device
            noise = torch.randn(shape, generator=generator, device=gen_device).to(f.device)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {shape}")
        vel = sampler.ddim_sample(
            lambda z, t: self.velocity(z, t, f), noise, steps, convention=self.config.sampler
        )
        return batch.placement.to_world(
            integrate_velocity(
                vel, batch.origin[:, None, :], self.config.dt, self.config.standardisation
            )
        )


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
