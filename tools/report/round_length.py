"""Round length on val (``scripts/round_length.py``): does a round still improve late?

Each result file is one distillation round run past its stop rule, its EMA student
scored at every check on the round's selection subset (what the stop rule sees) and on
other val windows over several seeds (the estimate). The stop rule of the `full` preset
is replayed on the selection scores (:func:`tools.round_stop.replay`) with its patience
and shorter ones, and each kept student's estimate is read off.

``python -m tools.report.round_length results/full/round_length`` prints the section.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from tools.round_stop import replay

PATIENCES = (2, 3)  # set beside the one the rounds ran with


def kept_row(rows: list[dict[str, Any]], patience: int, min_delta: float) -> tuple[int, dict]:
    """Where the stop rule with ``patience`` ends the round, and the check it keeps."""
    rep = replay([(r["iteration"], r["selection_score"]) for r in rows], patience, min_delta)
    upto = [r for r in rows if r["iteration"] <= rep.stop]
    return rep.stop, min(upto, key=lambda r: r["selection_score"])


def _label(res: dict[str, Any]) -> str:
    """The round: method, steps, data and the round directory its models come from."""
    where = Path(res["teacher"]).parent.as_posix()  # the round directory
    method = res.get("method", "pd").upper()  # files from before --method were PD
    return f"{method} {2 * res['steps']} -> {res['steps']}, {res['dataset']}: `{where}`"


# Files written before they recorded it ran under the `full` preset's rule of then.
RULE_BEFORE_THE_FIELD = {"round_patience": 5, "round_min_delta": 0.0025}


def ran_with(res: dict[str, Any]) -> tuple[int, float]:
    """The stop rule (patience, minimum gain) the round's preset had when it ran."""
    rule = res.get("stop_rule", RULE_BEFORE_THE_FIELD)
    return int(rule["round_patience"]), float(rule["round_min_delta"])


def section(root: Path) -> list[str]:
    files = sorted(root.glob("*.json"))
    if not files:
        return []
    loaded = [json.loads(f.read_text()) for f in files]
    first = loaded[0]
    where = first.get("machine", {}).get("cpu", "not recorded")
    lines = [
        "### Round length (val)",
        "",
        "`python scripts/round_length.py --teacher CKPT [--method cpd --student CKPT]`: one",
        "distillation round run for "
        f"{first['iterations']:,} iterations whatever its stop rule says (the "
        f"`{first.get('preset', 'full')}`",
        "preset's rate schedule), its EMA student kept at every check (every "
        f"{first['every']} iterations) and scored twice:",
        f"on the round's {first['selection_windows']}-window selection subset, what the stop "
        "rule sees, and on",
        f"{first['estimate_windows']:,} other val windows over {first['seeds']} seeds, an "
        "estimate of the student's quality",
        "(minADE20 + minFDE20, m). The stop rule the rounds ran with and shorter patiences",
        "are replayed on the selection scores; each kept student's estimate is read off.",
        "Each round starts from the models of the round directory named:",
        "`runs/round_schedule/cap4000/` is the PD chain of the schedule A/B above (the shipped",
        "pedestrian model, `cpu` preset), `runs/full/nuscenes/cpd-exact/` the nuScenes CPD",
        f"chain. Val only. Machine: {where}, {first.get('threads', '?')} torch thread each, beside",
        "the training queue.",
    ]
    for rule in sorted({ran_with(r) for r in loaded}, reverse=True):
        lines += ["", *_table([r for r in loaded if ran_with(r) == rule], *rule)]
    lines += [
        "",
        "Estimates are means over the seeds (± their spread); a kept student's estimate",
        "that differs from another's by less than that spread is not a measured difference.",
        "",
    ]
    return lines


def _table(loaded: list[dict[str, Any]], patience: int, delta: float) -> list[str]:
    """The rounds that ran under one stop rule: each patience's stop and kept estimate."""
    shown = (*(p for p in PATIENCES if p != patience), patience)
    lines = [
        f"Rounds whose preset had patience {patience}, {delta:.2%} minimum gain:",
        "",
        "| round | estimate at 100 / 300 / 600 / last | best estimate (iteration) | "
        + " | ".join(f"patience {p}: stops, keeps" for p in shown)
        + f" | patience {shown[-2]} vs {patience} | wall time |",
        "|---|---|---|" + "---|" * len(shown) + "---|---|",
    ]
    for res in loaded:
        rows = res["rows"]
        at = {r["iteration"]: r["estimate_score"] for r in rows}
        marks = [at.get(i) for i in (100, 300, 600)] + [rows[-1]["estimate_score"]]
        series = " / ".join("–" if v is None else f"{v:.4f}" for v in marks)
        best = min(rows, key=lambda r: r["estimate_score"])
        cells, kept = [], {}
        for p in shown:
            stop, row = kept_row(rows, p, delta)
            kept[p] = row["estimate_score"]
            cells.append(f"{stop}, {row['estimate_score']:.4f} (± {row['estimate_sd']:.4f})")
        diff = kept[shown[-2]] / kept[patience] - 1
        lines.append(
            f"| {_label(res)} | {series} | {best['estimate_score']:.4f} ({best['iteration']}) | "
            + " | ".join(cells)
            + f" | {diff:+.2%} | {res['wall_seconds'] / 60:.0f} min |"
        )
    return lines


if __name__ == "__main__":
    print(
        "\n".join(
            section(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("results/full/round_length"))
        )
    )
