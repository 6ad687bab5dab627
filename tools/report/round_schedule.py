"""The round learning-rate schedule A/B (``scripts/round_schedule_ab.sh``), on val.

Each variant is one progressive-distillation chain whose rounds decay their rate over
a cap of iterations (``cap<N>/``: its round reports ``round<n>-k<K>.json`` and its
students' val scores ``val-k4.json``, ``val-k2.json``, from ``cddm evaluate``).

``python -m tools.report.round_schedule results/full/round_schedule`` prints the table.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

from cddm.training.distill import DistillConfig

PRESET_CAP = 4000  # the `full` preset's iterations per round: the reference variant
STEPS = (4, 2)


def _cap(path: Path) -> int | None:
    m = re.fullmatch(r"cap(\d+)", path.name)
    return int(m.group(1)) if m else None


def _round_key(path: Path) -> int:
    m = re.match(r"round(\d+)-", path.name)
    return int(m.group(1)) if m else 0


def _load(run: Path) -> tuple[list[dict[str, Any]], dict[int, dict[str, Any]]]:
    rounds = [json.loads(p.read_text()) for p in sorted(run.glob("round*.json"), key=_round_key)]
    scores = {}
    for k in STEPS:
        p = run / f"val-k{k}.json"
        if p.is_file():
            scores[k] = json.loads(p.read_text())
    return rounds, scores


def ran_with(run: Path) -> DistillConfig:
    """The distillation configuration the variant ran with (its ``config.json``, the
    run directory's record); an older results directory without one: refused."""
    record = run / "config.json"
    if not record.is_file():
        raise FileNotFoundError(f"{record}: copy the run's config.json beside its round reports")
    return DistillConfig(**json.loads(record.read_text())["distill_config"])


def _cell(score: dict[str, Any] | None, k: int) -> tuple[str, float | None]:
    if score is None:
        return "not run yet", None
    res = score["results"][str(k)]
    ade, fde = res["min_ade"], res["min_fde"]
    text = f"{ade['mean']:.3f} / {fde['mean']:.3f} (± {ade['std']:.3f} / {fde['std']:.3f})"
    return text, ade["mean"] + fde["mean"]


def section(root: Path) -> list[str]:
    """The report's section (empty until a variant has finished a round)."""
    caps = {c: p for p in root.glob("cap*") if (c := _cap(p)) is not None}
    loaded = {c: _load(caps[c]) for c in sorted(caps)}
    loaded = {c: v for c, v in loaded.items() if v[0]}
    if not loaded:
        return []
    cfg = ran_with(caps[min(loaded)])
    rule_text = (
        f"a val score every {cfg.val_every} iterations, patience {cfg.round_patience}, "
        f"{cfg.round_min_delta:.2%} minimum gain"
        if cfg.val_every is not None
        else "none, every round its full cap"
    )
    windows = next(
        (s["windows_evaluated"] for _, scores in loaded.values() for s in scores.values()), None
    )
    lines = [
        "### Round learning-rate schedule (val)",
        "",
        "`scripts/round_schedule_ab.sh`: the same progressive-distillation chain (128 -> 2,",
        f"exact target, the `full` preset's stop rule when it ran: {rule_text}),",
        "once per cap on a round's iterations, over which",
        "the learning rate decays linearly to 0. The preset's cap is 4,000, so its rounds",
        "stop by val long before their rate has decayed. Distilled: the shipped pedestrian",
        "model's round-0 student (H=16, `cpu` preset, `--scene all`); scored: its K = 4 and",
        f"K = 2 students on {windows or '–'} val windows of the five scenes, minADE20 / minFDE20",
        "over seeds 0-2 (± their spread). Val only; the test split is not read. Machine: AMD",
        "EPYC, 1 torch thread, beside the two jobs of the training queue.",
        "",
        "| rate decays over | iterations per round | training time | val K=4 | val K=2 | "
        "K=2 vs the preset's |",
        "|---|---|---|---|---|---|",
    ]
    ref = loaded.get(PRESET_CAP)
    ref_score = _cell(ref[1].get(2), 2)[1] if ref is not None else None
    verdicts = []
    for cap, (rounds, scores) in loaded.items():
        its = ", ".join(str(r["iterations"]) for r in rounds)
        minutes = sum(r["seconds"] for r in rounds) / 60
        k4, _ = _cell(scores.get(4), 4)
        k2, s2 = _cell(scores.get(2), 2)
        if cap == PRESET_CAP:
            vs = "–"
        elif s2 is not None and ref_score is not None:
            vs = f"{s2 / ref_score - 1:+.1%} (ADE + FDE)"
        else:
            vs = "–"
        lines.append(
            f"| {cap:,} iterations | {its} ({len(rounds)} rounds) | {minutes:.0f} min | "
            f"{k4} | {k2} | {vs} |"
        )
        if cap != PRESET_CAP and ref is not None:
            verdicts.append(_verdict(cap, scores, ref[1]))
    rule = (
        "Rule, fixed before any result: a shorter cap replaces the preset's when its K=2 "
        "score (minADE + minFDE) is at least 1% lower and its K=4 score at most 1% higher."
    )
    fewest = (cfg.val_every or 0) * (cfg.round_patience + 1)
    if cfg.val_every is not None and all(
        r["iterations"] == fewest for rounds, _ in loaded.values() for r in rounds
    ):
        verdicts.append(
            f"- Every round of every variant ran {fewest} iterations, the fewest the stop rule "
            f"allows (its first score, then {cfg.round_patience} without a "
            f"{cfg.round_min_delta:.2%} gain): under either schedule, no score after a "
            f"round's first (at iteration {cfg.val_every}) beat it by that much."
        )
    return [*lines, "", rule, *verdicts, ""]


def _verdict(cap: int, scores: dict[int, Any], ref: dict[int, Any]) -> str:
    got = {k: _cell(scores.get(k), k)[1] for k in STEPS}
    base = {k: _cell(ref.get(k), k)[1] for k in STEPS}
    if any(v is None for v in (*got.values(), *base.values())):
        return f"- {cap:,}: not complete yet."
    rel = {k: got[k] / base[k] - 1 for k in STEPS}  # type: ignore[operator]
    adopt = rel[2] <= -0.01 and rel[4] <= 0.01
    return f"- {cap:,}: K=2 {rel[2]:+.1%}, K=4 {rel[4]:+.1%} against the preset's: " + (
        "adopted." if adopt else "not adopted; the preset stays."
    )


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    root = Path(args[0] if args else "results/full/round_schedule")
    print("\n".join(section(root)) or f"no results under {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
