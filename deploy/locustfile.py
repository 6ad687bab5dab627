"""Locust load test of ``POST /v1/predict`` with the scenes of ``tools.loadtest``.

Run from the repository root with the project installed (``pip install -e .``
or ``PYTHONPATH=.``), and locust installed separately::

    locust -f deploy/locustfile.py --host http://127.0.0.1:8000 \\
        --users 20 --spawn-rate 5 --run-time 2m --headless

Each user offers ``CDDM_LOAD_USER_RATE`` requests per second (default 1).
Locust users are closed loop: a user waits for its response before its next
request, so a slow server lowers the offered rate and its latency figures
understate queueing (coordinated omission). For open-loop numbers, latency
measured from the intended send time, and a knee search use
``python -m tools.loadtest`` (``tools/loadtest.py``) instead.

Environment (all optional): ``CDDM_LOAD_AGENTS`` (6), ``CDDM_LOAD_TARGETS``
(1), ``CDDM_LOAD_NUM_SAMPLES`` (20), ``CDDM_LOAD_STEPS`` (2; 0 for the
model's default), ``CDDM_LOAD_MODEL`` (server default), ``CDDM_LOAD_SEED``
(0), ``CDDM_LOAD_TIMEOUT_MS`` (sent as ``X-Request-Timeout-Ms``; unset: none).
"""

from __future__ import annotations

import itertools
import json
import os
from typing import Any

import numpy as np
from locust import HttpUser, constant_throughput, task

from tools.loadtest import SHED_CODES, RequestSpec, make_requests


def _int(name: str, default: int) -> int:
    return int(os.environ.get(name, default))


SPEC = RequestSpec(
    agents=_int("CDDM_LOAD_AGENTS", 6),
    targets=_int("CDDM_LOAD_TARGETS", 1),
    num_samples=_int("CDDM_LOAD_NUM_SAMPLES", 20),
    steps=_int("CDDM_LOAD_STEPS", 2) or None,
    model=os.environ.get("CDDM_LOAD_MODEL") or None,
)
USER_RATE_PER_S = float(os.environ.get("CDDM_LOAD_USER_RATE", "1"))
SEED = _int("CDDM_LOAD_SEED", 0)
_TIMEOUT_MS = os.environ.get("CDDM_LOAD_TIMEOUT_MS")
HEADERS = {"content-type": "application/json"}
if _TIMEOUT_MS:
    HEADERS["x-request-timeout-ms"] = _TIMEOUT_MS

_user_ids = itertools.count()


class PredictUser(HttpUser):
    """POSTs pre-encoded scenes to ``/v1/predict`` at ``USER_RATE_PER_S`` per second."""

    wait_time = constant_throughput(USER_RATE_PER_S)

    def on_start(self) -> None:
        rng = np.random.default_rng([SEED, next(_user_ids)])  # distinct scenes per user
        self.bodies = [json.dumps(b).encode() for b in make_requests(rng, SPEC)]
        self.turn = 0

    @task
    def predict(self) -> None:
        body = self.bodies[self.turn % len(self.bodies)]
        self.turn += 1
        with self.client.post(
            "/v1/predict", data=body, headers=HEADERS, name="/v1/predict", catch_response=True
        ) as resp:
            _judge(resp)


def _judge(resp: Any) -> None:
    """Mark a response ok or failed; shed load (429) is named as such."""
    code = str(resp.status_code)
    if code == "200":
        resp.success()
    elif code in SHED_CODES:
        resp.failure("shed (429)")
    elif code == "0":
        resp.failure(f"transport error: {resp.error}")
    else:
        resp.failure(f"HTTP {code}: {resp.text[:200]}")
