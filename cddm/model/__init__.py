"""Networks: the context encoder, the denoiser and the full predictor."""

from cddm.model.denoiser import Denoiser, DenoiserConfig
from cddm.model.encoder import ContextEncoder, EncoderConfig
from cddm.model.trajectory import ModelConfig, TrajectoryModel, count_parameters

__all__ = [
    "ContextEncoder",
    "Denoiser",
    "DenoiserConfig",
    "EncoderConfig",
    "ModelConfig",
    "TrajectoryModel",
    "count_parameters",
]
