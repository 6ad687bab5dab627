"""The nuScenes part of ``docs/results.md`` (issue 14): the benchmark's windows, the
vehicle neighbour radius chosen on val (``scripts/nuscenes_radius.py``), and the test
results of ``scripts/run_nuscenes_full.sh`` beside the paper's nuScenes rows."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cddm.eval.paired import load_window_errors, paired_difference, windows_path
from tools.report.full_test import paired, paired_text, stage_result, stage_windows
from tools.report.paper_numbers import ours_vs_paper_figure, paper_value

# the targets (test, best of 20): method, K -> (ADE, FDE) at most
TARGETS = {("cddm", 2): (0.69, 0.96), ("cddm", 4): (0.59, 0.95), ("baseline", 128): (0.52, 0.84)}
ROWS = (  # our run name, K, the paper's method
    ("baseline", 128, "Baseline"),
    ("ddim", 4, "DDIM"),
    ("ddim", 2, "DDIM"),
    ("pd", 4, "PD"),
    ("pd", 2, "PD"),
    ("cddm", 4, "CDDM"),
    ("cddm", 2, "CDDM"),
)


METHODS = (("baseline", "Baseline"), ("ddim", "DDIM"), ("pd", "PD"), ("cddm", "CDDM"))


def _result(test: Path, run: str, k: int) -> dict[str, Any] | None:
    """One row's result; the teacher's on the whole split where it exists (the test
    stage's own is on a subset of the windows)."""
    if run == "baseline":
        whole = stage_result(test, "baseline-all", k)
        if whole is not None:
            return whole
    return stage_result(test, run, k)


def _plot(test: Path, png: Path) -> bool:
    """minADE20 / minFDE20 against K, ours (solid) beside the paper's rows (dotted), where
    there is at least one result of ours."""

    def ours(run: str, k: int) -> tuple[float, float] | None:
        r = _result(test, run, k)
        if r is None:
            return None
        m = r["results"][str(k)]
        return m["min_ade"]["mean"], m["min_fde"]["mean"]

    def paper(method: str, k: int) -> tuple[float, float] | None:
        return paper_value("nuscenes", method, k)

    title = "nuScenes test: accuracy against sampling steps"
    return ours_vs_paper_figure(png, title, METHODS, ours, paper)


def _results_table(results_root: Path, docs: Path | None = None) -> list[str]:
    test = results_root / "full" / "nuscenes" / "test"
    lines = [
        "",
        "### nuScenes test, best of 20 (paper's Table III beside ours)",
        "",
        "`scripts/run_nuscenes_full.sh` (the `full` preset on this CPU; queued by "
        "`scripts/full_queue.py`). minADE20 / minFDE20 in metres on the official test "
        "samples, mean over the sampling seeds; ± the standard error over the windows "
        "evaluated (what drawing other windows would move; more seeds do not shrink it). "
        "Sampling time: one torch thread, beside the queue's other job. Machine: AMD EPYC, "
        "2 cores.",
        "",
        "| method | K | paper | ours | windows | seeds | sampling time | goal |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for run, k, method in ROWS:
        paper = paper_value("nuscenes", method, k)
        res = _result(test, run, k)
        cell, windows, seeds, wall, goal = "not run yet", "–", "–", "–", "–"
        target = TARGETS.get((run, k))
        if res is not None:
            r = res["results"][str(k)]
            ade, fde = r["min_ade"]["mean"], r["min_fde"]["mean"]
            cell = f"{ade:.3f} / {fde:.3f}"
            if "window_se" in r["min_ade"]:
                cell += f" (± {r['min_ade']['window_se']:.3f} / {r['min_fde']['window_se']:.3f})"
            windows = f"{res['windows_evaluated']:,} of {res['windows_total']:,}"
            seeds = str(len(r["min_ade"]["per_seed"]))
            wall = f"{r['seconds'] / 60:.1f} min"
            if target:
                ok = ade <= target[0] and fde <= target[1]
                goal = f"<= {target[0]:.2f} / {target[1]:.2f}: {'met' if ok else 'NOT met'}"
        elif target:
            goal = f"<= {target[0]:.2f} / {target[1]:.2f}: not measured yet"
        p = f"{paper[0]:.2f} / {paper[1]:.2f}" if paper else "–"
        size = 256 if run == "baseline" else 16
        row = f"| {method} (H={size}) | {k} | {p} | {cell} | {windows} | {seeds} | {wall} |"
        lines.append(f"{row} {goal} |")
    cv_path = results_root / "cv_baseline.json"
    if cv_path.is_file():  # scripts/cv_baseline.py: a floor every model must beat
        cv = json.loads(cv_path.read_text())["nuscenes"]["test"]
        lines.append(
            f"| Constant velocity (no parameters, one future) | – | – | "
            f"{cv['ade']:.3f} / {cv['fde']:.3f} | {cv['windows']:,} | – | – | – |"
        )
    diffs = []
    for k in (4, 2):
        for other, name in (("pd", "PD"), ("ddim", "DDIM")):
            d = paired(test, "cddm", other, k)
            if d is not None:
                diffs.append(f"- K={k}, CDDM - {name}: {paired_text(d)}.")
    if diffs:
        lines += [
            "",
            "CDDM against the other H=16 students, paired (the same windows and sampling "
            "seeds; each window's difference averaged over the seeds), minADE20 / minFDE20 "
            "difference ± its standard error over the windows (negative: CDDM is better):",
            "",
            *diffs,
        ]
    lines += _steps_table(test)
    lines += _teacher_gap(results_root)
    if docs is not None and _plot(test, docs / "nuscenes_steps.png"):
        lines += ["", "![nuScenes accuracy against steps](nuscenes_steps.png)"]
    return lines


# the teacher against the H=16 models on the same windows: (run, K, what it is)
GAP_RUNS = (
    (
        "ddim",
        64,
        "the pretrained H=16 student at 64 DDIM steps (the same encoder, data, "
        "recipe and epochs; its denoiser 16x narrower, sampled in half the teacher's "
        "steps: DDIM's accuracy from 64 to 16 steps is in the table above)",
    ),
    ("cddm", 2, "the CDDM student at K=2 (distilled from this teacher)"),
)


def _best_val(log: Path, last_epoch: int | None = None) -> tuple[int, float, float] | None:
    """The best (epoch, val minADE, val minFDE) of a training log by ADE + FDE (the
    selection rule of :mod:`tools.report.full_runs`), up to ``last_epoch``."""
    if not log.is_file():
        return None
    epochs = {}
    for line in log.read_text().splitlines():
        e = json.loads(line) if line.strip() else {}
        if e.get("event") == "epoch" and "val_min_ade" in e:
            epochs[e["epoch"]] = e  # a repeated epoch: the later record counts
    scored = [e for n, e in epochs.items() if last_epoch is None or n <= last_epoch]
    if not scored:
        return None
    best = min(scored, key=lambda e: e["val_min_ade"] + e["val_min_fde"])
    return best["epoch"], best["val_min_ade"], best["val_min_fde"]


def _teacher_gap(results_root: Path) -> list[str]:
    """What the H=256 teacher buys over the H=16 models: paired on the whole test split
    (where the teacher's per-window errors exist) and on val from the training logs; and,
    where its target is not met, why."""
    test = results_root / "full" / "nuscenes" / "test"
    teacher = stage_windows(test, "baseline-all", 128)
    if teacher is None:
        return []
    rows, gains = [], {}
    for run, k, what in GAP_RUNS:
        other = stage_windows(test, run, k)
        if other is None or not np.array_equal(other.windows, teacher.windows):
            continue
        d = tuple(paired_difference(teacher, 128, other, k, m) for m in ("min_ade", "min_fde"))
        seeds = sorted(set(teacher.seeds(128)) & set(other.seeds(k)))
        own = [
            float(np.mean([other.errors[(k, sd, m)].mean() for sd in seeds]))
            for m in ("min_ade", "min_fde")
        ]
        gains[run] = (0.0 - d[0].difference, 0.0 - d[1].difference)  # metres
        rel = f"{d[0].difference / own[0]:+.1%} / {d[1].difference / own[1]:+.1%} of its errors"
        rows.append(f"- against {what}: {paired_text((d[0], d[1]))} ({rel});")
    if not rows:
        return []
    rows[-1] = rows[-1][:-1] + "."
    seeds = teacher.seeds(128)
    lines = [
        "",
        "#### What the teacher buys (test and val)",
        "",
        f"The H=256 teacher at 128 steps minus an H=16 model, paired over all "
        f"{len(teacher.windows):,} test windows and the teacher's sampling seed"
        f"{'s' if len(seeds) > 1 else ''} ({', '.join(map(str, seeds))}), minADE20 / "
        "minFDE20 ± the standard error over the windows (negative: the teacher is better):",
        "",
        *rows,
    ]
    root = results_root / "full" / "nuscenes"
    t_log = root / "teacher_log.jsonl"
    t, s = _best_val(t_log), _best_val(root / "student_log.jsonl")
    epochs = None
    if t is not None and s is not None:
        last = max(json.loads(x)["epoch"] for x in t_log.read_text().splitlines() if x.strip())
        epochs = last
        early = _best_val(t_log, (2 * last) // 3)
        lines += [
            "",
            "On val (the preset's selection subset at K=8, `results/full/nuscenes/"
            f"*_log.jsonl`) the teacher's best is {t[1]:.3f} / {t[2]:.3f} (epoch {t[0]}) and "
            f"the H=16 student's {s[1]:.3f} / {s[2]:.3f} (epoch {s[0]}).",
        ]
        if early is not None:
            lines[-1] += (
                f" The teacher's best over its first {(2 * last) // 3} epochs was "
                f"{early[1]:.3f} / {early[2]:.3f}: the last third of its {last} epochs, with "
                "the learning rate decaying to 0, moved it by "
                f"{t[1] - early[1]:+.3f} / {t[2] - early[2]:+.3f} m."
            )
    res = _result(test, "baseline", 128)
    target = TARGETS[("baseline", 128)]
    if res is None:
        return lines
    r = res["results"]["128"]
    now = (r["min_ade"]["mean"], r["min_fde"]["mean"])
    need = tuple(max(0.0, x - t) for t, x in zip(target, now, strict=True))  # metres
    if max(need) == 0:  # met: nothing to explain
        return lines
    text = (
        f"To meet its target ({target[0]:.2f} / {target[1]:.2f}) the teacher's minADE / minFDE "
        f"would have to fall a further {need[0]:.3f} / {need[1]:.3f} m ({need[0] / now[0]:.1%} "
        f"/ {need[1] / now[1]:.1%} of its errors)."
    )
    width = gains.get(GAP_RUNS[0][0])  # what the width buys: against the pretrained student
    if width is not None:
        text += (
            f" Its 16x wider denoiser buys {width[0]:.3f} / {width[1]:.3f} m over {GAP_RUNS[0][2]}."
        )
        missing = [(n, w) for n, w in zip(need, width, strict=True) if n > 0]
        if all(n > w for n, w in missing):
            text += (
                " The gap is larger than all that width buys with the same encoder and "
                "data: what these models lack is more likely information than capacity. The "
                "labels hold positions, yaw and type only (the rasterised maps of nuScenes "
                "are not in this data, its `SOURCE.md`); the paper's context C may encode a "
                "high-definition map (its eq. (1)), and its nuScenes encoder is not "
                "described further. A map encoder is outside what this data allows."
            )
    tried = [
        what
        for what, there in (
            ("the neighbour radius", results_root / "nuscenes_radius.json"),
            ("the frame and the target", results_root / "frame_ab"),
            ("mirrored training windows", results_root / "mirror_ab"),
        )
        if there.exists()
    ]
    if tried:
        text += f" Tried on val to narrow it, in the sections above: {', '.join(tried)}."
    if epochs == PAPER_EPOCHS:
        text += (
            f" The teacher trained {epochs} epochs, the paper's budget; more were not tried "
            "(outside it)."
        )
    return [*lines, "", text]


STEP_RUNS = (("ddim", "DDIM"), ("pd", "PD"), ("cddm", "CDDM"))


def _steps_table(test: Path) -> list[str]:
    """Every H=16 student at every K evaluated (DDIM: the pretrained student at K steps;
    PD and CDDM: each round's), with the retention of the teacher's accuracy at 128
    steps (teacher's error / student's, so 100% is the teacher's accuracy)."""
    steps = [k for k in (64, 32, 16, 8, 4, 2) if any(_result(test, r, k) for r, _ in STEP_RUNS)]
    if not steps:
        return []
    teacher = _result(test, "baseline", 128)
    base = None
    if teacher is not None:
        t = teacher["results"]["128"]
        base = (t["min_ade"]["mean"], t["min_fde"]["mean"], teacher["windows_evaluated"])
    lines = [
        "",
        "#### Accuracy against sampling steps (test)",
        "",
        "minADE20 / minFDE20 in metres of the H=16 students at every step count run "
        "(DDIM: the pretrained student sampled in K steps; PD and CDDM: the round "
        "distilled to K), 3 seeds over every official test sample",
    ]
    if base is not None:
        lines[-1] += (
            f"; in brackets the retention of the H=256 teacher's accuracy at 128 steps "
            f"({base[0]:.3f} / {base[1]:.3f} on {base[2]:,} windows): its error over the "
            "student's, minADE / minFDE (the paper's abstract: about 96%)"
        )
    lines[-1] += "."
    lines += ["", "| K | DDIM | PD | CDDM |", "|---|---|---|---|"]
    for k in steps:
        cells = []
        for run, _ in STEP_RUNS:
            res = _result(test, run, k)
            if res is None:
                cells.append("–")
                continue
            r = res["results"][str(k)]
            ade, fde = r["min_ade"]["mean"], r["min_fde"]["mean"]
            cell = f"{ade:.3f} / {fde:.3f}"
            if base is not None:
                cell += f" ({base[0] / ade:.0%} / {base[1] / fde:.0%})"
            cells.append(cell)
        lines.append(f"| {k} | {' | '.join(cells)} |")
    return lines


def nuscenes_section(results_root: Path, docs: Path | None = None) -> list[str]:
    """The section; with ``docs``, the figure is drawn there once ours exist."""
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
        f"({r['wall_s']:.0f} s on {r.get('machine', {}).get('cpu', 'a machine not recorded')}): "
        f"over the {r['samples']:,} val samples, the neighbours the "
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
    return (
        lines
        + _frame_table(results_root)
        + _mirror_table(results_root)
        + _results_table(results_root, docs)
    )


FRAME_ORDER = (
    ("world", "velocity"),
    ("heading", "velocity"),
    ("world", "cv-residual"),
    ("heading", "cv-residual"),
)


# Set before the mirror A/B's results existed: the benchmark teacher is retrained with
# mirrored windows only if they lower val minADE20 by at least this fraction, about the
# teacher's gap to its test target (0.544 against 0.52 m: 4.3% of its error); less could
# not close it.
MIRROR_GAIN = 0.045
PAPER_EPOCHS = 90  # the paper's training budget
# what the two arms of the mirror A/B must share to be compared
MIRROR_ALIKE = ("frame", "target", "eval_windows", "eval_steps", "epochs", "windows_per_epoch",
                "batch_size", "preset", "threads")  # fmt: skip


def _mirror_table(results_root: Path) -> list[str]:
    """``scripts/frame_ab.py --mirror``: mirrored training windows against none, on val,
    both runs of the same code side by side, paired on the same val windows."""
    root = results_root / "mirror_ab"
    paths = {m: root / f"heading-cv-residual{'-mirror' if m else ''}.json" for m in (False, True)}
    if not all(p.is_file() and windows_path(p).is_file() for p in paths.values()):
        return []
    runs = {m: json.loads(p.read_text()) for m, p in paths.items()}
    unlike = [f for f in MIRROR_ALIKE if runs[False].get(f) != runs[True].get(f)]
    if any(r.get("mirror", m) is not m for m, r in runs.items()):
        unlike.insert(0, "mirror")
    if unlike:
        why = f"The two arms in `{root.name}/` differ in {', '.join(unlike)}: not compared."
        return ["", "### Mirrored training windows (val)", "", why]
    errs = {m: load_window_errors(windows_path(p)) for m, p in paths.items()}
    k = runs[True]["eval_steps"]
    d = tuple(paired_difference(errs[True], k, errs[False], k, m) for m in ("min_ade", "min_fde"))
    base = runs[False]["val"]
    gain = -d[0].difference / base["min_ade"]
    first = runs[False]
    lines = [
        "",
        "### Mirrored training windows (val)",
        "",
        "`python scripts/frame_ab.py --frame heading --target cv-residual [--mirror] --runs "
        "runs/mirror_ab --out results/mirror_ab`: the short run of the table above, both "
        "arms of the same code, with or without a random half of the training windows "
        "reflected left to right in the heading frame (`TrainConfig.mirror`, drawn from a "
        "generator of its own: every other draw is the same). nuScenes holds left- and "
        f"right-hand traffic (Singapore, Boston). Machine: {first['machine'].get('cpu', '?')}, "
        f"the two runs side by side, {first['threads']} torch thread each"
        + _load_text(runs.values())
        + ".",
        "",
        "| training windows | val minADE20 / minFDE20 | best epoch | wall time |",
        "|---|---|---|---|",
    ]
    for m, r in runs.items():
        v, wall = r["val"], (r["train_seconds"] + r["eval_seconds"]) / 60
        lines.append(
            f"| {'half mirrored' if m else 'as recorded'} | {v['min_ade']:.3f} / "
            f"{v['min_fde']:.3f} | {r['best_epoch']} of {r['epochs']} | {wall:.0f} min |"
        )
    adopted = gain >= MIRROR_GAIN
    earlier = results_root / "frame_ab" / "heading-cv-residual.json"
    if earlier.is_file():
        e = json.loads(earlier.read_text())["val"]
        lines += [
            "",
            "The arm as recorded is the heading / cv-residual run of the table above again, "
            f"on the code of this A/B: {e['min_ade']:.3f} / {e['min_fde']:.3f} there, "
            f"{base['min_ade']:.3f} / {base['min_fde']:.3f} here. The training code changed "
            "between them (`git log` of `cddm/training`, `cddm/model`), and that moved the "
            f"same recipe by {base['min_ade'] - e['min_ade']:+.3f} / "
            f"{base['min_fde'] - e['min_fde']:+.3f} m: each table compares runs of one code, "
            "and the ± below is over the windows evaluated, not over training runs.",
        ]
    lines += [
        "",
        f"Mirrored minus as recorded, paired over the {d[0].windows:,} val windows (seed 0, "
        f"K={k}): {paired_text((d[0], d[1]))} ({-gain:+.1%} of the minADE20). The rule, "
        "set before the results existed: retrain the benchmark teacher with mirrored windows only "
        f"if they lower val minADE20 by at least {MIRROR_GAIN:.1%}, about its gap to its "
        "test target; "
        + (
            "they do, so it is retrained with them."
            if adopted
            else "they do not, so the teacher keeps the windows as recorded."
        ),
    ]
    return lines


def _load_text(runs: Any) -> str:
    """``, load average 2.1 to 2.0 and 1.9 to 2.0`` from the runs' recorded 1-minute load
    at their start and end (what shared the machine), or nothing where not recorded."""
    loads = [r["load_average"] for r in runs if "load_average" in r]
    if not loads:
        return ""
    spans = " and ".join(f"{x['start']:.1f} to {x['end']:.1f}" for x in loads)
    return f", load average {spans} (start to end)"


def _frame_table(results_root: Path) -> list[str]:
    """``scripts/frame_ab.py``: the vehicles' frame and diffusion target, on val."""
    runs = {}
    for frame, target in FRAME_ORDER:
        path = results_root / "frame_ab" / f"{frame}-{target}.json"
        if path.is_file():
            runs[frame, target] = json.loads(path.read_text())
    if not runs:
        return []
    first = next(iter(runs.values()))
    base = runs.get(("world", "velocity"))
    machine = first["machine"]
    lines = [
        "",
        "### Frame and target (val)",
        "",
        "`python scripts/frame_ab.py --frame <frame> --target <target>`: the same short "
        f"run of the `{first['preset']}` preset's H=256 teacher ({first['epochs']} epochs of "
        f"{first['windows_per_epoch']:,} windows, batch {first['batch_size']}, seed 0, the "
        "best epoch by the preset's val subset), then minADE20 / minFDE20 at "
        f"K={first['eval_steps']} on a fixed subset of {first['eval_windows']:,} val windows "
        "of another seeded draw than the selection subset (the same for every run; the two "
        "draws may share windows; test is not read). *world*: windows randomly rotated, "
        "the pedestrians' recipe; *heading*: "
        "each window turned so the ego's heading is +x. "
        "*velocity*: the diffusion models the future velocities; *cv-residual*: their "
        "deviation from the last observed step's. "
        f"Machine: {machine.get('cpu', '?')}, {first['threads']} torch thread per run, two "
        "runs at a time beside the training queue.",
        "",
        "| frame | target | val minADE20 / minFDE20 | vs world / velocity | best epoch | "
        "wall time |",
        "|---|---|---|---|---|---|",
    ]
    for (frame, target), r in runs.items():
        v = r["val"]
        rel = "–"
        if base is not None and r is not base:
            b = base["val"]
            rel = f"{v['min_ade'] / b['min_ade'] - 1:+.0%} / {v['min_fde'] / b['min_fde'] - 1:+.0%}"
        wall = (r["train_seconds"] + r["eval_seconds"]) / 60
        lines.append(
            f"| {frame} | {target} | {v['min_ade']:.3f} / {v['min_fde']:.3f} | {rel} | "
            f"{r['best_epoch']} of {r['epochs']} | {wall:.0f} min |"
        )
    lines += [
        "",
        "The vehicle models are trained in the heading frame on the cv-residual target "
        "(`cddm.data.nuscenes.FRAME`, `CV_RESIDUAL`); the pedestrians keep the world frame "
        "and the velocity target of the paper.",
    ]
    return lines
