"""The distillation part of ``docs/results.md``: Table III layout, Table V
ablations, Table VI best-of-N, target variants, lambda sweep, the headline
ratio and the Figure 4 plot. Every evaluation result is found through the
results manifest (:class:`tools.report.index.ResultIndex`)."""

from __future__ import annotations

import json
import statistics
from itertools import pairwise
from pathlib import Path
from typing import Any

from cddm.data.ethucy import SCENES
from cddm.model.cost import cost_report
from cddm.training.distill import PRESETS
from tools.report.index import ResultIndex, Summary
from tools.report.markdown import machine_text, table_head
from tools.report.paper_numbers import PAPER_STEPS, paper_value, save_figure, steps_axis

METHODS = ("Baseline", "DDIM", "PD", "CDDM")
RUN_OF = {"PD": "pd-exact", "CDDM": "cpd-exact"}  # Table III's distilled methods: their runs
PAPER_TABLE_V = {  # ablation -> (ADE, FDE) on ETH, H=16, K=4
    "no-collab-accel": (0.49, 0.78),
    "no-collab-compress": (0.76, 0.81),
    "no-data-reg": (0.52, 0.73),
    "no-init": (0.60, 0.76),
    "full": (0.46, 0.69),
}
PAPER_TABLE_VI = {  # N -> ((ADE, FDE) at K=4, (ADE, FDE) at K=2)
    1: ((1.43, 2.82), (1.24, 2.37)),
    5: ((0.71, 1.28), (0.71, 1.26)),
    10: ((0.58, 0.94), (0.59, 0.98)),
    20: ((0.46, 0.69), (0.49, 0.74)),
    40: ((0.42, 0.52), (0.43, 0.56)),
}
Cell = tuple[Summary, Summary] | None


def _load(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def _train_summary(idx: ResultIndex, scene: str, run: str) -> Path:
    """Where scripts/run_distill_cpu.sh keeps a distillation run's training summary."""
    return idx.cpu / scene / "distill" / f"{run}-train.json"


def lookup(idx: ResultIndex, scene: str, method: str, k: int, split: str = "test") -> Cell:
    """(ADE summary, FDE summary) of one Table III cell of ours, or None.

    Baseline: the pretrained H=256 model at K=128, below that the accelerated
    teachers of the CPD run. DDIM (and every method at K=128): the pretrained
    H=16 model, evaluated by the pretraining benchmark or the ``ddim`` run.
    ``split="val"``: the H=16 cells that scripts/run_distill_cpu.sh also
    evaluates on the validation split (DDIM at 128, 4 and 2; PD and CDDM at 4, 2).
    """
    if method == "Baseline":
        run = "pretrain" if k == 128 else "cpd-exact"
        return idx.metric(run, scene, k, role="teacher", split=split)
    if k == 128 or method == "DDIM":
        pretrained = idx.metric("pretrain", scene, k, split=split)
        return pretrained or idx.metric("ddim", scene, k, split=split)
    return idx.metric(RUN_OF[method], scene, k, split=split)


def _val_section(idx: ResultIndex, have: list[str]) -> list[str]:
    """Table III's H=16 rows at K = 4 and 2 on the validation split, beside test."""
    methods = ("DDIM", "PD", "CDDM")
    keys = [("DDIM", 128)] + [(m, k) for k in (4, 2) for m in methods]
    lines = [
        "",
        "### The same H=16 methods on the validation split",
        "",
        "Validation = the val files of the scenes the model trained on (in-distribution); "
        "test = the held-out scene. Nothing is chosen from either table. DDIM at K=128 on "
        "val is the pretrained model's reference.",
        "",
        "| scene | split | " + " | ".join(f"{m} K={k}" for m, k in keys) + " |",
        "|---|---|" + "---|" * len(keys),
    ]
    rows = [*have, "average"] if len(have) == len(SCENES) else have
    for s in rows:
        for split in ("val", "test"):
            cells = [_pair(idx, "avg" if s == "average" else s, m, k, split) for m, k in keys]
            lines.append(
                f"| {s} | {split} | "
                + " | ".join("–" if c is None else f"{c[0]:.3f} / {c[1]:.3f}" for c in cells)
                + " |"
            )
    lines.append("")
    for split in ("val", "test"):
        for k in (4, 2):
            wins = []
            for s in have:
                c, p, d = (_pair(idx, s, m, k, split) for m in methods[::-1])
                if c is None or p is None or d is None:
                    continue
                best = all(c[i] < o[i] for o in (p, d) for i in (0, 1))
                wins.append(f"{s} {'yes' if best else 'no'}")
            if wins:
                lines.append(
                    f"- {split}, K={k}: CDDM ahead of both PD and DDIM on ADE and FDE: "
                    + ", ".join(wins)
                    + "."
                )
    return lines


def _iterations(idx: ResultIndex, scene: str, run: str) -> int | None:
    train = _load(_train_summary(idx, scene, run))
    return None if train is None else int(train["config"]["iterations"])


def _budget_section(idx: ResultIndex) -> list[str]:
    """ETH: CPD (same teacher chain) and PD at the preset's iterations and at more."""
    preset = PRESETS["cpu"].iterations
    runs = sorted(r for r in idx.runs("eth") if (_iterations(idx, "eth", r) or preset) > preset)
    if not runs:
        return []
    lines = [
        "",
        "### Budget: iterations per round (ETH)",
        "",
        "The `-it` runs train 4x the preset's iterations per round; the CPD one reuses the "
        "preset run's accelerated teachers, so only the student's budget changes.",
        "",
        "| run | iterations per round | test K=4 | test K=2 | val K=4 | val K=2 |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("cpd-exact", "pd-exact", *runs):
        it = _iterations(idx, "eth", name)
        cells = [
            _fmt(idx.metric(name, "eth", k, split=split))
            for split in ("test", "val")
            for k in (4, 2)
        ]
        lines.append(f"| {name} | {'–' if it is None else it} | " + " | ".join(cells) + " |")
    return lines


def _spread_section(idx: ResultIndex) -> list[str]:
    """scripts/sample_spread.py: best-of-N errors beside how far the samples scatter."""
    sp = _load(idx.cpu / "eth" / "distill" / "spread.json")
    if sp is None:
        return []
    title = f"### Sample spread ({sp['scene']} {sp['split']}, `python scripts/sample_spread.py`)"
    return ["", *spread_lines(sp, title, "The `cpu` preset's checkpoints")]


def full_spread_section(results_root: Path) -> list[str]:
    """The same diagnostic on the `full` preset's runs, one table per scene and split."""
    lines: list[str] = []
    for path in sorted((results_root / "full").glob("*/spread-*.json")):
        sp = json.loads(path.read_text())
        cmd = f"python scripts/sample_spread.py --layout full --scene {sp['scene']}"
        title = f"### Sample spread ({sp['scene']} {sp['split']}, `{cmd}`)"
        where = (
            f"The `full` preset's runs of `runs/full/{sp['scene']}` (the lambda rows are the "
            "val sweep's students, the chain row the co-distilled chain's own)"
        )
        lines += ["", *spread_lines(sp, title, where)]
    return lines


def spread_lines(sp: dict[str, Any], title: str, where: str) -> list[str]:
    """A spread file's table and, per K and lambda series, whether the spread falls."""
    lines = [
        title,
        "",
        f"{where}; one seed, {sp['windows_evaluated']:,} of "
        f"{sp['windows_total']:,} windows, N = {sp['num_samples']}; "
        f"{sum(r.get('seconds', 0.0) for r in sp['rows']) / 60:.1f} min of sampling in all "
        f"(under load from other runs) on {machine_text(sp.get('machine'))}. Mean ADE is over "
        "all samples (not the best); the "
        "endpoint spread is the RMS distance of the sampled endpoints from their mean. "
        "It tests whether the data term (whose minimiser is the posterior mean) "
        "narrows the few-step student's samples.",
        "",
        "| model | K | minADE / minFDE | mean ADE | endpoint spread (m) |",
        "|---|---|---|---|---|",
    ]
    for r in sp["rows"]:
        lines.append(
            f"| {r['label']} | {r['steps']} | {r['min_ade']:.3f} / {r['min_fde']:.3f} | "
            f"{r['mean_ade']:.3f} | {r['endpoint_spread']:.3f} |"
        )
    lines.append("")
    series = sorted(
        {r["label"].split(" lambda=")[0] for r in sp["rows"] if " lambda=" in r["label"]}
    )
    for k in sorted({r["steps"] for r in sp["rows"]}, reverse=True):
        for name in series:
            lam = sorted(
                (float(r["label"].split("=")[1]), r)
                for r in sp["rows"]
                if r["steps"] == k and r["label"].startswith(f"{name} lambda=")
            )
            if len(lam) < 2:
                continue
            spread = [r["endpoint_spread"] for _, r in lam]
            fde = [r["min_fde"] for _, r in lam]
            narrows = all(b < a for a, b in pairwise(spread))
            worse = all(b > a for a, b in pairwise(fde))
            lines.append(
                f"- {name}, K={k}, lambda "
                + ", ".join(f"{v:g}" for v, _ in lam)
                + ": spread "
                + ", ".join(f"{v:.3f}" for v in spread)
                + f" ({'falls with lambda' if narrows else 'not monotone'}); minFDE "
                + ", ".join(f"{v:.3f}" for v in fde)
                + f" ({'rises with lambda' if worse else 'not monotone'})."
            )
    return lines


def _fmt(cell: Any) -> str:
    if cell is None:
        return "–"
    a, f = cell
    return f"{a['mean']:.3f} / {f['mean']:.3f}"


def _paper(scene: str, method: str, k: int) -> str:
    v = paper_value(scene, method, k)
    return "–" if v is None else f"{v[0]:.2f} / {v[1]:.2f}"


def _avg(idx: ResultIndex, method: str, k: int, split: str = "test") -> tuple[float, float] | None:
    cells = [lookup(idx, s, method, k, split) for s in SCENES]
    if any(c is None for c in cells):
        return None
    return (
        statistics.fmean(c[0]["mean"] for c in cells if c),
        statistics.fmean(c[1]["mean"] for c in cells if c),
    )


def _pair(
    idx: ResultIndex, scene: str, method: str, k: int, split: str = "test"
) -> tuple[float, float] | None:
    """Mean (ADE, FDE) of one cell, or of the five-scene average for scene 'avg'."""
    if scene == "avg":
        return _avg(idx, method, k, split)
    cell = lookup(idx, scene, method, k, split)
    return None if cell is None else (cell[0]["mean"], cell[1]["mean"])


def _verdict(idx: ResultIndex, have: list[str]) -> list[str]:
    """Says plainly, per scene and K, whether CDDM beats PD and DDIM (ADE and FDE)."""
    out = []
    for s in have + (["avg"] if len(have) == len(SCENES) else []):
        for k in (4, 2):
            cells = {m: _pair(idx, s, m, k) for m in ("CDDM", "PD", "DDIM")}
            c = cells["CDDM"]
            if c is None:
                continue
            parts = []
            for m in ("PD", "DDIM"):
                o = cells[m]
                if o is None:
                    parts.append(f"{m} not run")
                    continue
                da, df = c[0] - o[0], c[1] - o[1]
                word = (
                    "ahead of"
                    if da < 0 and df < 0
                    else ("behind" if da > 0 and df > 0 else "mixed against")
                )
                parts.append(f"{word} {m} ({da:+.3f} / {df:+.3f} m)")
            out.append(f"- {s}, K={k}: CDDM is " + "; ".join(parts) + ".")
    return out


def _target_check(idx: ResultIndex) -> list[str]:
    """The distillation target on the five-scene test average, each part met or not."""
    b = _avg(idx, "Baseline", 128)
    out = []
    for k in (4, 2):
        c = _avg(idx, "CDDM", k)
        paper = paper_value("avg", "CDDM", k)
        if c is None or b is None or paper is None:
            out.append(f"- Target at K={k}: not checkable yet (five-scene average incomplete).")
            continue
        others = {m: _avg(idx, m, k) for m in ("PD", "DDIM")}
        parts = [
            f"at or below the paper's CDDM row {paper[0]:.2f} / {paper[1]:.2f}: "
            + ("met" if c[0] <= paper[0] and c[1] <= paper[1] else "NOT met"),
            f"within 5% of our H=256 128-step {b[0]:.3f} / {b[1]:.3f} "
            f"({c[0] / b[0] - 1:+.0%} / {c[1] / b[1] - 1:+.0%}): "
            + ("met" if c[0] <= 1.05 * b[0] and c[1] <= 1.05 * b[1] else "NOT met"),
        ]
        for m, o in others.items():
            ok = o is not None and c[0] < o[0] and c[1] < o[1]
            parts.append(f"ahead of {m}: " + ("met" if ok else "NOT met"))
        out.append(
            f"- Target at K={k}, five-scene average {c[0]:.3f} / {c[1]:.3f}: "
            + "; ".join(parts)
            + "."
        )
    return out


def _tried(idx: ResultIndex) -> list[str]:
    """What else was run on ETH to look for CDDM's edge, each at K = 4 / 2 (test)."""
    runs = (
        ("the paper's target as written", "cpd-paper"),
        ("lambda = 0.25", "cpd-exact-lam0.25"),
        ("lambda = 0.75", "cpd-exact-lam0.75"),
        ("4x iterations per round", "cpd-exact-it480"),
        ("PD with 4x iterations", "pd-exact-it480"),
    )
    parts = []
    for label, name in runs:
        cells = [idx.metric(name, "eth", k) for k in (4, 2)]
        if all(c is None for c in cells):
            continue
        parts.append(f"{label} {_fmt(cells[0])} at K=4, {_fmt(cells[1])} at K=2")
    if not parts:
        return []
    return [
        "- Also tried on ETH (test, sections below; nothing was chosen from them): "
        + "; ".join(parts)
        + ". The sample-spread check below links the data term to narrower samples."
    ]


def _plot_fig4(idx: ResultIndex, scene: str, png: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    drawn = False
    for i, (ax, name) in enumerate(zip(axes, ("minADE20", "minFDE20"), strict=True)):
        for method, style in zip(METHODS, ("k--", "o-", "s-", "D-"), strict=True):
            pts = [(k, p[i]) for k in PAPER_STEPS if (p := _pair(idx, scene, method, k))]
            if not pts:
                continue
            ks, vals = [k for k, _ in pts], [v for _, v in pts]
            label = "Baseline H=256 (PD)" if method == "Baseline" else f"{method} H=16"
            ax.plot(ks, vals, style, label=label, ms=4)
            drawn = True
        steps_axis(ax, f"{name} (m)")
    where = "five-scene average" if scene == "avg" else scene
    fig.suptitle(f"{where}: accuracy against sampling steps (cf. the paper's Figure 4)")
    return save_figure(fig, png, drawn)


def _run_seconds(path: Path, train_windows: int | None) -> str:
    s = _load(path)
    if s is None:
        return "–"
    secs = sum(r["seconds"] for r in s["rounds"])
    cfg = s["config"]
    per_round = cfg["iterations"] * cfg["batch_size"]
    epochs = f" ({per_round / train_windows:.2f} epochs)" if train_windows else ""
    return (
        f"{len(s['rounds'])} round{'s' if len(s['rounds']) != 1 else ''} x "
        f"{cfg['iterations']} iterations of batch "
        f"{cfg['batch_size']}{epochs}, {secs / 60:.1f} min"
    )


def _scenes_with_distillation(idx: ResultIndex) -> list[str]:
    """Scenes with any result besides the pretraining benchmark's."""
    return [s for s in SCENES if any(r != "pretrain" for r in idx.runs(s))]


def _table_iii(idx: ResultIndex, have: list[str]) -> list[str]:
    """Ours beside the paper, per scene, method and K."""
    lines = [
        "Ours: the `cpu` preset (`scripts/run_distill_cpu.sh`), CPD with the exact target",
        "(`--target exact`), lambda = 0.5; PD is the usual Salimans & Ho method on the H=16",
        "model (lambda = 0, exact target); DDIM is the pretrained H=16 model at fewer steps.",
        "Baseline = our H=256 model, DDIM at 128 steps and below that the accelerated",
        "teachers of the CPD run (PD on the large model). Cells: mean over 3 seeds,",
        "minADE20 / minFDE20 (m); H=16 on up to 512 test windows per scene, H=256 on 128.",
        "",
        *table_head(["scene", "method"], PAPER_STEPS),
    ]
    for s in SCENES:
        if s not in have:
            lines.append(f"| {s} | not run yet | " + " | ".join("–" for _ in PAPER_STEPS) + " |")
            continue
        for m in METHODS:
            lines.append(
                f"| {s} | ours {m} | "
                + " | ".join(_fmt(lookup(idx, s, m, k)) for k in PAPER_STEPS)
                + " |"
            )
            lines.append(
                f"| {s} | paper {m} | " + " | ".join(_paper(s, m, k) for k in PAPER_STEPS) + " |"
            )
    return lines


def _average_table(idx: ResultIndex) -> list[str]:
    lines = [
        "",
        "Five-scene average:",
        "",
        *table_head(["method"], PAPER_STEPS),
    ]
    for m in METHODS:
        cells = []
        for k in PAPER_STEPS:
            v = _avg(idx, m, k)
            cells.append("incomplete" if v is None else f"{v[0]:.3f} / {v[1]:.3f}")
        lines.append(f"| ours {m} | " + " | ".join(cells) + " |")
        lines.append(
            f"| paper {m} | " + " | ".join(_paper("avg", m, k) for k in PAPER_STEPS) + " |"
        )
    return lines


def _headline(idx: ResultIndex, have: list[str]) -> list[str]:
    """CDDM's accuracy relative to our baseline, the verdicts, the target and the sizes."""
    cost = cost_report([256, 16])["models"]
    enc = cost["16"]["encoder_params"]
    dec256, dec16 = cost["256"]["decoder_params"], cost["16"]["decoder_params"]
    lines = [
        "",
        "### Headline",
        "",
        "(The paper's abstract states 96.2% / 95.5% for its 4-step CDDM; its Table III gives",
        "the ratios set beside ours below.)",
        "",
    ]
    for s in have + (["avg"] if len(have) == len(SCENES) else []):
        b = _pair(idx, s, "Baseline", 128)
        for k in (4, 2):
            v = _pair(idx, s, "CDDM", k)
            if b is None or v is None:
                continue
            pb, pv = paper_value(s, "Baseline", 128), paper_value(s, "CDDM", k)
            theirs = (
                f"the paper's table, the same ratio: {pb[0] / pv[0]:.1%} / {pb[1] / pv[1]:.1%}"
                if pb is not None and pv is not None
                else "the paper has no such cell"
            )
            lines.append(
                f"- {s}, CDDM H=16 K={k}: {v[0]:.3f} / {v[1]:.3f} m, i.e. accuracy "
                f"{b[0] / v[0]:.1%} (ADE) / {b[1] / v[1]:.1%} (FDE) of our H=256 "
                f"128-step baseline ({b[0]:.3f} / {b[1]:.3f}); {theirs}."
            )
    lines += _verdict(idx, have)
    lines += _target_check(idx)
    lines += _tried(idx)
    lines.append(
        f"- Parameters: H=16 student {enc + dec16:,} ({enc:,} encoder + {dec16:,} "
        f"decoder) vs H=256 {enc + dec256:,}; decoder compression {dec256 / dec16:.0f}x "
        "(paper 161x, whose 9,043K decoder count includes MID's feed-forward 4H and a "
        "registered-but-unused layer; we count what runs)."
    )
    return lines


def _figures(idx: ResultIndex, have: list[str], docs: Path) -> list[str]:
    """Figure 4: accuracy against K on ETH, and on the average once all scenes ran."""
    lines = []
    if _plot_fig4(idx, "eth", docs / "fig4_eth_steps.png"):
        lines += ["", "![accuracy vs steps on ETH](fig4_eth_steps.png)"]
    if len(have) == len(SCENES) and _plot_fig4(idx, "avg", docs / "fig4_avg_steps.png"):
        lines += ["", "![accuracy vs steps, five-scene average](fig4_avg_steps.png)"]
    return lines


def _table_v(idx: ResultIndex) -> list[str]:
    """The ablations on ETH, each an ``abl-<name>`` run evaluated at K=4."""
    lines = [
        "",
        "### Ablations on ETH (Table V; H=16, K=4)",
        "",
        "| variant | ours ADE / FDE | paper |",
        "|---|---|---|",
    ]
    for key, label in (
        ("no-collab-accel", "without collaborative acceleration (PD on H=16, lambda 0.5)"),
        (
            "no-collab-compress",
            "without collaborative compression (one round from the 8-step H=256 teacher)",
        ),
        ("no-data-reg", "without data regularisation (lambda = 0)"),
        (
            "no-init",
            "without weight initialisation (random init, one round from the 8-step teacher)",
        ),
    ):
        cell = idx.metric(f"abl-{key}", "eth", 4)
        p = PAPER_TABLE_V[key]
        lines.append(f"| {label} | {_fmt(cell)} | {p[0]:.2f} / {p[1]:.2f} |")
    lines.append(f"| CDDM (all components) | {_fmt(lookup(idx, 'eth', 'CDDM', 4))} | 0.46 / 0.69 |")
    return lines


def _table_vi(idx: ResultIndex) -> list[str]:
    """Best-of-N on ETH: the CPD run's K = 4 and 2 students sampled N times."""
    lines = [
        "",
        "### Best-of-N on ETH (Table VI)",
        "",
        "| N | ours K=4 | paper K=4 | ours K=2 | paper K=2 |",
        "|---|---|---|---|---|",
    ]
    for n in (1, 5, 10, 20, 40):
        cells = []
        for i, k in enumerate((4, 2)):
            p = PAPER_TABLE_VI[n][i]
            cells += [
                _fmt(idx.metric("cpd-exact", "eth", k, num_samples=n)),
                f"{p[0]:.2f} / {p[1]:.2f}",
            ]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def _target_variants(idx: ResultIndex) -> list[str]:
    lines = [
        "",
        "### Distillation target: exact vs the paper's lines (ETH)",
        "",
        "`exact`: one standard student DDIM step from t lands on the teacher's two-step "
        "point (student called at t). `paper`: Algorithm 1 as written (student called with "
        "the label t'' and read with its coefficients, so its x0 estimate equals the "
        'teacher\'s second x0 estimate; sampled with `convention="paper"`); its last step '
        "(t'' = 0) divides by sigma = 0 and uses the exact target. The paper variant here "
        "reuses the exact run's accelerated teachers.",
        "",
        *table_head(["target"], PAPER_STEPS[1:]),
    ]
    for name, label in (("cpd-exact", "exact"), ("cpd-paper", "paper")):
        lines.append(
            f"| {label} | "
            + " | ".join(_fmt(idx.metric(name, "eth", k)) for k in PAPER_STEPS[1:])
            + " |"
        )
    return lines


def _lambda_sweep(idx: ResultIndex) -> list[str]:
    lines = [
        "",
        "### lambda sweep (ETH, exact target, same teacher chain)",
        "",
        "| lambda | K=4 | K=2 |",
        "|---|---|---|",
    ]
    for lam, name in (
        ("0", "abl-no-data-reg"),
        ("0.25", "cpd-exact-lam0.25"),
        ("0.5", "cpd-exact"),
        ("0.75", "cpd-exact-lam0.75"),
    ):
        lines.append(
            f"| {lam} | " + " | ".join(_fmt(idx.metric(name, "eth", k)) for k in (4, 2)) + " |"
        )
    return lines


def _runs_table(idx: ResultIndex, have: list[str]) -> list[str]:
    """Budget and wall time of every distillation run with a training summary."""
    lines = [
        "",
        "### Distillation runs",
        "",
        "Preset `cpu`; epochs = iterations x batch / the scene's train windows, per round;",
        "wall time summed over rounds (training and the per-round val check), two to four",
        "runs at a time on a 2-core machine of the earlier sessions (its model not recorded),",
        "one torch thread each (so wall times overstate the cost of one run alone).",
        "",
        "| scene | run | budget and wall time |",
        "|---|---|---|",
    ]
    for s in have:
        card = _load(idx.cpu / s / "teacher_card.json")
        train = card["data"]["train_windows"] if card else None
        summaries = [(_train_summary(idx, s, r), r) for r in idx.runs(s)]
        for path, run in sorted((p, r) for p, r in summaries if p.is_file()):
            lines.append(f"| {s} | {run} | {_run_seconds(path, train)} |")
    return lines


def distill_section(results_root: Path, docs: Path) -> list[str]:
    """The page's distillation part, top to bottom; figures are written to ``docs``."""
    idx = ResultIndex.open(results_root / "cpu")
    have = _scenes_with_distillation(idx)
    lines = ["", "## Distillation: CPD vs PD vs DDIM (issue 3, Table III layout)", ""]
    if not have:
        return [*lines, "No distillation run yet."]
    lines += _table_iii(idx, have)
    lines += _average_table(idx)
    lines += _headline(idx, have)
    lines += _val_section(idx, have)
    lines += _figures(idx, have, docs)
    lines += _table_v(idx)
    lines += _table_vi(idx)
    lines += _target_variants(idx)
    lines += _lambda_sweep(idx)
    lines += _budget_section(idx)
    lines += _spread_section(idx)
    lines += _runs_table(idx, have)
    return lines
