"""The nuScenes part of ``docs/results.md`` (issue 14): the benchmark's windows and
the vehicle neighbour radius chosen on val (``scripts/nuscenes_radius.py``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def nuscenes_section(results_root: Path) -> list[str]:
    path = results_root / "nuscenes_radius.json"
    if not path.is_file():
        return []
    r: dict[str, Any] = json.loads(path.read_text())
    w = r["benchmark_windows"]
    lines = [
        "",
        "## nuScenes vehicles (issue 14)",
        "",
        "The paper's setting on the nuScenes prediction split (AgentFormer's labels, "
        "`cddm.data.nuscenes`): 8 observed steps including the current one and 6 future "
        "steps at 2 Hz; the egos are exactly the official prediction samples whose track "
        f"has those 14 frames: train {w['train']:,} / val {w['val']:,} / test "
        f"{w['test']:,} windows.",
        "",
        "Neighbour radius, chosen on val by `python scripts/nuscenes_radius.py` "
        f"({r['wall_s']:.0f} s): over the {r['samples']:,} val samples, the neighbours the "
        "encoder sees at t0, and the recall of the vehicles that matter (present at t0 "
        f"and within {r['close_m']:g} m of the ego at one of its future steps; "
        f"{r['rows'][0]['close_vehicles']:,} such pairs). The smallest radius with recall "
        f">= {r['recall_goal']:.0%} is taken: **{r['chosen_radius_m']:g} m** (configured: "
        f"{r['configured_radius_m']:g} m).",
        "",
        "| radius m | neighbours mean | p95 | max | recall |",
        "|---|---|---|---|---|",
    ]
    for row in r["rows"]:
        lines.append(
            f"| {row['radius_m']:g} | {row['neighbours_mean']:.2f} | "
            f"{row['neighbours_p95']:g} | {row['neighbours_max']} | {row['recall']:.1%} |"
        )
    return lines
