"""The training-speed section of ``docs/results.md`` from ``results/bench_train.json``
(written by ``scripts/bench_train.py``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tools.report.markdown import machine_text

KINDS = (("teacher", "teacher H=256 step"), ("student", "student H=16 step"), ("cpd", "CPD iter"))
# The targets: a training step this many times faster than eager fp32, same threads.
TARGET_SPEEDUP = {"teacher": 3.0, "student": 2.0}
# Variants that train the same model on the same data recipe (dropout, batch size and
# the frozen-context cache change what is trained, so they cannot be adopted silently).
# The native masks are dropout at the same rate from another generator, the native
# context the same function of the batch, the native trunk the same layers (scripts/
# check_impl.sh, tests).
SAME_RECIPE = (
    "native-dropout",
    "native-trunk",
    "adopted",
    "bf16-autocast",
    "adopted-bf16",
    "compile-bf16",
    "compile-fp32",
    "pretensor-data",
    "adamw-foreach",
    "adamw-fused",
    "flush-denormal",
)


def _cell(step: dict[str, Any]) -> str:
    if step.get("status") != "ok" and "median_s" not in step:
        status = str(step.get("status", "–"))
        return "n/a" if status.startswith("n/a") else status.split(":")[0]
    star = "*" if step.get("status") != "ok" else ""
    gf, frac = step.get("gflops"), step.get("frac_gemm_own_dtype")
    rate = f"{gf:.0f} ({100 * frac:.0f}%)" if gf is not None and frac is not None else "–"
    return f"{step['median_s']:.3f}{star} ({step['speedup']:.2f}x), {rate}"


def _table(bench: dict[str, Any]) -> list[str]:
    lines = [
        "| variant | " + " | ".join(label for _, label in KINDS) + " | loss diff (first batch) |",
        "|---|" + "---|" * (len(KINDS) + 1),
    ]
    for name, v in bench["variants"].items():
        steps = v["steps"]
        diffs = [steps.get(k, {}).get("loss_rel_diff") for k, _ in KINDS]
        diff = " / ".join("–" if d is None else f"{d:.0e}" for d in diffs)
        cells = " | ".join(_cell(steps.get(k, {})) for k, _ in KINDS)
        lines.append(f"| {name} | {cells} | {diff} |")
    return lines


def _best(bench: dict[str, Any], kind: str, names: tuple[str, ...] | None) -> tuple[str, float]:
    best = ("eager-fp32", 1.0)
    for name, v in bench["variants"].items():
        step = v["steps"].get(kind, {})
        eligible = step.get("status") == "ok" and (names is None or name in names)
        if eligible and step["speedup"] > best[1]:
            best = (name, step["speedup"])
    return best


def _targets(bench: dict[str, Any]) -> list[str]:
    lines = []
    measured = bench["settings"].get("kinds", list(TARGET_SPEEDUP))
    for kind, goal in TARGET_SPEEDUP.items():
        if kind not in measured:  # a run of other kinds says nothing of this target
            continue
        same, same_x = _best(bench, kind, SAME_RECIPE)
        any_name, any_x = _best(bench, kind, None)
        verdict = "met" if same_x >= goal else "NOT met"
        lines.append(
            f"* {kind} step >= {goal:.0f}x eager fp32: **{verdict}**: best with the same "
            f"training recipe {same} {same_x:.2f}x; best of all variants {any_name} {any_x:.2f}x."
        )
    eager = bench["variants"]["eager-fp32"]["steps"].get("teacher")
    if eager is None or "teacher" not in bench.get("flops", {}):  # a run of other kinds
        return lines
    floor = bench["flops"]["teacher"]["used"] / 1e9 / bench["gemm_peak_gflops"]["float32"]
    lines.append(
        f"* The teacher step's matrix products alone take {floor:.2f} s at the fp32 GEMM rate "
        f"measured in the same run, against {eager['median_s']:.2f} s for the whole step: no "
        f"fp32 variant can be faster than {eager['median_s'] / floor:.2f}x on this machine."
    )
    student = bench["variants"].get("adopted", {}).get("steps", {}).get("student", {})
    if "median_s" in student:
        s_floor = bench["flops"]["student"]["used"] / 1e9 / bench["gemm_peak_gflops"]["float32"]
        lines.append(
            f"* The student step's counted arithmetic (most of it the frozen encoder's LSTMs) "
            f"takes {1e3 * s_floor:.0f} ms at that rate, against {1e3 * student['median_s']:.0f} "
            "ms for the adopted step: most of the rest is per-op overhead, in the parts still run "
            "as torch ops (the embedding, the head and the loss, forward and backward; the "
            "optimiser's, the gradient clip's and the EMA's per-tensor work)."
        )
    prep = bench.get("pretensor_prep", {}).get("student", {})
    if "context_s" in prep:
        per_batch = prep["context_s"] / prep["batches"]
        lines.append(
            f"* The student's frozen-context cache saves its encoder calls only if the contexts "
            f"are reused: computing them costs {1e3 * per_batch:.0f} ms per batch, what the step "
            f"saves, so with a fresh rotation per window every epoch nothing is gained; reusing "
            f"them means a fixed pool of rotations, a change of augmentation to check on val."
        )
    return lines


CHECKS = {  # scripts/check_impl.sh KIND=<kind>: (table column, what differs, the run, note)
    "dropout": ("masks", "dropout masks", "H=256 teacher", ""),
    "trunk": (
        "layers",
        "Transformer layers",
        "H=16 student",
        " (`cddm.model.trunk`; the native dropout masks in both)",
    ),
    "precision": (
        "training",
        "training precision",
        "H=256 teacher",
        " (the native dropout masks in both, which drop the same elements in either "
        "precision from one seed)",
    ),
}
PAIRS = {"precision": "trained in fp32 and in bf16 autocast"}  # else torch's and native
# Each check's two implementations: (the one before, the one adopted).
IMPLS = {
    "dropout": ("torch", "native"),
    "trunk": ("torch", "native"),
    "precision": ("fp32", "bf16"),
}


def _impl_check(results_root: Path, kind: str) -> list[str]:
    """scripts/check_impl.sh: the same short run with torch's and the native
    implementation of one piece of the step, two seeds each (val, the best epoch's
    minADE20 / minFDE20 at K = 8)."""
    column, what, model, note = CHECKS[kind]
    root = results_root / f"{kind}_check"
    runs = {}
    for path in sorted(root.glob("*-seed*.json")):
        if ".val-" in path.name:  # check_impl.sh KIND=precision's evaluations (below)
            continue
        name, number = path.stem.rsplit("-seed", 1)
        runs[(name, int(number))] = json.loads(path.read_text())
    if not runs:
        return []
    any_run = next(iter(runs.values()))
    pair = PAIRS.get(kind, f"with torch's {what} and with the native ones")
    lines = [
        "",
        f"### Does the adopted step keep the metrics? (`KIND={kind} scripts/check_impl.sh`)",
        "",
        f"The same {model} run (`{any_run['preset']}` preset, {any_run['epochs']} epochs, "
        f"{any_run['scene']}, one torch thread, beside the background training) "
        f"{pair}{note}, "
        "two seeds each; val minADE20 / minFDE20 at "
        "K = 8 of the best epoch (val only: a check of the training tool). "
        f"Machine: {machine_text(any_run.get('machine'))}{_training_minutes(runs.values())}.",
        "",
        f"| {column} | seed | best val | s per epoch |",
        "|---|---|---|---|",
    ]
    for (impl, seed), r in sorted(runs.items()):
        v = r["best_val"]
        lines.append(
            f"| {impl} | {seed} | {v['min_ade']:.3f} / {v['min_fde']:.3f} | "
            f"{r['seconds_per_epoch']:.0f} |"
        )
    before, after = IMPLS[kind]
    by = {impl: [r for (i, _), r in runs.items() if i == impl] for impl in (before, after)}
    if all(len(v) == 2 for v in by.values()):

        def mean(rs: list[dict[str, Any]], m: str) -> float:
            return sum(r["best_val"][m] for r in rs) / len(rs)

        impl_gap = abs(mean(by[after], "min_fde") - mean(by[before], "min_fde"))
        seed_gap = max(
            abs(rs[0]["best_val"]["min_fde"] - rs[1]["best_val"]["min_fde"]) for rs in by.values()
        )
        means = {}
        for impl, rs in by.items():
            means[impl] = f"{mean(rs, 'min_ade'):.3f} / {mean(rs, 'min_fde'):.3f}"
        lines += [
            "",
            f"Means: {before} {means[before]}, {after} {means[after]}; the {what} move"
            f"{'s' if kind == 'precision' else ''} minFDE20 by {impl_gap:.3f} m against "
            f"{seed_gap:.3f} m between seeds of one implementation.",
        ]
    return lines + _both_ways(root)


def _training_minutes(summaries: Any) -> str:
    seconds = [r.get("seconds") for r in summaries]
    if None in seconds:
        return ""
    return f"; wall time {sum(seconds) / 60:.0f} min of training in all"


def _both_ways(root: Path) -> list[str]:
    """check_impl.sh KIND=precision: each run's best checkpoint sampled in fp32 and in bf16
    (``<impl>-seed<s>.val-<precision>.json``, ``cddm evaluate`` on val)."""
    cells: dict[tuple[str, int], dict[str, dict[str, Any]]] = {}
    for path in sorted(root.glob("*-seed*.val-*.json")):
        run, sampled = path.name.removesuffix(".json").split(".val-")
        trained, number = run.rsplit("-seed", 1)
        cells.setdefault((trained, int(number)), {})[sampled] = json.loads(path.read_text())
    if not cells:
        return []
    any_eval = next(iter(next(iter(cells.values())).values()))
    k = min(any_eval["results"], key=int)  # the check's one K (the fewest, if more)
    lines = [
        "",
        f"Both ways: each run's best checkpoint sampled in fp32 and in bf16 (`cddm evaluate "
        f"--split val --steps {k} --precision ...`, {any_eval['windows_evaluated']} of "
        f"{any_eval['windows_total']} val windows, seeds "
        f"{', '.join(map(str, any_eval['seeds']))}; mean minADE20 / minFDE20):",
        "",
        "| trained in | seed | sampled in fp32 | sampled in bf16 |",
        "|---|---|---|---|",
    ]
    for (impl, seed), by in sorted(cells.items()):

        def cell(p: str, by: dict[str, dict[str, Any]] = by) -> str:
            if p not in by or k not in by[p]["results"]:
                return "–"
            r = by[p]["results"][k]
            return f"{r['min_ade']['mean']:.3f} / {r['min_fde']['mean']:.3f}"

        lines.append(f"| {impl} | {seed} | {cell('fp32')} | {cell('bf16')} |")
    return lines


def training_speed_section(results_root: Path) -> list[str]:
    path = results_root / "bench_train.json"
    if not path.is_file():
        return []
    bench = json.loads(path.read_text())
    m, flags = bench["machine"], bench["cpu_flags"]
    native = [f for f in ("amx_bf16", "avx512_bf16") if flags.get(f)]
    gemm = ", ".join(f"{g['shape']} {g['dtype']} {g['gflops']:.0f}" for g in bench["gemm"])
    load = bench["load"]
    lines = [
        "",
        "## Training speed (issue 11)",
        "",
        f"`python scripts/bench_train.py`: {m['cpu']}, {bench['threads']} torch threads, "
        f"{bench['data']['source']}; every variant built from the training code, interleaved "
        f"over {bench['settings']['rounds_done']} rounds (median s per batch, speed-up against "
        f"eager fp32 in the same run, GFLOP/s counted by `cddm.model.cost.flop_counter` over "
        f"forward and backward, and its fraction of the GEMM rate of its dtype); wall time "
        f"{bench['wall_s'] / 60:.1f} min; load average {load['start'][0]:.2f} at the start, "
        f"{load['end'][0]:.2f} at the end (the benchmark's own 2 threads).",
        "",
        f"GEMM rates at the teacher's shapes, same run (GFLOP/s): {gemm}. Native bf16 on this "
        f"CPU: {', '.join(native) if native else 'none (AVX2 only: torch emulates bf16)'}.",
        "",
        *_table(bench),
        "",
        "`*`: far slower than eager, timed on one batch and left out of later rounds.",
        "",
        *_targets(bench),
        "* Adopted in training: `adopted` (dropout masks from Philox4x32-10 in native code, "
        "`cddm.model.dropout`, the attention weights' too, the attention written out where "
        "they apply; a frozen encoder's context natively, its rows split over "
        "torch's OpenMP threads, `cddm.model.fused.FrozenEncoder`; the H=16 denoiser's "
        "Transformer layers forward and backward natively, on the same threads, "
        "`cddm.model.trunk`); no compile, the same recipe. The `full` preset's H=256 "
        "teachers add bf16 autocast where the CPU has bf16 natively (`adopted-bf16`; "
        "`precision: auto`, fp32 elsewhere, epoch by epoch as a run moves between machines); "
        "the students stay fp32 (bf16 is slower at H=16). Cards record each "
        '(`precision["train"]`, `precision["epochs"]`, `precision["dropout"]`, '
        '`precision["attention_dropout"]`, `precision["frozen_encoder"]`, '
        '`precision["trunk"]`).',
        *_one_thread(results_root),
        *_impl_check(results_root, "dropout"),
        *_impl_check(results_root, "trunk"),
        *_impl_check(results_root, "precision"),
        *_teacher_precision(results_root),
        *_cpd_full(results_root),
        *_eval_sampler(results_root),
    ]
    return lines


def _k2(path: Path) -> str:
    """An evaluation's mean minADE20 / minFDE20 at K = 2 ("–": not run)."""
    if not path.is_file():
        return "–"
    r = json.loads(path.read_text())["results"]["2"]
    return f"{r['min_ade']['mean']:.3f} / {r['min_fde']['mean']:.3f}"


def _teacher_precision(results_root: Path) -> list[str]:
    """scripts/check_impl.sh KIND=teacher-precision: CPD's last round with the large
    model's passes in fp32 and in bf16 (two seeds), and scripts/target_precision.py."""
    root = results_root / "teacher-precision_check"
    runs = {}
    for path in sorted(root.glob("*-seed*.json")):
        if ".val-" not in path.name:
            impl, number = path.stem.rsplit("-seed", 1)
            runs[(impl, int(number))] = json.loads(path.read_text())
    lines: list[str] = []
    if runs:
        cfg = next(iter(runs.values()))["config"]
        evals = sorted(root.glob("*.val-student.json"))
        how = json.loads(evals[0].read_text()) if evals else None
        sampled = (
            f"`cddm evaluate --split val --steps 2`, {how['windows_evaluated']} of "
            f"{how['windows_total']} val windows, seeds {', '.join(map(str, how['seeds']))}"
            if how
            else "not yet sampled"
        )
        lines += [
            "",
            "### The large model's side of CPD in bf16 (`KIND=teacher-precision "
            "scripts/check_impl.sh`)",
            "",
            "CPD's last round (K = 4 -> 2) from ETH's chain round-5 teacher and student, "
            f"`full` preset, {cfg['iterations']} iterations, one torch thread beside the "
            "background training, with the frozen teacher's half-steps and the accelerated "
            "teacher's step in fp32 and in bf16 autocast (`cddm distill --teacher-precision`; "
            "the targets' arithmetic fp32 either way, the student fp32), two seeds each. "
            f"Each round's K = 2 student and accelerated teacher sampled alike in fp32 "
            f"({sampled}; mean minADE20 / minFDE20). Val only: a check of the training tool.",
        ]
        lines_table_head = [
            "| teacher passes | seed | s per iteration | student at K = 2 | "
            "accelerated teacher at K = 2 |",
            "|---|---|---|---|---|",
        ]
        trained = sum(r["rounds"][0]["seconds"] for r in runs.values())
        sampling = sum(json.loads(p.read_text())["seconds"] for p in root.glob("*.val-*.json"))
        targets = root / "targets.json"
        machine = json.loads(targets.read_text())["machine"] if targets.is_file() else None
        where = f"{machine['cpu']}, {machine['cores']} cores" if machine else "machine not recorded"
        lines += [
            "",
            f"Machine: {where}; wall time {trained / 60:.0f} min of training and "
            f"{sampling / 60:.1f} min of sampling (the runs' own seconds).",
            "",
        ]
        lines += lines_table_head
        for (impl, seed), r in sorted(runs.items()):
            (rnd,) = r["rounds"]
            per = rnd["seconds"] / rnd["iterations"]
            stem = root / f"{impl}-seed{seed}"
            student, teacher = (_k2(Path(f"{stem}.val-{role}.json")) for role in ROLES)
            lines.append(
                f"| {rnd.get('teacher_precision', impl)} | {seed} | {per:.2f} | {student} | "
                f"{teacher} |"
            )
        lines += _teacher_precision_gaps(root, runs)
        lines += _weight_gaps(root)
    return lines + _target_noise(root / "targets.json")


def _weight_gaps(root: Path) -> list[str]:
    """scripts/weight_distance.py over the runs' K = 2 models: the distance between one
    seed's two precisions beside that between two seeds and that from the start."""
    out = []
    for role in ROLES:
        path = root / f"weights-{role}.json"
        if not path.is_file():
            continue
        kinds: dict[str, list[float]] = {"start": [], "seeds": [], "precisions": []}
        for p in json.loads(path.read_text())["pairs"]:
            a, b = p["a"], p["b"]
            if a == "start":
                kinds["start"].append(p["relative_l2"])
                continue
            (pa, sa), (pb, sb) = a.split("-seed"), b.split("-seed")
            if pa == pb:
                kinds["seeds"].append(p["relative_l2"])
            elif sa == sb:
                kinds["precisions"].append(p["relative_l2"])
        if not all(kinds.values()):
            continue
        mean = {k: 100 * sum(v) / len(v) for k, v in kinds.items()}
        name = "student" if role == "student" else "accelerated teacher"
        out.append(
            f"* {name}: training moved its denoiser's weights {mean['start']:.1f}% (relative "
            f"L2) from where the round started; two seeds of one precision end "
            f"{mean['seeds']:.1f}% apart, one seed's two precisions {mean['precisions']:.2f}%."
        )
    if not out:
        return []
    head = "How far apart the runs' weights end (`python scripts/weight_distance.py`, means):"
    return ["", head, "", *out]


ROLES = ("student", "teacher")


def _teacher_precision_gaps(root: Path, runs: dict[tuple[str, int], Any]) -> list[str]:
    """The K = 2 student's minFDE20: the precisions' gap against the seeds' gap."""
    fde: dict[str, list[float]] = {}
    for impl, seed in sorted(runs):
        path = root / f"{impl}-seed{seed}.val-student.json"
        if path.is_file():
            r = json.loads(path.read_text())["results"]["2"]
            fde.setdefault(impl, []).append(r["min_fde"]["mean"])
    if sorted(fde) != ["bf16", "fp32"] or any(len(v) != 2 for v in fde.values()):
        return []
    mean = {p: sum(v) / 2 for p, v in fde.items()}
    seed_gap = max(abs(v[0] - v[1]) for v in fde.values())
    return [
        "",
        f"The K = 2 student's minFDE20: fp32 {mean['fp32']:.3f}, bf16 {mean['bf16']:.3f} "
        f"(means of two seeds); precision moves it by {abs(mean['bf16'] - mean['fp32']):.3f} m "
        f"against {seed_gap:.3f} m between seeds of one precision.",
    ]


def _target_noise(path: Path) -> list[str]:
    """scripts/target_precision.py: bf16's change of every round's targets."""
    if not path.is_file():
        return []
    got = json.loads(path.read_text())
    rows = got["rounds"]
    cpu = got.get("machine", {}).get("cpu", "machine not recorded")
    lines = [
        "",
        f"How far bf16 moves the targets (`python scripts/target_precision.py --chain "
        f"{got['chain']}`; {rows[0]['batches']} train batches of {rows[0]['batch_size']} a "
        f"round, the same draws both ways; {cpu}, {got['threads']} thread, load average "
        f"{got['load_end'][0]:.2f} at the end, {got['wall_s']:.0f} s): the mean square of "
        "the bf16 target's difference from the fp32 target, against the fp32 target's own "
        "mean square and (exact, the target the chain's students regress) against the "
        "round's student's error on it; and the seconds of one iteration's teacher passes "
        "(`round_inputs`, both targets), interleaved.",
        "",
        "| round | K | exact: bf16 change | / target | / student's error | paper: bf16 change "
        "| / target | teacher passes fp32 (s) | bf16 (s) | speed-up |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        sec, ex, pa = r["seconds"], r["exact"], r["paper"]
        lines.append(
            f"| {r['round']} | {r['k']} | {ex['bf16_diff_ms']:.1e} | "
            f"{100 * ex['bf16_diff_ms'] / ex['target_ms']:.4f}% | {100 * ex['ratio']:.2f}% | "
            f"{pa['bf16_diff_ms']:.1e} | {100 * pa['bf16_diff_ms'] / pa['target_ms']:.4f}% | "
            f"{sec['fp32']:.2f} | {sec['bf16']:.2f} | {sec['fp32'] / sec['bf16']:.2f}x |"
        )
    return lines


ONE_THREAD = "bench_train_threads1.json"  # scripts/bench_train.py --threads 1 --out ...


def _one_thread(results_root: Path) -> list[str]:
    """The same benchmark at one torch thread: what the queue's runs train with (two
    runs of one thread each on the two cores)."""
    path = results_root / ONE_THREAD
    if not path.is_file():
        return []
    bench = json.loads(path.read_text())
    load, kinds = bench["load"], bench["settings"].get("kinds", [k for k, _ in KINDS])
    return [
        "",
        f"### At one torch thread (`python scripts/bench_train.py --threads 1 --out "
        f"results/{ONE_THREAD}`)",
        "",
        f"What the paper-budget runs train with (two runs of one thread each on the two "
        f"cores), the same machine and code, the variants {', '.join(bench['variants'])} and "
        f"the step kinds {', '.join(kinds)}; {bench['settings']['rounds_done']} rounds; wall "
        f"time {bench['wall_s'] / 60:.1f} min; load average {load['start'][0]:.2f} at the "
        f"start, {load['end'][0]:.2f} at the end.",
        "",
        *_table(bench),
        "",
        *_targets(bench),
    ]


CPD_FULL = "bench_train_cpd.json"  # the `full` preset's CPD iteration (command below)
# From this commit time on, bench_train's CPD step runs the frozen teacher's network at the
# variant's precision, as cddm.training.distill.round_inputs does (commit 9f030f1);
# before, its passes ran in fp32 whatever the variant.
CPD_TEACHER_AT_VARIANT = "2026-12-24T16:26:36+00:00"


def _cpd_full(results_root: Path) -> list[str]:
    """The CPD iteration as the ``full`` preset runs it: one thread, 256 windows, the
    large model's passes in bf16 and the student fp32 (``adopted-large-bf16``)."""
    path = results_root / CPD_FULL
    if not path.is_file():
        return []
    bench = json.loads(path.read_text())
    load, settings = bench["load"], bench["settings"]
    cpd = {name: v["steps"].get("cpd", {}) for name, v in bench["variants"].items()}
    argv, paused, skipping = [], bench.get("paused_pids", 0), False
    for a in bench["argv"]:  # the command as run, less the pids it paused (this machine's)
        skipping = a == "--pause" or (skipping and a.isdigit())
        if not skipping:
            argv.append(a)
    pause = (
        f"the queue's two runs paused for it (`--pause <their pids>`: {paused} processes)"
        if paused
        else "nothing paused (what else ran is in the load average)"
    )
    lines = [
        "",
        f"### CPD's iteration as the `full` preset runs it (`python scripts/bench_train.py "
        f"{' '.join(argv)}`)",
        "",
        f"One iteration of the first round (K = 128 -> {settings['cpd_student_steps']}): "
        f"{settings['batch_sizes']['cpd']} windows, two passes of the frozen H=256 teacher, "
        f"a step of the H=16 student and one of the accelerated H=256 teacher. "
        f"{bench['machine']['cpu']}, {bench['threads']} torch thread (what the queue's runs "
        f"use), {pause}; "
        f"{settings['rounds_done']} interleaved rounds; wall time "
        f"{bench['wall_s'] / 60:.1f} min; load average {load['start'][0]:.2f} at the start, "
        f"{load['end'][0]:.2f} at the end.",
        "",
        "| variant | s / iteration | ratio to eager fp32 | GFLOP/s (% of its dtype's GEMM rate) |",
        "|---|---|---|---|",
    ]
    for name, step in cpd.items():
        if "median_s" not in step:
            continue
        gf, frac = step.get("gflops"), step.get("frac_gemm_own_dtype")
        rate = f"{gf:.0f} ({100 * frac:.0f}%)" if gf is not None and frac is not None else "–"
        lines.append(f"| {name} | {step['median_s']:.3f} | {step['speedup']:.2f}x | {rate} |")
    large, adopted = cpd.get("adopted-large-bf16", {}), cpd.get("adopted", {})
    if "median_s" in large and "median_s" in adopted:
        lines += [
            "",
            f"`adopted-large-bf16` (what `full` runs: `teacher_precision: auto`, the student "
            f"fp32) takes {large['median_s']:.2f} s an iteration against "
            f"{adopted['median_s']:.2f} s for the same step all in fp32, "
            f"{adopted['median_s'] / large['median_s']:.2f}x faster.",
        ]
    main = results_root / "bench_train.json"
    if main.is_file() and json.loads(main.read_text())["created"] < CPD_TEACHER_AT_VARIANT:
        lines += [
            "",
            "The CPD column of the two-thread table above was measured before the "
            "benchmark's CPD step ran the frozen teacher at the variant's precision: its "
            "bf16 rows time the frozen teacher's passes in fp32 (and its `adopted-bf16` runs "
            "the student in bf16 too, which `full` does not).",
        ]
    return lines


def _eval_sampler(results_root: Path) -> list[str]:
    """The val checks' sampler, from ``results/bench_eval.json``."""
    path = results_root / "bench_eval.json"
    if not path.is_file():
        return []
    bench = json.loads(path.read_text())
    load = bench["load_average"]
    lines = [
        "",
        "### Val checks through the fused sampler (`python scripts/bench_eval.py`)",
        "",
        "Every val score in training and evaluation samples through the served path's "
        "native K-step loop (`cddm.model.fused.FusedPlan`) where it runs: on the CPU in "
        "fp32 (`cddm.eval.evaluate.eval_sampler`; round reports record it under "
        "`samplers`). Random weights, five neighbours per window, N = "
        f"{bench['rows'][0]['samples']}; median of {bench['repeats']} interleaved calls on "
        f"the same noise. {bench['machine']['cpu']}, {bench['threads']} torch thread(s); "
        f"wall time {bench['wall_s'] / 60:.1f} min; load average {load['start'][0]:.2f} at "
        f"the start, {load['end'][0]:.2f} at the end (above the thread count: other runs "
        "shared the machine).",
        "",
        "| H | K | windows | torch s | fused s | torch / fused | max position difference |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in bench["rows"]:
        sec = r["seconds"]
        lines.append(
            f"| {r['hidden']} | {r['steps']} | {r['windows']} | {sec['torch']:.2f} | "
            f"{sec['fused']:.2f} | {r['torch_over_fused']:.2f} | {r['max_abs_diff_m']:.1e} m |"
        )
    return lines
