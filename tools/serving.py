"""A ``python -m service.main`` on free local ports, for tools that ask it real questions
(:mod:`tools.golden`, :mod:`tools.readme_examples`)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_ready(url: str, proc: subprocess.Popen[Any], timeout_s: float) -> bool:
    """Whether the service at ``url`` (run by ``proc``) answers /readyz with 200 within
    ``timeout_s``; False as soon as its process ends. A 200 counts only while ``proc``
    runs: another service that took the port first (:func:`free_port` frees it before
    ``proc`` binds it) answers too, and ``proc``, failing to bind, ends."""
    t0 = time.monotonic()
    while True:
        try:
            ok = httpx.get(f"{url}/readyz", timeout=1).status_code == 200
            if ok and proc.poll() is None:
                time.sleep(0.5)  # a bind that failed ends the process within this
                if proc.poll() is None:
                    return True
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() - t0 > timeout_s:
            return False
        time.sleep(0.05)


@dataclass(frozen=True)
class Served:
    http: int
    grpc: int

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http}"


@contextlib.contextmanager
def served(
    registry: Path, env: dict[str, str] | None = None, timeout_s: float = 90
) -> Iterator[Served]:
    """The service with its default settings but ``registry``, one torch thread, local
    ports and ``env``; yields once ``/readyz`` is 200, stops it on the way out."""
    ports = Served(free_port(), free_port())
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.main"],
        env={
            **os.environ,
            "CDDM_REGISTRY": str(registry),
            "CDDM_TORCH_THREADS": "1",
            "CDDM_HOST": "127.0.0.1",
            "CDDM_HTTP_PORT": str(ports.http),
            "CDDM_GRPC_PORT": str(ports.grpc),
            **(env or {}),
        },
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        if not wait_ready(ports.url, proc, timeout_s):
            raise RuntimeError(f"the service did not become ready serving {registry}")
        yield ports
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
