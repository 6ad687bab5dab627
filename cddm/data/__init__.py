"""ETH-UCY data: raw reader, the neighbour and padding rules, prediction windows and
model features."""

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
from cddm.data.neighbours import (
    NEIGHBOUR_RADIUS,
    left_pad,
    pad_histories,
    scene_neighbours,
    select_neighbours,
)
from cddm.data.windows import (
    MIN_OBS,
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
    "left_pad",
    "load_split",
    "load_windows",
    "pad_histories",
    "read_recording",
    "resolve_data_root",
    "scene_neighbours",
    "select_neighbours",
    "state_features",
]
