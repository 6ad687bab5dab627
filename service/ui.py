"""The web page that draws predictions (/ui, issue 15).

Filled in by its own change; ``register`` mounts the page's static files."""

from __future__ import annotations

from fastapi import FastAPI

from service.dataplane import DataPlane


def register(app: FastAPI, plane: DataPlane) -> None:
    """Serve /ui (static files, no build step, no CDN)."""
