"""The terms a model's weights carry from the data they were trained on.

A model trained on nuScenes inherits its licence (CC BY-NC-SA 4.0: non-commercial use,
with attribution, derivatives under the same licence); the service lists each model's
terms beside it (``/v1/models``, gRPC ``ListModels``, the client's ``ModelInfo``) so an
operator sees them where they choose a model, not only in the README.
"""

from __future__ import annotations

from typing import Final

TERMS: Final = {
    "eth_ucy": (
        "ETH (BIWI Walking Pedestrians) and UCY (Crowds-by-Example) recordings, under "
        "their original authors' terms; split files from the Social-GAN / Trajectron++ "
        "repositories (MIT)"
    ),
    "nuscenes": (
        "derived from nuScenes (Motional), CC BY-NC-SA 4.0: non-commercial use only, with "
        "attribution, derivatives under the same licence"
    ),
}


def data_terms(dataset: str | None) -> str:
    """The terms of ``dataset`` (a card's ``data.dataset``; cards from before the field
    was written are ETH-UCY's); an unknown dataset says so rather than claim none."""
    name = dataset or "eth_ucy"
    return TERMS.get(name, f"unknown: dataset {name!r} has no recorded terms")
