"""The paper's Tables IV-VI at the paper's budget on ETH (issue 11), from
``scripts/run_full_extras.sh`` (``results/full/eth/extras/``) and the test job's CDDM
rows (``results/full/eth/test/``): denoiser widths, ablations and best-of-N of the
CPD configuration chosen on val."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cddm.model.cost import cost_report
from tools.report.distill import PAPER_TABLE_V, PAPER_TABLE_VI
from tools.report.full_test import stage_result
from tools.report.index import ResultIndex
from tools.report.sweep import LAMBDAS, TARGETS, Candidate, candidates, choose

SCENE = "eth"
# Table IV: H -> (decoder parameters, (ADE, FDE) at K=4, at K=2) as the paper prints them
PAPER_TABLE_IV = {
    256: ("9,043K", (0.46, 0.69), (0.49, 0.68)),
    64: ("526K", (0.44, 0.69), (0.51, 0.72)),
    16: ("56K", (0.46, 0.69), (0.49, 0.74)),
}
ABLATIONS = (
    ("no-collab-accel", "without collaborative acceleration (PD on the H=16 student)"),
    ("no-collab-compress", "without collaborative compression (one round from the 8-step "
     "H=256 teacher)"),
    ("no-data-reg", "without data regularisation (lambda = 0)"),
    ("no-init", "without weight initialisation (random init, one round from the 8-step "
     "teacher)"),
)  # fmt: skip


def _cell(res: dict[str, Any] | None, k: int) -> str:
    if res is None:
        return "not run yet"
    r = res["results"][str(k)]
    return f"{r['min_ade']['mean']:.3f} / {r['min_fde']['mean']:.3f}"


def _paper(p: tuple[float, float]) -> str:
    return f"{p[0]:.2f} / {p[1]:.2f}"


def _cddm(root: Path, k: int, hidden: int = 16) -> dict[str, Any] | None:
    """The chosen configuration's student at K: H=16 from the test job, other widths
    from the extras."""
    if hidden == 16:
        return stage_result(root / "test", "cddm", k)
    return stage_result(root / "extras", f"cddm-h{hidden}", k)


def _width_precisions(extras: Path) -> str:
    """The students' training precision per width, from their chains' records (a round
    recorded before it was kept: the run's setting, which the fp32 ones were)."""
    got = []
    for h in PAPER_TABLE_IV:
        path = extras / f"cpd-h{h}-train.json"
        if h == 16 or not path.is_file():
            continue
        rec = json.loads(path.read_text())
        last = rec["rounds"][-1] if rec.get("rounds") else {}
        got.append(f"H={h} {last.get('student_precision', rec['config']['precision'])}")
    if not got:
        return ""
    return (
        f" Students' training precision: {', '.join(got)}, H=16 fp32 (the preset's: bf16 is "
        "slower at H=16; a student as wide as the teacher trains as the teachers do)."
    )


def _choice(results_root: Path) -> Candidate | None:
    """The configuration the five-scene val rule chose, once every one is complete."""
    cands = candidates(ResultIndex.open(results_root / "full"))
    return choose(cands) if len(cands) == len(TARGETS) * len(LAMBDAS) else None


def full_extras_section(results_root: Path) -> list[str]:
    root = results_root / "full" / SCENE
    extras = root / "extras"
    if not (root / "test").is_dir() and not extras.is_dir():
        return []
    best = _choice(results_root)
    chosen = "not chosen yet" if best is None else f"target {best.target}, lambda {best.lam:g}"
    lines = [
        "",
        "### Tables IV-VI at the paper's budget (ETH test)",
        "",
        "`scripts/run_full_extras.sh` (queued by `scripts/full_queue.py` as "
        "`extras-eth-tables`, Tables V and VI, and `extras-eth-widths`, Table IV, on two "
        "slots once the five-scene val choice is made): the chosen CPD configuration "
        f"({chosen}) at other denoiser widths, without each of its components, and "
        "sampled N times. minADE20 / minFDE20 (minADEN / minFDEN in Table VI) in metres on "
        "every ETH test window, mean over three sampling seeds; H=16 at N=20 is the test "
        "job's CDDM row. Machine: AMD EPYC, 2 cores, one torch thread per job.",
        "",
        "#### Denoiser width (Table IV)",
        "",
        "Parameters and FLOPs counted by `cddm cost` (one agent, five neighbours, one "
        "sample: the encoder once and K denoiser steps). The H=256 student starts from "
        "the pretrained teacher, the others from students of their width pretrained on "
        "the same schedule; all are distilled on the same chain of accelerated teachers."
        + _width_precisions(extras),
        "",
        "| H | encoder | decoder (paper) | FLOPs K=4 | ours K=4 | paper K=4 | FLOPs K=2 | "
        "ours K=2 | paper K=2 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    cost = cost_report(sorted(PAPER_TABLE_IV, reverse=True))["models"]
    for h, (p_dec, p4, p2) in PAPER_TABLE_IV.items():
        c = cost[str(h)]
        flops = {k: c["encoder_flops"] + k * c["decoder_flops_per_step"] for k in (4, 2)}
        lines.append(
            f"| {h} | {c['encoder_params'] / 1e3:,.0f}K | {c['decoder_params'] / 1e3:,.0f}K "
            f"({p_dec}) | {flops[4] / 1e6:.2f}M | {_cell(_cddm(root, 4, h), 4)} | "
            f"{_paper(p4)} | {flops[2] / 1e6:.2f}M | {_cell(_cddm(root, 2, h), 2)} | "
            f"{_paper(p2)} |"
        )
    lines += [
        "",
        "#### Ablations (Table V; H=16, K=4)",
        "",
        "Each run removes one component of the chosen configuration, with its target and "
        "lambda; without data regularisation is the val sweep's lambda = 0 student of the "
        "chosen target. Without weight initialisation is, as the paper's text defines it, "
        "the round without collaborative compression started from random weights (the "
        "paper's numbers, 0.60 / 0.76 for it against 0.76 / 0.81, may mean another "
        "reading)."
        + (
            " lambda = 0 was chosen: without data regularisation is CDDM itself, and "
            "without collaborative acceleration is plain PD."
            if best is not None and best.lam == 0
            else ""
        ),
        "",
        "| variant | ours | paper |",
        "|---|---|---|",
    ]
    for key, label in ABLATIONS:
        res = stage_result(extras, f"abl-{key}", 4)
        lines.append(f"| {label} | {_cell(res, 4)} | {_paper(PAPER_TABLE_V[key])} |")
    lines.append(
        f"| CDDM (all components) | {_cell(_cddm(root, 4), 4)} | {_paper(PAPER_TABLE_V['full'])} |"
    )
    lines += [
        "",
        "#### Best of N (Table VI)",
        "",
        "| N | ours K=4 | paper K=4 | ours K=2 | paper K=2 |",
        "|---|---|---|---|---|",
    ]
    for n, (p4, p2) in PAPER_TABLE_VI.items():
        cells = []
        for k, p in ((4, p4), (2, p2)):
            path = extras / f"bestof-n{n}-k{k}.json"
            res = _cddm(root, k) if n == 20 else None
            if path.is_file():
                res = json.loads(path.read_text())
            cells += [_cell(res, k), _paper(p)]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines
