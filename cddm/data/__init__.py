"""ETH-UCY data: raw reader, prediction windows and model features."""

from cddm.data.ethucy import (
    DT,
    FRAME_STEP,
    SCENES,
    SPLITS,
    DataError,
    Recording,
    load_split,
    read_recording,
    resolve_data_root,
)
from cddm.data.features import (
    STATE_DIM,
    Batch,
    batch_from_positions,
    collate,
    future_velocity,
    integrate_velocity,
    state_features,
)
from cddm.data.windows import (
    MIN_OBS,
    NEIGHBOUR_RADIUS,
    OBS_LEN,
    PRED_LEN,
    WindowSet,
    build_windows,
    load_windows,
)

__all__ = [
    "DT",
    "FRAME_STEP",
    "MIN_OBS",
    "NEIGHBOUR_RADIUS",
    "OBS_LEN",
    "PRED_LEN",
    "SCENES",
    "SPLITS",
    "STATE_DIM",
    "Batch",
    "DataError",
    "Recording",
    "WindowSet",
    "batch_from_positions",
    "build_windows",
    "collate",
    "future_velocity",
    "integrate_velocity",
    "load_split",
    "load_windows",
    "read_recording",
    "resolve_data_root",
    "state_features",
]
