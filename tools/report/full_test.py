"""The paper-budget models on the **test** split (issue 11): Table III's layout for the
five leave-one-out scenes and their average, each of the issue's targets marked met or
NOT met, and accuracy against steps beside the paper's Figure 4.

Read from ``results/full/<scene>/test/`` as ``scripts/run_full_test.sh`` writes it:
``baseline-k128.json`` (the H=256 teacher at 128 steps), ``ddim.json`` (the pretrained
H=16 student at K = 4 and 2), ``pd-k<K>.json`` and ``cddm-k<K>.json`` (every round's
student of PD and of the configuration chosen on val, each at its own K)."""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cddm.data.ethucy import SCENES
from cddm.eval.paired import (
    Paired,
    WindowErrors,
    load_window_errors,
    mean_of_independent,
    paired_difference,
    windows_path,
)
from tools.report.markdown import machine_text
from tools.report.paper_numbers import (
    MID_ETH_SCALE,
    PAPER_STEPS,
    ours_vs_paper_figure,
    paper_avg_eth_unscaled,
    paper_value,
)

METHODS = (("baseline", "Baseline"), ("ddim", "DDIM"), ("pd", "PD"), ("cddm", "CDDM"))
# the targets, five-scene test averages (minADE20, minFDE20 at most)
TEACHER_TARGET = (0.26, 0.46)
CDDM_TARGETS = {4: (0.27, 0.47), 2: (0.28, 0.49)}
RETENTION_K, RETENTION_TARGET = 2, (0.95, 0.92)  # teacher / CDDM, ADE and FDE at least
Pair = tuple[float, float]


def stage_result(test: Path, run: str, k: int) -> dict[str, Any] | None:
    """The result of ``run`` at K in a test stage's directory (``<run>-k<K>.json``, or
    ``<run>.json`` holding several K), or None: not run yet."""
    for name in (f"{run}-k{k}.json", f"{run}.json"):
        path = test / name
        if path.is_file():
            res = json.loads(path.read_text())
            if str(k) in res["results"]:
                return res
    return None


def stage_windows(test: Path, run: str, k: int) -> WindowErrors | None:
    """The per-window errors beside :func:`stage_result`'s file, where they were kept."""
    for name in (f"{run}-k{k}.json", f"{run}.json"):
        path = windows_path(test / name)
        if (test / name).is_file() and path.is_file():
            errors = load_window_errors(path)
            if errors.seeds(k):
                return errors
    return None


def paired(test: Path, run: str, other: str, k: int) -> tuple[Paired, Paired] | None:
    """``run`` minus ``other`` at K, minADE and minFDE, paired over the same windows and
    seeds (None where either kept no per-window errors)."""
    a, b = stage_windows(test, run, k), stage_windows(test, other, k)
    if a is None or b is None:
        return None
    return paired_difference(a, k, b, k, "min_ade"), paired_difference(a, k, b, k, "min_fde")


def paired_text(d: tuple[Paired, Paired]) -> str:
    """``-0.012 ± 0.004 / +0.020 ± 0.009 m`` (a difference and its standard error)."""
    return " / ".join(f"{p.difference:+.3f} ± {p.se:.3f}" for p in d) + " m"


def _paired_avg(root: Path, run: str, other: str, k: int) -> tuple[Paired, Paired] | None:
    """:func:`paired` averaged over the five scenes (its standard error: of a mean of
    five independent differences), where every scene kept per-window errors."""
    per_scene = [paired(root / s / "test", run, other, k) for s in SCENES]
    if any(d is None for d in per_scene):
        return None
    ade, fde = (mean_of_independent([d[i] for d in per_scene if d is not None]) for i in (0, 1))
    return ade, fde


def _on_teacher_windows(root: Path, run: str, k: int) -> Pair | None:
    """The five-scene average of ``run`` at K over only the windows the teacher's baseline
    sampled (its fixed subset), each window's error the mean over ``run``'s seeds: what
    the retention compares like for like. None until every scene has both per-window
    errors."""
    cells = []
    for s in SCENES:
        test = root / s / "test"
        base, got = stage_windows(test, "baseline", 128), stage_windows(test, run, k)
        if base is None or got is None:
            return None
        keep = torch.from_numpy(np.isin(got.windows, base.windows))
        if int(keep.sum()) != len(base.windows):
            return None  # the baseline sampled a window the run did not
        cells.append(
            tuple(
                float(
                    torch.stack([got.errors[(k, sd, m)] for sd in got.seeds(k)])
                    .mean(0)[keep]
                    .mean()
                )
                for m in ("min_ade", "min_fde")
            )
        )
    return statistics.fmean(c[0] for c in cells), statistics.fmean(c[1] for c in cells)


def _pair(root: Path, scene: str, run: str, k: int) -> Pair | None:
    """Mean (minADE, minFDE) of one cell; ``scene="avg"``: the five-scene average, when
    all five have it."""
    if scene == "avg":
        cells = [_pair(root, s, run, k) for s in SCENES]
        if any(c is None for c in cells):
            return None
        return (
            statistics.fmean(c[0] for c in cells if c is not None),
            statistics.fmean(c[1] for c in cells if c is not None),
        )
    res = stage_result(root / scene / "test", run, k)
    if res is None:
        return None
    r = res["results"][str(k)]
    return r["min_ade"]["mean"], r["min_fde"]["mean"]


def _window_se(root: Path, scene: str, run: str, k: int) -> Pair | None:
    """The standard error over the windows of :func:`_pair`'s cell (the average's: of a
    mean of five independent scenes), where every result records it."""
    if scene == "avg":
        cells = [_window_se(root, s, run, k) for s in SCENES]
        if any(c is None for c in cells):
            return None
        return (
            sum(c[0] ** 2 for c in cells if c is not None) ** 0.5 / len(cells),
            sum(c[1] ** 2 for c in cells if c is not None) ** 0.5 / len(cells),
        )
    res = stage_result(root / scene / "test", run, k)
    if res is None or "window_se" not in res["results"][str(k)]["min_ade"]:
        return None
    r = res["results"][str(k)]
    return r["min_ade"]["window_se"], r["min_fde"]["window_se"]


def _fmt(v: Pair | None) -> str:
    return "–" if v is None else f"{v[0]:.3f} / {v[1]:.3f}"


def _fmt_paper(v: Pair | None) -> str:  # published to two decimals
    return "–" if v is None else f"{v[0]:.2f} / {v[1]:.2f}"


def _at_most(v: Pair | None, goal: Pair, se: Pair | None = None) -> str:
    head = f"<= {goal[0]:.2f} / {goal[1]:.2f}"
    if v is None:
        return f"{head}: not measured yet"
    ok = v[0] <= goal[0] and v[1] <= goal[1]
    spread = "" if se is None else f" (± {se[0]:.3f} / {se[1]:.3f} over the windows)"
    return f"{head}, ours {_fmt(v)}{spread}: {'met' if ok else 'NOT met'}"


def _targets(root: Path) -> list[str]:
    teacher = _pair(root, "avg", "baseline", 128)
    lines = ["", "Targets (five-scene test averages):", ""]
    se = _window_se(root, "avg", "baseline", 128)
    ran = sorted(
        {
            json.loads(path.read_text()).get("precision", "fp32")
            for path in (root / s / "test" / "baseline-k128.json" for s in SCENES)
            if path.is_file()
        }
    )
    sampled = f" (sampled in {' and '.join(ran)})" if ran else ""
    lines.append(f"- Teacher H=256 at 128 steps{sampled} {_at_most(teacher, TEACHER_TARGET, se)}.")
    unscaled = paper_avg_eth_unscaled("Baseline", 128, SCENES)
    if teacher is not None and unscaled is not None:
        lines.append(
            f"  Context, not the target: against the paper's Baseline average with only its "
            f"ETH row divided by {MID_ETH_SCALE} ({unscaled[0]:.3f} / {unscaled[1]:.3f} m; "
            f"the ETH note under issue 2), ours is {teacher[0] / unscaled[0] - 1:+.0%} / "
            f"{teacher[1] / unscaled[1] - 1:+.0%}."
        )
    for k, goal in CDDM_TARGETS.items():
        got, se = _pair(root, "avg", "cddm", k), _window_se(root, "avg", "cddm", k)
        lines.append(f"- CDDM H=16 at K={k} {_at_most(got, goal, se)}.")
    cddm = _pair(root, "avg", "cddm", RETENTION_K)
    head = (
        f"- Retention at K={RETENTION_K} (teacher / CDDM) >= {RETENTION_TARGET[0]:.0%} ADE "
        f"and >= {RETENTION_TARGET[1]:.0%} FDE"
    )
    if teacher is None or cddm is None:
        lines.append(f"{head}: not measured yet.")
    else:
        ret = (teacher[0] / cddm[0], teacher[1] / cddm[1])
        ok = ret[0] >= RETENTION_TARGET[0] and ret[1] >= RETENTION_TARGET[1]
        lines.append(f"{head}, ours {ret[0]:.1%} / {ret[1]:.1%}: {'met' if ok else 'NOT met'}.")
        same = _on_teacher_windows(root, "cddm", RETENTION_K)
        if same is not None:
            ret = (teacher[0] / same[0], teacher[1] / same[1])
            ok = ret[0] >= RETENTION_TARGET[0] and ret[1] >= RETENTION_TARGET[1]
            lines.append(
                f"  On the teacher's own windows only (CDDM {_fmt(same)} there, the mean over "
                f"its seeds): {ret[0]:.1%} / {ret[1]:.1%}: {'met' if ok else 'NOT met'}."
            )
    for k in CDDM_TARGETS:
        c = _pair(root, "avg", "cddm", k)
        others = {m: _pair(root, "avg", run, k) for run, m in METHODS[1:3]}
        if c is None or any(o is None for o in others.values()):
            lines.append(f"- CDDM ahead of PD and DDIM at K={k}: not measured yet.")
            continue
        parts, ok = [], True
        for m, o in others.items():
            assert o is not None
            ok &= c[0] < o[0] and c[1] < o[1]
            parts.append(f"{m} {_fmt(o)} ({c[0] - o[0]:+.3f} / {c[1] - o[1]:+.3f} m)")
        diffs = [(m, _paired_avg(root, "cddm", run, k)) for run, m in METHODS[1:3]]
        known = [f"{m} {paired_text(d)}" for m, d in diffs if d is not None]
        tail = ""
        if known:
            tail = "; paired over the same windows and seeds (five-scene mean difference ± "
            tail += "its standard error): " + ", ".join(known)
        lines.append(
            f"- CDDM {_fmt(c)} ahead of PD and DDIM at K={k} (both minADE and minFDE): "
            f"{'met' if ok else 'NOT met'}; against " + ", ".join(parts) + tail + "."
        )
    return lines


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def _time_and_machines(root: Path) -> list[str]:
    """Each method's sampling time over the scenes (the results' own per-K seconds,
    summed over restarts) and the machines the results say they ran on."""
    parts, machines, unrecorded = [], set(), []
    for run, method in METHODS:
        seconds, files = 0.0, 0
        for scene in SCENES:
            test = root / scene / "test"
            for path in sorted({*test.glob(f"{run}-k*.json"), *test.glob(f"{run}.json")}):
                res = json.loads(path.read_text())
                seconds += sum(r.get("seconds", 0.0) for r in res["results"].values())
                files += 1
                if res.get("machine"):
                    machines.add(machine_text(res["machine"]))
                else:
                    unrecorded.append(f"{scene} {method}")
        if files:
            parts.append(f"{method} {_hours(seconds)}")
    if not parts:
        return []
    where = sorted(machines)
    if unrecorded:  # evaluated before results recorded their machine
        where.append(f"not recorded by {', '.join(unrecorded)} (evaluated before results did)")
    return [
        "",
        f"Sampling time over the five scenes (each result's own seconds, summed over "
        f"restarts): {', '.join(parts)}; each job one of the queue's two at a time, one "
        f"torch thread each. Machines: {'; '.join(where)}.",
    ]


def _plot(root: Path, png: Path) -> bool:
    """The five-scene average against K, ours (solid) beside the paper's (dotted)."""

    def ours(run: str, k: int) -> Pair | None:
        return _pair(root, "avg", run, k)

    def paper(method: str, k: int) -> Pair | None:
        return paper_value("avg", method, k)

    title = "ETH-UCY five-scene test average, paper budget: accuracy against steps"
    return ours_vs_paper_figure(png, title, METHODS, ours, paper)


def full_test_section(results_root: Path, docs: Path | None = None) -> list[str]:
    """The section; with ``docs``, its figure is drawn there once the average exists."""
    root = results_root / "full"
    lines = [
        "",
        "### Paper-budget models on test (Table III layout)",
        "",
        "`scripts/run_full_test.sh`, once, after the val sweep chose CPD's configuration:",
        "the `full` preset's models of each leave-one-out scene on its held-out test scene.",
        "Baseline = the H=256 teacher at 128 steps (on a fixed subset of the test windows:",
        "the count is in the last column); DDIM = the pretrained H=16 student at fewer",
        "steps; PD and CDDM = every round's H=16 student at its own K. minADE20 / minFDE20",
        "in metres, mean over the sampling seeds; no rescaling. The baseline needs nothing",
        "of the val choice, so each scene's runs as soon as its teacher is trained",
        "(`STAGE=baseline scripts/run_full_test.sh`, the queue's `baseline-<scene>`); the",
        "rest once, with the chosen configuration.",
    ]
    rows = [
        "",
        "| scene | method | " + " | ".join(f"K={k}" for k in PAPER_STEPS) + " | windows |",
        "|---|---|" + "---|" * len(PAPER_STEPS) + "---|",
    ]
    measured = False
    for scene in (*SCENES, "avg"):
        label = "average" if scene == "avg" else scene
        for run, method in METHODS:
            cells = [_pair(root, scene, run, k) for k in PAPER_STEPS]
            measured |= any(c is not None for c in cells)
            windows = "–"
            if scene != "avg":
                res = next(
                    (r for k in PAPER_STEPS if (r := stage_result(root / scene / "test", run, k))),
                    None,
                )
                if res is not None:
                    windows = f"{res['windows_evaluated']:,} of {res['windows_total']:,}"
            ours = " | ".join(_fmt(c) for c in cells)
            paper = " | ".join(_fmt_paper(paper_value(scene, method, k)) for k in PAPER_STEPS)
            rows.append(f"| {label} | ours {method} | {ours} | {windows} |")
            rows.append(f"| {label} | paper {method} | {paper} | |")
    lines += (
        rows
        if measured
        else [
            "",
            "No pedestrian (ETH-UCY) paper-budget model has been evaluated on test yet (the "
            'vehicles\' are in "nuScenes vehicles" below).',
        ]
    )
    if measured:
        lines += _time_and_machines(root)
    lines += _targets(root)
    if docs is not None and _plot(root, docs / "full_test_steps.png"):
        lines += ["", "![Paper budget: accuracy against steps](full_test_steps.png)"]
    return lines
