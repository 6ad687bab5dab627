"""The Open Inference Protocol (KServe V2) over REST, beside /v1 (issue 15).

Filled in by its own change; ``register`` adds the /v2 routes to the FastAPI app."""

from __future__ import annotations

from fastapi import FastAPI

from service.dataplane import DataPlane


def register(app: FastAPI, plane: DataPlane) -> None:
    """Add /v2/health/live, /v2/health/ready, /v2/models/{name}[/ready|/infer]."""
