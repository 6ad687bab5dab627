"""The web page that draws predictions (/ui, issue 15).

``/ui/`` is a static page (``service/static/ui/``: HTML, JS and CSS, no build step, no
external resource) that calls ``/v1/models`` and ``/v1/predict`` on its own origin and
draws the histories, the N sampled futures of every target and, for scenes from the data,
the true futures on a metric grid.

Its scenes come from ``/ui/samples.json``, built once when the page first asks for them,
on a thread of its own (a server whose page is never opened never reads the data): a few
frames of each
ETH-UCY scene's **test** split read from the data root of the training code
(``$CDDM_DATA_ROOT``, else ``./data/eth_ucy``; nothing of the data is in the repository),
each with the history of every agent present at the frame (its contiguous run of at most
:data:`OBS_LEN` steps ending there, at least :data:`MIN_OBS`) and its true future (at most
:data:`PRED_LEN` steps). Without a data root the page gets a few deterministic synthetic
scenes, labelled as such. The page, its files and the samples need no API key (the page
has a field for the key its API calls send); ``CDDM_UI=false`` switches all of it off.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import orjson
from fastapi import FastAPI
from fastapi.responses import RedirectResponse, Response

from cddm.data.ethucy import (
    DT,
    FRAME_STEP,
    SCENES,
    DataError,
    Recording,
    load_split,
    resolve_data_root,
)
from cddm.data.windows import MIN_OBS, OBS_LEN, PRED_LEN
from service.dataplane import DataPlane

log = logging.getLogger("cddm.service")

STATIC: Final = Path(__file__).resolve().parent / "static" / "ui"
FILES: Final = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}
"""The page's files (nothing else under /ui/ is served)."""

# Everything from the page's own origin, nothing else (no CDN, no inline script).
CSP: Final = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
HEADERS: Final = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}

SAMPLES_PER_SCENE: Final = 3
MAX_SAMPLE_AGENTS: Final = 24
"""Frames with more agents are not picked (readability; well under ``max_agents``)."""
MIN_GAP_STEPS: Final = OBS_LEN + PRED_LEN
"""Two frames picked from one recording are at least this many steps apart."""


@dataclass(frozen=True)
class _Track:
    """One agent of a recording: its annotated steps (sorted) and positions."""

    steps: list[int]
    xy: list[tuple[float, float]]
    index: dict[int, int]  # step -> position in steps


def _tracks(rec: Recording) -> dict[int, _Track]:
    by_ped: dict[int, tuple[list[int], list[tuple[float, float]]]] = {}
    for step, ped, (x, y) in zip(
        rec.frames.tolist(), rec.ped_ids.tolist(), rec.xy.tolist(), strict=True
    ):
        steps, xy = by_ped.setdefault(ped, ([], []))
        steps.append(step)
        xy.append((x, y))
    out = {}
    for ped, (steps, xy) in by_ped.items():
        order = sorted(range(len(steps)), key=steps.__getitem__)
        s = [steps[i] for i in order]
        out[ped] = _Track(s, [xy[i] for i in order], {st: i for i, st in enumerate(s)})
    return out


def _run(track: _Track, step: int) -> tuple[int, int]:
    """(first, last) positions in ``track`` of the history ending at ``step`` (contiguous,
    at most OBS_LEN steps) and of the future after it (contiguous, at most PRED_LEN)."""
    i = track.index[step]
    first = i
    while (
        first > 0 and i - first + 1 < OBS_LEN and track.steps[first - 1] == track.steps[first] - 1
    ):
        first -= 1
    last = i
    while (
        last + 1 < len(track.steps)
        and last - i < PRED_LEN
        and track.steps[last + 1] == track.steps[last] + 1
    ):
        last += 1
    return first, last


def _round(points: list[tuple[float, float]]) -> list[list[float]]:
    return [[round(x, 3), round(y, 3)] for x, y in points]


def frame_scene(rec: Recording, step: int, tracks: dict[int, _Track]) -> list[dict[str, Any]]:
    """Every agent present at ``step`` with at least MIN_OBS history points: its history
    (oldest first, the last point at ``step``) and its true future (possibly shorter than
    PRED_LEN, or empty)."""
    agents = []
    for ped in sorted(tracks):
        track = tracks[ped]
        if step not in track.index:
            continue
        i = track.index[step]
        first, last = _run(track, step)
        if i - first + 1 < MIN_OBS:
            continue
        agents.append(
            {
                "id": str(ped),
                "history": _round(track.xy[first : i + 1]),
                "future": _round(track.xy[i + 1 : last + 1]),
            }
        )
    return agents


def pick_frames(rec: Recording, tracks: dict[int, _Track], k: int) -> list[tuple[int, int]]:
    """Up to ``k`` ``(step, score)`` of ``rec``: the frames with the most agents that have a
    whole history and a whole future (ties: more agents, then the earlier frame), at most
    MAX_SAMPLE_AGENTS present, at least MIN_GAP_STEPS apart."""
    present: dict[int, list[int]] = {}
    for ped, track in tracks.items():
        for st in track.steps:
            present.setdefault(st, []).append(ped)
    ranked = []
    for step, peds in present.items():
        if not 2 <= len(peds) <= MAX_SAMPLE_AGENTS:
            continue
        full = 0
        for ped in peds:
            first, last = _run(tracks[ped], step)
            i = tracks[ped].index[step]
            full += i - first + 1 == OBS_LEN and last - i == PRED_LEN
        if full:
            ranked.append((-full, -len(peds), step))
    chosen: list[tuple[int, int]] = []
    for neg_full, _, step in sorted(ranked):
        if all(abs(step - s) >= MIN_GAP_STEPS for s, _ in chosen):
            chosen.append((step, -neg_full))
            if len(chosen) == k:
                break
    return sorted(chosen)


def data_samples(root: Path, per_scene: int = SAMPLES_PER_SCENE) -> list[dict[str, Any]]:
    """The samples of every scene whose test split is under ``root`` (DataError: none)."""
    samples: list[dict[str, Any]] = []
    errors = []
    for scene in SCENES:
        try:
            recordings = load_split(root, scene, "test")
        except DataError as exc:
            errors.append(str(exc))
            continue
        candidates = []
        for rec in recordings:
            tracks = _tracks(rec)
            for step, score in pick_frames(rec, tracks, per_scene):
                candidates.append((-score, rec.name, step, rec, tracks))
        best = sorted(candidates, key=lambda c: c[:3])[:per_scene]
        for _, name, step, rec, tracks in sorted(best, key=lambda c: c[1:3]):
            agents = frame_scene(rec, step, tracks)
            frame = step * FRAME_STEP
            samples.append(
                {
                    "id": f"{scene}/{name}/{frame}",
                    "label": f"{scene} · {name} · frame {frame} (t = {step * DT:.1f} s) · "
                    f"{len(agents)} agents",
                    "scene": scene,
                    "recording": name,
                    "split": "test",
                    "frame": frame,
                    "synthetic": False,
                    "agents": agents,
                }
            )
    if not samples:
        raise DataError("; ".join(errors) or f"{root}: no test frame with a whole window")
    return samples


def _walker(
    p0: tuple[float, float], v: tuple[float, float], k: int, turn: float = 0.0
) -> tuple[float, float]:
    """Position at step ``k`` (from -OBS_LEN+1) of a walker from ``p0`` with velocity ``v``
    turning at ``turn`` rad/s (DT per step)."""
    if turn == 0.0:
        return p0[0] + v[0] * DT * k, p0[1] + v[1] * DT * k
    speed, heading = math.hypot(*v), math.atan2(v[1], v[0])
    r = speed / turn
    a = heading + turn * DT * k
    return (
        p0[0] + r * (math.sin(a) - math.sin(heading)),
        p0[1] - r * (math.cos(a) - math.cos(heading)),
    )


# name -> agents (id, start position at "now", velocity m/s, turn rad/s, history points)
_SYNTHETIC: Final = {
    "crossing": [
        ("a", (-1.5, 0.0), (1.3, 0.0), 0.0, OBS_LEN),
        ("b", (0.0, -1.6), (0.0, 1.2), 0.0, OBS_LEN),
        ("c", (1.8, 0.4), (-1.1, 0.1), 0.0, OBS_LEN),
        ("d", (0.5, 1.9), (0.1, -1.0), 0.0, 5),
    ],
    "group and oncoming": [
        ("g1", (-2.0, 0.3), (1.2, 0.0), 0.0, OBS_LEN),
        ("g2", (-2.0, -0.3), (1.2, 0.0), 0.0, OBS_LEN),
        ("o1", (2.2, 0.2), (-1.3, 0.0), 0.0, OBS_LEN),
        ("o2", (3.0, -0.8), (-1.0, 0.05), 0.0, 3),
    ],
    "turning and standing": [
        ("t", (0.0, 0.0), (1.2, 0.0), 0.35, OBS_LEN),
        ("s", (1.5, 1.0), (0.0, 0.0), 0.0, OBS_LEN),
        ("w", (-1.0, 2.0), (0.8, -0.6), 0.0, OBS_LEN),
    ],
}


def synthetic_samples() -> list[dict[str, Any]]:
    """A few deterministic synthetic scenes (constant-velocity and turning walkers, one
    standing, some with short histories); their "future" is the generator's own."""
    samples = []
    for name, spec in _SYNTHETIC.items():
        agents = []
        for aid, p0, v, turn, n_hist in spec:
            agents.append(
                {
                    "id": aid,
                    "history": _round([_walker(p0, v, k, turn) for k in range(1 - n_hist, 1)]),
                    "future": _round([_walker(p0, v, k, turn) for k in range(1, PRED_LEN + 1)]),
                }
            )
        samples.append(
            {
                "id": f"synthetic/{name.replace(' ', '-')}",
                "label": f"synthetic · {name} · {len(agents)} agents",
                "scene": "synthetic",
                "recording": name,
                "split": None,
                "frame": None,
                "synthetic": True,
                "agents": agents,
            }
        )
    return samples


def build_samples(root: Path | None = None) -> dict[str, Any]:
    """The /ui/samples.json document: ETH-UCY test frames from ``root`` (default: the
    training code's data root), else the synthetic scenes with the reason in ``note``."""
    root = resolve_data_root(None) if root is None else root
    try:
        samples = data_samples(root)
        note = "ETH-UCY test split, read from the server's data root at start"
    except DataError as exc:
        if root.is_dir():  # there is a root, but it is not usable: say so in the log
            log.warning("ui: no ETH-UCY samples (%s); synthetic scenes instead", exc)
        return synthetic_document(
            "synthetic scenes: no ETH-UCY data root on the server (CDDM_DATA_ROOT); "
            "paste a /v1/predict request to try your own"
        )
    return _document("eth_ucy", note, samples)


def synthetic_document(note: str) -> dict[str, Any]:
    return _document("synthetic", note, synthetic_samples())


def _document(source: str, note: str, samples: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "source": source,
        "note": note,
        "dt": DT,
        "history": OBS_LEN,
        "horizon": PRED_LEN,
        "samples": samples,
    }


class _Samples:
    """The samples document, built once, on a thread of its own, when the page first asks
    for it (most servers never serve the page: they never read the data)."""

    def __init__(self, build: Callable[[], dict[str, Any]], extra: dict[str, Any]) -> None:
        self.build, self.extra = build, extra
        self.future: Future[bytes] | None = None

    def _work(self, future: Future[bytes]) -> None:
        try:
            doc = self.build()
        except Exception as exc:  # a bug: the page still gets synthetic scenes
            log.exception("ui: building the samples failed", exc_info=exc)
            doc = synthetic_document(f"synthetic scenes: the data samples failed ({exc})")
        future.set_result(orjson.dumps({**doc, **self.extra}))

    async def body(self) -> bytes:
        if self.future is None:  # the event loop's thread only: no race to start it
            self.future = Future()
            self.future.set_running_or_notify_cancel()  # running: a waiter's cancel cannot void it
            threading.Thread(
                target=self._work, args=(self.future,), name="cddm-ui-samples", daemon=True
            ).start()
        # shielded: a request cancelled while the samples build leaves them for the next one
        return await asyncio.shield(asyncio.wrap_future(self.future))


def register(app: FastAPI, plane: DataPlane) -> None:
    """Serve /ui (static files, no build step, no CDN) and /ui/samples.json, unless the
    ``ui`` setting is off."""
    settings = plane.settings
    if not settings.ui:
        return
    files = {name: (STATIC / name).read_bytes() for name in FILES}
    root = resolve_data_root(None)  # now: the environment of the app's creation
    samples = _Samples(
        lambda: build_samples(root),
        {
            "default_model": settings.default_model,
            "max_samples": settings.max_samples,
            "max_agents": settings.max_agents,
        },
    )

    @app.get("/ui", include_in_schema=False)
    async def ui_root() -> Response:
        # relative: the page's own relative links (app.js, ../v1/predict) resolve under /ui/
        return RedirectResponse("ui/", status_code=308)

    @app.get("/ui/", include_in_schema=False)
    async def ui_index() -> Response:
        return Response(files["index.html"], media_type=FILES["index.html"], headers=HEADERS)

    @app.get("/ui/samples.json", include_in_schema=False)
    async def ui_samples() -> Response:
        return Response(await samples.body(), media_type="application/json", headers=HEADERS)

    for name in FILES:
        if name == "index.html":
            continue

        def serve(name: str = name) -> Callable[[], Any]:
            async def static() -> Response:
                return Response(files[name], media_type=FILES[name], headers=HEADERS)

            return static

        app.add_api_route(f"/ui/{name}", serve(), methods=["GET"], include_in_schema=False)
