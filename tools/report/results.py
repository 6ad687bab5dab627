"""Generate ``docs/results.md`` (and its figures) from the JSON under ``results/``.

Nothing here is typed by hand: every number comes from a results file written
by ``cddm evaluate`` / ``cddm train`` (via ``scripts/run_cpu_benchmark.sh``),
``scripts/bench_latency.py`` or ``cddm.model.cost``. Evaluation results are found
through the results manifest (``results/cpu/manifest.jsonl``), the pretraining
artifacts beside them by their fixed names. Regenerate with ``python -m tools.report``.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

from cddm.data.ethucy import SCENES
from cddm.model.cost import cost_report
from cddm.training.config import get_preset
from tools.report.distill import distill_section, full_spread_section
from tools.report.fit import section as fit_section
from tools.report.full_cost import full_cost_section
from tools.report.full_extras import full_extras_section
from tools.report.full_runs import full_runs_section
from tools.report.full_test import full_test_section
from tools.report.index import ResultIndex
from tools.report.markdown import table_head
from tools.report.nuscenes import nuscenes_section
from tools.report.paper_numbers import (
    MID_ETH_SCALE,
    paper_avg_eth_unscaled,
    paper_value,
    save_figure,
)
from tools.report.round_length import section as round_length_section
from tools.report.round_schedule import section as round_schedule_section
from tools.report.sweep import sweep_section
from tools.report.training_speed import training_speed_section

STEPS = (128, 32, 8, 4, 2)
MODELS = (("teacher", "H=256", "Baseline"), ("student", "H=16", "DDIM"))  # role, size, paper row


def _load(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def _cell(
    res: dict[str, Any] | None, k: int, metric_a: str = "min_ade", metric_f: str = "min_fde"
) -> str:
    if res is None or str(k) not in res["results"]:
        return "–"
    r = res["results"][str(k)]
    a, f = r[metric_a], r[metric_f]
    return f"{a['mean']:.3f}±{a['std']:.3f} / {f['mean']:.3f}±{f['std']:.3f}"


def _budget_note(cpu: Path) -> list[str]:
    """What the paper preset would cost here, from the teacher cards and logs."""
    rows = []
    falling = 0
    for sc in SCENES:
        card = _load(cpu / sc / "teacher_card.json")
        ep = _epochs(cpu / sc / "teacher_log.jsonl")
        if card is None or not ep:
            continue
        tc = card["train_config"]
        seen = tc["epochs"] * (tc["windows_per_epoch"] or card["data"]["train_windows"])
        batches = tc["epochs"] * -(-(tc["windows_per_epoch"] or 0) // tc["batch_size"])
        per_batch = sum(e["seconds"] for e in ep) / max(batches, 1)
        rows.append((sc, seen, card["data"]["train_windows"], per_batch, tc["batch_size"]))
        sc_ep = _scored(ep)
        falling += len(sc_ep) >= 3 and sc_ep[-1]["val_min_ade"] < sc_ep[-3]["val_min_ade"]
    if not rows:
        return []
    paper = get_preset("paper").teacher
    fastest = min(r[3] for r in rows)
    ratios = [paper.epochs * train / seen for _, seen, train, _, _ in rows]
    hours = sum(paper.epochs * train / bs * fastest for _, _, train, _, bs in rows) / 3600
    return [
        "",
        "What more budget would buy: the `cpu` preset's teachers saw "
        + ", ".join(f"{sc} {seen / train:.1f}" for sc, seen, train, _, _ in rows)
        + " passes over their train windows; the `paper` preset's "
        f"{paper.epochs} full epochs are {min(ratios):.0f}-{max(ratios):.0f}x more. At the "
        f"fastest measured {fastest:.2f} s per batch of {rows[0][4]} here, the paper preset's "
        f"H=256 pretraining of these scenes would take about {hours:.0f} h at that speed, "
        "before distillation. The "
        f"teacher's val minADE was lower at its last epoch than two epochs before in {falling} "
        f"of {len(rows)} scenes (curves below): more epochs were expected to close the gap "
        "to the paper; the `full` preset gives every model the paper's budget (\"Paper-budget "
        'runs" below).',
    ]


def _threads_load(summary: dict[str, Any]) -> str:
    if "threads" not in summary:
        return "not recorded"
    return f"{summary['threads']} / {summary['load_avg_1m']:.1f}"


def _paper_cell(scene: str, method: str, k: int) -> str:
    v = paper_value(scene, method, k)
    return "–" if v is None else f"{v[0]:.2f} / {v[1]:.2f}"


def _pretrained(idx: ResultIndex, scene: str, role: str, k: int) -> dict[str, Any] | None:
    """The pretraining benchmark's test result of ``role`` on ``scene`` holding K = ``k``."""
    return idx.result("pretrain", scene, k, role=role)


def _any_pretrained(idx: ResultIndex, scene: str, role: str) -> dict[str, Any] | None:
    """One of those results (for what is common to its K: windows, precision, model)."""
    return next((r for k in STEPS if (r := _pretrained(idx, scene, role, k))), None)


def _mean_over_scenes(idx: ResultIndex, role: str, k: int, metric: str) -> float | None:
    vals = [
        r["results"][str(k)][metric]["mean"]
        for s in SCENES
        if (r := _pretrained(idx, s, role, k)) is not None
    ]
    return statistics.fmean(vals) if len(vals) == len(SCENES) else None


def _epochs(log: Path) -> list[dict[str, Any]]:
    if not log.is_file():
        return []
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("event") == "epoch"]


def _scored(epochs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The epochs that have a val score (``val_every`` > 1 skips some)."""
    return [e for e in epochs if "val_min_ade" in e]


def _plot_val_curves(root: Path, out_png: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    drawn = False
    for role, ax in zip(("teacher", "student"), axes, strict=True):
        for scene in SCENES:
            ep = _scored(_epochs(root / scene / f"{role}_log.jsonl"))
            if ep:
                ax.plot(
                    [e["epoch"] for e in ep],
                    [e["val_min_ade"] for e in ep],
                    marker="o",
                    label=f"{scene} minADE",
                )
                ax.plot(
                    [e["epoch"] for e in ep],
                    [e["val_min_fde"] for e in ep],
                    ls="--",
                    color=ax.lines[-1].get_color(),
                    label=f"{scene} minFDE",
                )
                drawn = True
        h = "H=256" if role == "teacher" else "H=16"
        ax.set_title(f"{role} ({h}): val best-of-20 during pretraining")
        ax.set_xlabel("epoch")
        ax.set_ylabel("metres")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=6, ncol=2)
    return save_figure(fig, out_png, drawn)


def _header(machine: dict[str, Any]) -> list[str]:
    """Title, machine and the evaluation protocol."""
    return [
        "# Results",
        "",
        "Generated by `python -m tools.report` from the JSON under `results/`; "
        "do not edit by hand.",
        "Each section names the script or command that produced its files (README,",
        '"Results", lists them all).',
        "",
        f"Machine of the `cpu` preset's tables: {machine.get('cpu', '?')}, "
        f"{machine.get('cores', '?')} cores, torch {machine.get('torch', '?')}, "
        f"{machine.get('threads', '?')} threads; each later section states its own, and a "
        "number is from a CPU unless its section names a GPU.",
        "",
        "Protocol: leave-one-out ETH-UCY; train on the scene's train split, checkpoint chosen",
        "on its val split (val minADE20+minFDE20, DDIM at the preset's val steps), test split",
        "only for these tables. 8 observed / 12 predicted steps, only windows with all 20",
        "frames are scored, best of N = 20, DDIM (eta = 0). No rescaling of any scene; encoder",
        "dropout off. Each cell: mean ± std over 3 sampling seeds, minADE / minFDE in metres.",
    ]


def _pretrained_table(idx: ResultIndex) -> list[str]:
    """The pretrained H=256 and H=16 models per scene and K, beside the paper's rows."""
    lines = [
        "",
        "## Pretrained models sampled with DDIM (issue 2)",
        "",
        "Ours: H=256 (teacher) and H=16 (student, frozen teacher encoder), both pretrained with",
        "the `cpu` preset and sampled with K-step DDIM; beside them the paper's Table III",
        "Baseline (H=256) and DDIM (H=16) rows. The paper's Baseline below 128 steps is",
        "PD-accelerated, ours is plain DDIM (distillation is issue 3).",
        "",
        *table_head(["scene", "model", "windows"], STEPS),
    ]
    for s in SCENES:
        for role, size, method in MODELS:
            label = f"ours {size}"
            res = _any_pretrained(idx, s, role)
            if res is None:
                lines.append(
                    f"| {s} | {label} | not run yet | " + " | ".join("–" for _ in STEPS) + " |"
                )
            else:
                prec = "" if res["precision"] == "fp32" else f", {res['precision']}"
                win = f"{res['windows_evaluated']}/{res['windows_total']}{prec}"
                cells = [_cell(_pretrained(idx, s, role, k), k) for k in STEPS]
                lines.append(f"| {s} | {label} | {win} | " + " | ".join(cells) + " |")
            lines.append(
                f"| {s} | paper {method} | all | "
                + " | ".join(_paper_cell(s, method, k) for k in STEPS)
                + " |"
            )
    return lines


def _pretrained_average(idx: ResultIndex) -> list[str]:
    """The five-scene average of the pretrained models, beside the paper's."""
    lines = [
        "",
        "### Five-scene average",
        "",
        *table_head(["model"], STEPS),
    ]
    for role, size, method in MODELS:
        cells = []
        for k in STEPS:
            a, f = (
                _mean_over_scenes(idx, role, k, "min_ade"),
                _mean_over_scenes(idx, role, k, "min_fde"),
            )
            cells.append("incomplete" if a is None or f is None else f"{a:.3f} / {f:.3f}")
        lines.append(f"| ours {size} | " + " | ".join(cells) + " |")
        lines.append(
            f"| paper {method} | " + " | ".join(_paper_cell("avg", method, k) for k in STEPS) + " |"
        )
    return lines


def _baseline_target(idx: ResultIndex) -> list[str]:
    """Our H=256 128-step average against the paper's (within 10%?)."""
    a = _mean_over_scenes(idx, "teacher", 128, "min_ade")
    f = _mean_over_scenes(idx, "teacher", 128, "min_fde")
    paper = paper_value("avg", "Baseline", 128)
    if a is None or f is None or paper is None:
        return []
    pa, pf = paper
    ra, rf = a / pa - 1, f / pf - 1
    verdict = "within" if max(ra, rf) <= 0.10 else "NOT within"
    lines = [
        "",
        f"Target check: our H=256 128-step five-scene average is {a:.3f} / "
        f"{f:.3f} m vs the paper's {pa:.2f} / {pf:.2f} m ({ra:+.0%} / {rf:+.0%}): "
        f"{verdict} 10%.",
    ]
    unscaled = paper_avg_eth_unscaled("Baseline", 128, SCENES)
    if unscaled is not None:
        ua, uf = unscaled
        lines += [
            "",
            f"Against the paper's average with only its ETH row divided by {MID_ETH_SCALE} "
            f"(see the ETH note below; {ua:.3f} / {uf:.3f} m) ours is "
            f"{a / ua - 1:+.0%} / {f / uf - 1:+.0%}. This is context, not the "
            "target: the target above is checked against the paper as published.",
        ]
    return lines


def _eth_note() -> list[str]:
    eth_paper = paper_value("eth", "Baseline", 128)
    if eth_paper is None:
        return []
    return [
        "",
        "ETH: the paper's tables come from MID's pipeline, whose public code multiplies "
        f"ETH errors by {MID_ETH_SCALE} (and picks checkpoints on the test split); we do "
        "neither. Undoing that factor on the paper's ETH Baseline at K=128 gives "
        f"{eth_paper[0] / MID_ETH_SCALE:.2f} / {eth_paper[1] / MID_ETH_SCALE:.2f} m, the "
        "scale our ETH rows are on. The paper's repository holds no code, so whether its "
        "numbers carry the factor is inferred, not known; the tables above show the paper "
        "as published and our numbers unscaled.",
    ]


def _joint_table(idx: ResultIndex) -> list[str]:
    lines = [
        "",
        "### Joint variant",
        "",
        "minADE20 as above with the FDE of the min-ADE sample (one sample chosen per agent).",
        "",
        *table_head(["scene", "model"], STEPS),
    ]
    for s in SCENES:
        for role, size, _ in MODELS:
            if _any_pretrained(idx, s, role) is not None:
                cells = [
                    _cell(_pretrained(idx, s, role, k), k, "min_ade", "joint_fde") for k in STEPS
                ]
                lines.append(f"| {s} | {size} | " + " | ".join(cells) + " |")
    return lines


def _training_runs(idx: ResultIndex) -> list[str]:
    """Every pretraining run: budget, selection, wall time."""
    cpu = idx.cpu
    lines = [
        "",
        "## Training runs",
        "",
        "| scene | role | H | epochs | windows/epoch | best epoch (val) | val minADE/minFDE "
        "at best | wall time | s/epoch | threads / load at end | EMA warm-up |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in SCENES:
        for role in ("teacher", "student"):
            tr = _load(cpu / s / f"{role}_train.json")
            ev = _any_pretrained(idx, s, role)
            if tr is None:
                continue
            cfg = _load(cpu / s / f"{role}_card.json")
            wpe = cfg["train_config"]["windows_per_epoch"] if cfg else "–"
            h = ev["checkpoint"]["hidden"] if ev else ("256" if role == "teacher" else "16")
            bv = tr["best_val"]
            lines.append(
                f"| {s} | {role} | {h} | {tr['epochs']} | {wpe} | {tr['best_epoch']} | "
                f"{bv['min_ade']:.3f} / {bv['min_fde']:.3f} | "
                f"{tr['seconds'] / 60:.1f} min | {tr['seconds_per_epoch']:.0f} | "
                f"{_threads_load(tr)} | "
                f"{'yes' if cfg and cfg.get('ema_warmup') else 'no (before the fix)'} |"
            )
    lines += [
        "",
        "Wall times are as run on the 2-core machine, which the runs shared (two at a "
        "time with one torch thread each, or beside distillation jobs: the threads / "
        "load column), so their seconds per epoch are inflated over a machine "
        "to themselves.",
    ]
    return lines


def _val_curves(cpu: Path, docs: Path) -> list[str]:
    if not _plot_val_curves(cpu, docs / "val_curves.png"):
        return []
    return [
        "",
        "Validation curves per epoch (the selection metric, on the fixed val",
        "subset; DDIM at the preset's val steps):",
        "",
        "![val curves](val_curves.png)",
    ]


def _ema_section(cpu: Path) -> list[str]:
    """scripts/check_ema.py: the EMA without warm-up against the raw weights."""
    ema = _load(cpu / "eth" / "teacher_val_raw_vs_ema.json")
    if ema is None:
        return []
    stale = [
        f"{sc} {role}"
        for sc in SCENES
        for role in ("teacher", "student")
        if (card := _load(cpu / sc / f"{role}_card.json")) is not None
        and not card.get("ema_warmup")
    ]
    e, r = ema["ema"], ema["raw_last_epoch"]
    return [
        "",
        "### EMA warm-up (a defect found in this run)",
        "",
        f"Runs marked 'no' kept an EMA of decay {ema['ema_decay']} without warm-up: after the "
        "`cpu` preset's 320 teacher updates it still held 0.995^320 ~ 20% of the random "
        "initial weights. `scripts/check_ema.py` on the "
        f"{ema['scene']} teacher ({ema['windows']} val windows, K=8): EMA "
        f"{e['min_ade']:.3f} / {e['min_fde']:.3f} m vs the raw last-epoch weights "
        f"{r['min_ade']:.3f} / {r['min_fde']:.3f} m. The code now warms the EMA up "
        "(decay min(0.995, (1+n)/(10+n))). "
        + (
            "Every run in the tables above was trained with the fix."
            if not stale
            else "Runs still marked 'no' above (" + ", ".join(stale) + ") are handicapped "
            "by it and are to be re-run."
        ),
    ]


def _teacher_trend(cpu: Path) -> list[str]:
    trend = []
    for sc in SCENES:
        ep = _scored(_epochs(cpu / sc / "teacher_log.jsonl"))
        if len(ep) >= 3:
            a, b = ep[-3]["val_min_ade"], ep[-1]["val_min_ade"]
            trend.append(f"{sc} {(a - b) / a:.0%}")
    if not trend:
        return []
    return [
        "",
        "Teacher val minADE gain over its last two epochs (still falling means the "
        "budget, not the model, is the limit): " + ", ".join(trend) + ".",
    ]


def _precision_section(cpu: Path) -> list[str]:
    """scripts/check_precision.sh (fixed file names; it records no manifest entries)."""
    fp32 = _load(cpu / "eth" / "teacher_val_fp32.json")
    bf16 = _load(cpu / "eth" / "teacher_val_bf16.json")
    if not (fp32 and bf16):
        return []
    lines = [
        "",
        "### bf16 sampling check (H=256, eth val subset, same seeds)",
        "",
        "`scripts/check_precision.sh`: the H=256 test numbers above were sampled with "
        "bf16 autocast (the CPU's bf16 units; speed in the latency table); this is "
        "what it changes.",
        "",
        "| K | fp32 minADE / minFDE | bf16 minADE / minFDE |",
        "|---|---|---|",
    ]
    for k in sorted(fp32["results"], key=int, reverse=True):
        lines.append(f"| {k} | {_cell(fp32, int(k))} | {_cell(bf16, int(k))} |")
    return lines


def _cost_section() -> list[str]:
    """``cddm cost`` beside the paper's Table II."""
    cost = cost_report([256, 16])
    m256, m16 = cost["models"]["256"], cost["models"]["16"]
    p256, p16 = m256["paper"], m16["paper"]
    ratio = m256["decoder_params"] / m16["decoder_params"]
    return [
        "",
        "## Cost beside the paper's Table II",
        "",
        "Produced by `cddm cost` (torch FlopCounterMode; 1 multiply-add = 2 FLOPs; the",
        "paper's FLOPs look like multiply-adds, so compare our FLOPs / 2 with them). One",
        "agent with 5 neighbours; decoder FLOPs per sample per step. Matrix products,",
        "the LSTMs and attention are counted (FlopCounterMode alone misses the fused LSTM",
        "and the CPU attention kernel: `cddm/model/cost.py`, checked against a hand count);",
        "element-wise work is not.",
        "",
        "| component | ours H=256 params | paper | ours H=256 FLOPs | paper | "
        "ours H=16 params | paper | ours H=16 FLOPs | paper |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| encoder | {m256['encoder_params']:,} | {p256['encoder_params']:,.0f} | "
        f"{m256['encoder_flops']:,} | {p256['encoder_flops']:,.0f} | "
        f"{m16['encoder_params']:,} | {p16['encoder_params']:,.0f} | "
        f"{m16['encoder_flops']:,} | {p16['encoder_flops']:,.0f} |",
        f"| decoder | {m256['decoder_params']:,} | {p256['decoder_params']:,.0f} | "
        f"{m256['decoder_flops_per_step']:,} | {p256['decoder_flops']:,.0f} | "
        f"{m16['decoder_params']:,} | {p16['decoder_params']:,.0f} | "
        f"{m16['decoder_flops_per_step']:,} | {p16['decoder_flops']:,.0f} |",
        "",
        f"Decoder compression H=256 -> H=16: {ratio:.0f}x parameters, "
        f"{m256['decoder_flops_per_step'] / m16['decoder_flops_per_step']:.0f}x FLOPs per step "
        "(paper: 161x / 79x; the paper's 9,043K counts MID's feed-forward 4H and a layer MID "
        "registers but never runs; we follow the stated feed-forward 2H and count what runs).",
    ]


def _latency_wall(lat: dict[str, Any]) -> str:
    if "wall_s" not in lat:
        return "wall time not recorded (a run from before the script recorded it)"
    return f"wall time {lat['wall_s']:.0f} s, load average {lat['load_average_end']:.2f} at the end"


def _latency_section(results_root: Path) -> list[str]:
    """scripts/bench_latency.py: the model alone on this CPU."""
    lat = _load(results_root / "bench_latency.json")
    if lat is None:
        return []
    lines = [
        "",
        "## Model latency on this CPU",
        "",
        f"`python scripts/bench_latency.py` ({lat['machine']}, {lat['threads']} threads): "
        "one agent with 5 neighbours, N = 20 samples, encoder once + K denoiser steps; "
        f"median of {lat['repeats']} runs; {_latency_wall(lat)}.",
        "",
        "| H | precision | K | median ms | p90 ms |",
        "|---|---|---|---|---|",
    ]
    for r in lat["rows"]:
        lines.append(
            f"| {r['hidden']} | {r['precision']} | {r['steps']} | "
            f"{r['median_ms']:.2f} | {r['p90_ms']:.2f} |"
        )
    return lines


def write_results(results_root: Path, out: Path) -> Path:
    """Write the results page (and its figures beside it) from ``results_root``."""
    cpu = results_root / "cpu"
    out.parent.mkdir(parents=True, exist_ok=True)  # the figures go beside it
    idx = ResultIndex.open(cpu)
    lines = _header(_load(cpu / "machine.json") or {})
    lines += _pretrained_table(idx)
    lines += _pretrained_average(idx)
    lines += _baseline_target(idx)
    lines += _budget_note(cpu)
    lines += _eth_note()
    lines += _joint_table(idx)
    lines += _training_runs(idx)
    lines += _val_curves(cpu, out.parent)
    lines += _ema_section(cpu)
    lines += _teacher_trend(cpu)
    lines += _precision_section(cpu)
    lines += _cost_section()
    lines += distill_section(results_root, out.parent)
    lines += _latency_section(results_root)
    lines += training_speed_section(results_root)
    lines += full_runs_section(results_root)
    lines += full_cost_section(results_root)
    lines += sweep_section(results_root)
    lines += full_spread_section(results_root)
    lines += fit_section(results_root)
    lines += full_test_section(results_root, out.parent)
    lines += full_extras_section(results_root)
    lines += round_schedule_section(results_root / "full" / "round_schedule")
    lines += round_length_section(results_root / "full" / "round_length")
    lines += nuscenes_section(results_root, out.parent)
    out.write_text("\n".join(spaced(lines)) + "\n")
    return out


def spaced(lines: list[str]) -> list[str]:
    """The page's lines with a blank line before every heading and no runs of blank lines
    (sections are joined as they come, and some do not start or end with one)."""
    out: list[str] = []
    fenced = False  # inside a code block a "#" is not a heading
    for line in lines:
        if line.startswith("```"):
            fenced = not fenced
        if not fenced and line.startswith("#") and out and out[-1] != "":
            out.append("")
        if not fenced and line == "" and out and out[-1] == "":
            continue  # one blank line between blocks is enough
        out.append(line)
    return out
