"""docs/results.md generation from results JSON (structure, not numbers)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cddm.data.ethucy import SCENES
from cddm.eval.manifest import MANIFEST_NAME, ManifestEntry, append_entries
from cddm.eval.paired import save_window_errors
from cddm.training.distill import DistillConfig
from tools.report.index import ResultIndex
from tools.report.results import write_results


def _eval(steps: list[int], ade: float, windows: int = 10) -> dict:
    def summ(v: float) -> dict:
        return {"mean": v, "std": 0.01, "per_seed": [v - 0.01, v, v + 0.01]}

    return {
        "precision": "fp32",
        "windows_evaluated": windows,
        "windows_total": 364,
        "checkpoint": {"hidden": 16},
        "results": {
            str(k): {
                "min_ade": summ(ade + 0.001 * k),
                "min_fde": summ(2 * ade),
                "joint_fde": summ(2.5 * ade),
                "seconds": 1.0,
            }
            for k in steps
        },
    }


def _put(
    cpu: Path,
    file: str,
    res: dict,
    run: str,
    *,
    role: str = "student",
    split: str = "test",
    num_samples: int = 20,
) -> None:
    """Write a result under ``cpu`` and record it in the manifest, one entry per K
    (method "x": the report does not read it)."""
    (cpu / file).parent.mkdir(parents=True, exist_ok=True)
    (cpu / file).write_text(json.dumps(res))
    scene = file.split("/")[0]
    entries = [
        ManifestEntry(run, "x", role, scene, split, int(k), (0, 1, 2), num_samples, 10, file)
        for k in res["results"]
    ]
    append_entries(cpu / MANIFEST_NAME, entries)


def test_report_tables_from_results(tmp_path: Path) -> None:
    root = tmp_path / "results" / "cpu"
    cpu = root / "eth"
    _put(root, "eth/student.json", _eval([128, 32, 8, 4, 2], 0.5), "pretrain")
    _put(root, "eth/teacher.json", _eval([128, 32, 8, 4, 2], 0.4), "pretrain", role="teacher")
    _put(root, "eth/distill/cpd-exact-student-k4.json", _eval([4], 0.45), "cpd-exact")
    _put(
        root, "eth/distill/cpd-exact-teacher-k4.json", _eval([4], 0.42), "cpd-exact", role="teacher"
    )
    (cpu / "teacher_log.jsonl").write_text(
        json.dumps({"event": "epoch", "epoch": 1, "val_min_ade": 0.5, "val_min_fde": 0.9}) + "\n"
    )
    out = write_results(tmp_path / "results", tmp_path / "docs" / "results.md")
    text = out.read_text()
    assert "| eth | ours H=16 | 10/364 | 0.628±0.010 / 1.000±0.010 |" in text
    assert "| eth | ours CDDM | 0.628 / 1.000 |" in text  # K=128 is the pretrained student
    assert "0.454 / 0.900" in text  # the K=4 CDDM cell
    assert "| hotel | ours H=256 | not run yet |" in text
    assert "eth, CDDM H=16 K=4" in text  # headline ratio line
    assert (tmp_path / "docs" / "val_curves.png").is_file()
    assert (tmp_path / "docs" / "fig4_eth_steps.png").is_file()


def test_report_val_section_and_budget(tmp_path: Path) -> None:
    cpu = tmp_path / "results" / "cpu"
    d = cpu / "eth" / "distill"
    _put(cpu, "eth/student.json", _eval([128, 4, 2], 0.5), "pretrain")
    _put(cpu, "eth/distill/ddim-student.json", _eval([4, 2], 0.5), "ddim")
    _put(cpu, "eth/distill/val-ddim-student.json", _eval([128, 4, 2], 0.3), "ddim", split="val")
    for k in (4, 2):
        _put(cpu, f"eth/distill/cpd-exact-student-k{k}.json", _eval([k], 0.6), "cpd-exact")
        _put(cpu, f"eth/distill/pd-exact-student-k{k}.json", _eval([k], 0.55), "pd-exact")
        val = {"split": "val"}
        _put(
            cpu, f"eth/distill/val-cpd-exact-student-k{k}.json", _eval([k], 0.2), "cpd-exact", **val
        )
        _put(
            cpu, f"eth/distill/val-pd-exact-student-k{k}.json", _eval([k], 0.25), "pd-exact", **val
        )
        _put(
            cpu,
            f"eth/distill/cpd-exact-it480-student-k{k}.json",
            _eval([k], 0.52),
            "cpd-exact-it480",
        )
    cfg = {"config": {"iterations": 480, "batch_size": 128}, "rounds": [{"seconds": 60.0}]}
    (d / "cpd-exact-it480-train.json").write_text(json.dumps(cfg))
    row = {"label": "PD H=16", "steps": 2, "min_ade": 0.5, "min_fde": 1.0}
    row |= {"mean_ade": 1.5, "endpoint_spread": 0.75}
    sp = {"scene": "eth", "split": "test", "windows_evaluated": 8, "windows_total": 9}
    lam = [
        {**row, "label": f"CDDM lambda={v}", "endpoint_spread": 1 - v, "min_fde": 1 + v}
        for v in (0.5, 0.25)
    ]
    sp |= {"num_samples": 20, "rows": [row, *lam]}
    (d / "spread.json").write_text(json.dumps(sp))
    text = write_results(tmp_path / "results", tmp_path / "docs" / "results.md").read_text()
    assert "| PD H=16 | 2 | 0.500 / 1.000 | 1.500 | 0.750 |" in text
    assert "- CDDM, K=2, lambda 0.25, 0.5: spread 0.750, 0.500 (falls with lambda); minFDE" in text
    # CDDM is best on val (0.2 < 0.25 < 0.3) and worst on test (0.6 > 0.55 > 0.5).
    assert "- val, K=4: CDDM ahead of both PD and DDIM on ADE and FDE: eth yes." in text
    assert "- test, K=2: CDDM ahead of both PD and DDIM on ADE and FDE: eth no." in text
    assert "| eth | val | 0.428 / 0.600 | 0.304 / 0.600 | 0.254 / 0.500 | 0.204 / 0.400 |" in text
    assert "| cpd-exact-it480 | 480 | 0.524 / 1.040 | 0.522 / 1.040 | – | – |" in text
    assert "4x iterations per round 0.524 / 1.040 at K=4, 0.522 / 1.040 at K=2." in text


def test_distill_target_check_says_met_or_not(tmp_path: Path) -> None:
    from cddm.data.ethucy import SCENES
    from tools.report.distill import _target_check

    tmp_path = tmp_path / "cpu"  # distill_section reads <results>/cpu
    for s in SCENES:
        _put(tmp_path, f"{s}/teacher.json", _eval([128], 0.15), "pretrain", role="teacher")
        _put(tmp_path, f"{s}/student.json", _eval([128, 4, 2], 0.3), "pretrain")
        for k in (4, 2):
            _put(
                tmp_path, f"{s}/distill/cpd-exact-student-k{k}.json", _eval([k], 0.21), "cpd-exact"
            )
            _put(tmp_path, f"{s}/distill/pd-exact-student-k{k}.json", _eval([k], 0.25), "pd-exact")
    k4, k2 = _target_check(ResultIndex.open(tmp_path))
    # CDDM 0.214 / 0.42 vs paper 0.26 / 0.44: met; vs our baseline 0.278 / 0.3: FDE +40%.
    assert k4.startswith("- Target at K=4, five-scene average 0.214 / 0.420:")
    assert "paper's CDDM row 0.26 / 0.44: met" in k4
    assert "128-step 0.278 / 0.300 (-23% / +40%): NOT met;" in k4
    assert "ahead of PD: met; ahead of DDIM: met." in k4
    assert "paper's CDDM row 0.27 / 0.45: met" in k2
    from tools.report.distill import distill_section

    text = "\n".join(distill_section(tmp_path.parent, tmp_path / "docs"))
    assert "(fig4_avg_steps.png)" in text
    assert (tmp_path / "docs" / "fig4_avg_steps.png").is_file()


def test_report_finds_results_through_the_manifest_not_names(tmp_path: Path) -> None:
    cpu = tmp_path / "results" / "cpu"
    _put(cpu, "eth/pretrained-h16.json", _eval([128, 32, 8, 4, 2], 0.5), "pretrain")
    _put(cpu, "eth/big.json", _eval([128, 32, 8, 4, 2], 0.4), "pretrain", role="teacher")
    _put(cpu, "eth/runs/first.json", _eval([4], 0.45), "cpd-exact")
    _put(cpu, "eth/runs/second.json", _eval([2], 0.47), "pd-exact")
    _put(cpu, "eth/runs/n5.json", _eval([4], 0.7), "cpd-exact", num_samples=5)
    _put(cpu, "eth/runs/ablation.json", _eval([4], 0.61), "abl-no-init")
    # An old-style name the manifest does not list: never read.
    (cpu / "eth" / "distill").mkdir(parents=True)
    (cpu / "eth" / "distill" / "cpd-exact-student-k2.json").write_text(json.dumps(_eval([2], 9.0)))
    text = write_results(tmp_path / "results", tmp_path / "docs" / "results.md").read_text()
    assert "| eth | ours H=16 | 10/364 | 0.628±0.010 / 1.000±0.010 |" in text
    assert "| eth | ours H=256 | 10/364 | 0.528±0.010 / 0.800±0.010 |" in text
    cddm = next(line for line in text.splitlines() if line.startswith("| eth | ours CDDM |"))
    assert "0.454 / 0.900" in cddm and "9.002" not in text
    assert "| eth | ours PD | 0.628 / 1.000 | – | – | – | – | – | 0.472 / 0.940 |" in text
    assert "| 5 | 0.704 / 1.400 | 0.71 / 1.28 |" in text  # best-of-N: N from the entry
    assert "random init, one round from the 8-step teacher) | 0.614 / 1.220 |" in text


def test_training_speed_verdicts_follow_the_measured_ratios(tmp_path: Path) -> None:
    from tools.report.training_speed import training_speed_section

    def step(s: float, x: float) -> dict:
        return {
            "status": "ok",
            "median_s": s,
            "speedup": x,
            "gflops": 10.0,
            "frac_gemm_own_dtype": 0.5,
            "loss_rel_diff": 0.0,
        }

    bench = {
        "machine": {"cpu": "test cpu"},
        "threads": 2,
        "cpu_flags": {"amx_bf16": True},
        "data": {"source": "synthetic"},
        "settings": {"rounds_done": 3},
        "wall_s": 60.0,
        "load": {"start": [0.1], "end": [2.0]},
        "gemm": [{"shape": "[1x1] @ [1x1]", "dtype": "float32", "gflops": 100.0}],
        "gemm_peak_gflops": {"float32": 100.0},
        "flops": {"teacher": {"used": 20e9}},
        "variants": {
            "eager-fp32": {"steps": {"teacher": step(0.9, 1.0), "student": step(0.06, 1.0)}},
            "compile-bf16": {"steps": {"teacher": step(0.28, 3.2), "student": step(0.04, 1.5)}},
            "no-dropout": {"steps": {"teacher": step(0.8, 1.1), "student": step(0.02, 3.0)}},
        },
    }
    (tmp_path / "bench_train.json").write_text(json.dumps(bench))
    text = "\n".join(training_speed_section(tmp_path))
    assert "teacher step >= 3x eager fp32: **met**" in text
    # the student's 3x comes from dropping dropout (another recipe): not adoptable as is
    assert "student step >= 2x eager fp32: **NOT met**" in text and "no-dropout 3.00x" in text
    assert "amx_bf16" in text and "0.20 s at the fp32 GEMM rate" in text
    assert training_speed_section(tmp_path / "none") == []
    assert "Does the adopted step keep" not in text  # no check run yet
    check = tmp_path / "dropout_check"
    check.mkdir()
    fdes = {("torch", 0): 0.50, ("torch", 1): 0.54, ("native", 0): 0.51, ("native", 1): 0.52}
    for (impl, seed), fde in fdes.items():
        summary = {"preset": "cpu", "epochs": 3, "scene": "eth", "seconds_per_epoch": 100.0}
        summary["best_val"] = {"min_ade": fde / 2, "min_fde": fde}
        (check / f"{impl}-seed{seed}.json").write_text(json.dumps(summary))
    (check / "torch-seed0.log.jsonl").write_text("{}\n")  # the logs beside them are not read
    text = "\n".join(training_speed_section(tmp_path))
    assert "| native | 1 | 0.260 / 0.520 | 100 |" in text
    # means 0.520 (torch) and 0.515 (native): 0.005 apart; seeds up to 0.040 apart
    assert "by 0.005 m against 0.040 m between seeds" in text
    assert "Val checks through the fused sampler" not in text  # no benchmark run yet
    row = {"hidden": 16, "steps": 2, "windows": 256, "samples": 20, "max_abs_diff_m": 1e-6}
    row |= {"seconds": {"torch": 0.8, "fused": 0.2}, "torch_over_fused": 4.0}
    evals = {"machine": {"cpu": "test cpu"}, "threads": 1, "repeats": 3, "rows": [row]}
    evals |= {"wall_s": 120.0, "load_average": {"start": [2.5, 0, 0], "end": [3.0, 0, 0]}}
    (tmp_path / "bench_eval.json").write_text(json.dumps(evals))
    text = "\n".join(training_speed_section(tmp_path))
    assert "| 16 | 2 | 256 | 0.80 | 0.20 | 4.00 | 1.0e-06 m |" in text
    assert "median of 3 interleaved calls" in text and "load average 2.50" in text
    # the precision check: fp32 against bf16, then each run sampled both ways
    check = tmp_path / "precision_check"
    check.mkdir()
    for (impl, seed), fde in {("fp32", 0): 0.40, ("fp32", 1): 0.42, ("bf16", 0): 0.41}.items():
        summary = {"preset": "cpu", "epochs": 5, "scene": "eth", "seconds_per_epoch": 50.0}
        summary["best_val"] = {"min_ade": fde / 2, "min_fde": fde}
        (check / f"{impl}-seed{seed}.json").write_text(json.dumps(summary))
        for sampled in ("fp32", "bf16"):
            r = {"min_ade": {"mean": fde / 2}, "min_fde": {"mean": fde + (sampled == "bf16")}}
            ev = {"results": {"8": r}, "windows_evaluated": 256, "windows_total": 5000}
            (check / f"{impl}-seed{seed}.val-{sampled}.json").write_text(
                json.dumps(ev | {"seeds": [0, 1, 2]})
            )
    text = "\n".join(training_speed_section(tmp_path))
    assert "trained in fp32 and in bf16 autocast" in text and "| bf16 | 0 | 0.205 / 0.410 |" in text
    assert "Means: fp32" not in text  # bf16 has one seed: no means yet
    assert "| fp32 | 1 | 0.210 / 0.420 | 0.210 / 1.420 |" in text  # sampled in fp32 | in bf16
    assert "256 of 5000 val windows, seeds 0, 1, 2" in text
    assert "At one torch thread" not in text
    (tmp_path / "bench_train_threads1.json").write_text(
        json.dumps(bench | {"threads": 1, "settings": {"rounds_done": 2, "kinds": ["teacher"]}})
    )
    text = "\n".join(training_speed_section(tmp_path))
    assert "### At one torch thread" in text and "the step kinds teacher; 2 rounds" in text


def test_the_teacher_precision_check_sets_the_precisions_gap_beside_the_seeds(
    tmp_path: Path,
) -> None:
    from tools.report.training_speed import _teacher_precision

    check = tmp_path / "teacher-precision_check"
    check.mkdir()
    assert _teacher_precision(tmp_path) == []
    fdes = {("fp32", 0): 0.46, ("fp32", 1): 0.50, ("bf16", 0): 0.47, ("bf16", 1): 0.49}
    for (impl, seed), fde in fdes.items():
        rnd = {"seconds": 600.0 if impl == "fp32" else 300.0, "iterations": 300}
        summary = {"config": {"iterations": 300}, "rounds": [rnd | {"teacher_precision": impl}]}
        (check / f"{impl}-seed{seed}.json").write_text(json.dumps(summary))
        for role, d in (("student", 0.0), ("teacher", -0.1)):
            r = {"min_ade": {"mean": fde / 2}, "min_fde": {"mean": fde + d}}
            ev = {"results": {"2": r}, "windows_evaluated": 256, "windows_total": 5000}
            ev["seconds"] = 7.5  # 8 evaluations: 1.0 min
            (check / f"{impl}-seed{seed}.val-{role}.json").write_text(
                json.dumps(ev | {"seeds": [0, 1, 2]})
            )
    text = "\n".join(_teacher_precision(tmp_path))
    assert "| bf16 | 1 | 1.00 | 0.245 / 0.490 | 0.245 / 0.390 |" in text
    assert "| fp32 | 0 | 2.00 | 0.230 / 0.460 |" in text
    # means 0.480 both ways; seeds 0.04 (fp32) and 0.02 (bf16) apart
    assert "fp32 0.480, bf16 0.480" in text and "by 0.000 m against 0.040 m" in text
    assert "How far bf16 moves" not in text  # scripts/target_precision.py not run yet
    # 4 x (600 or 300 s) of training
    assert "Machine: machine not recorded; wall time 30 min of training and 1.0 min" in text
    pairs = [{"a": "start", "b": "fp32-seed0", "relative_l2": 0.05}]
    pairs += [{"a": "fp32-seed0", "b": "fp32-seed1", "relative_l2": 0.03}]
    pairs += [{"a": "fp32-seed0", "b": "bf16-seed0", "relative_l2": 0.002}]
    pairs += [{"a": "fp32-seed0", "b": "bf16-seed1", "relative_l2": 0.9}]  # neither kind
    (check / "weights-student.json").write_text(json.dumps({"pairs": pairs}))
    text = "\n".join(_teacher_precision(tmp_path))
    assert "* student: training moved its denoiser's weights 5.0%" in text
    assert "seeds of one precision end 3.0% apart, one seed's two precisions 0.20%" in text
    assert "* accelerated teacher" not in text
    row = {"round": 1, "k": 64, "batches": 4, "batch_size": 256}
    row |= {"exact": {"target_ms": 0.5, "bf16_diff_ms": 1e-5, "student_err_ms": 0.01}}
    row |= {"paper": {"target_ms": 0.6, "bf16_diff_ms": 3e-5, "student_err_ms": 0.02}}
    row |= {"seconds": {"fp32": 1.0, "bf16": 0.4}}
    targets = {"chain": "runs/c", "threads": 1, "load_end": [2.0], "wall_s": 70.0}
    targets["machine"] = {"cpu": "test cpu", "cores": 2}
    (check / "targets.json").write_text(
        json.dumps(targets | {"rounds": [row | {"exact": row["exact"] | {"ratio": 1e-3}}]})
    )
    text = "\n".join(_teacher_precision(tmp_path))
    assert (
        "| 1 | 64 | 1.0e-05 | 0.0020% | 0.10% | 3.0e-05 | 0.0050% | 1.00 | 0.40 | 2.50x |" in text
    )
    assert "Machine: test cpu, 2 cores;" in text


def test_full_runs_progress_from_logs(tmp_path: Path) -> None:
    from tools.report.full_runs import full_runs_section

    def epoch(n: int, ade: float) -> dict:
        return {
            "event": "epoch",
            "epoch": n,
            "seconds": 100.0,
            "val_seconds": 20.0,
            "val_min_ade": ade,
            "val_min_fde": 2 * ade,
        }

    d = tmp_path / "full" / "eth"
    d.mkdir(parents=True)
    events = [
        epoch(1, 0.5),
        epoch(2, 0.3),
        {"event": "restored_from_snapshot", "epoch": 2},
        {"event": "restored_from_snapshot", "epoch": 2},  # the same restore, run again
        epoch(3, 0.4),
        # val_every > 1: an epoch without a score counts as trained, not as the last score
        {"event": "epoch", "epoch": 4, "seconds": 120.0, "val_seconds": 0.0, "validated": False},
    ]
    (d / "teacher_log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    (row,) = [line for line in full_runs_section(tmp_path) if line.startswith("| eth")]
    assert "4 / 90 (unfinished)" in row and "| 2 |" in row and "0.300 / 0.600" in row
    assert "0.400 / 0.800" in row and "2.0 min" in row and "snapshot after epoch 2 |" in row
    assert full_runs_section(tmp_path / "nothing") == []
    # a run that has trained but not yet been scored (val_every 2, epoch 1) is listed too
    (tmp_path / "full" / "hotel").mkdir()
    unscored = {"event": "epoch", "epoch": 1, "seconds": 60.0, "validated": False}
    (tmp_path / "full" / "hotel" / "teacher_log.jsonl").write_text(json.dumps(unscored) + "\n")
    (row,) = [line for line in full_runs_section(tmp_path) if line.startswith("| hotel")]
    assert "1 / 90 (unfinished) | – | – | – | 1.0 min" in row
    short = {"event": "epoch", "epoch": 1, "seconds": 7.6, "validated": False}  # a student's
    (tmp_path / "full" / "hotel" / "student_log.jsonl").write_text(json.dumps(short) + "\n")
    (row,) = [line for line in full_runs_section(tmp_path) if line.startswith("| hotel | stud")]
    assert row.endswith("| – | – | – | 8 s |")
    (d / "superseded.txt").write_text("a better recipe\n")
    (row,) = [line for line in full_runs_section(tmp_path) if line.startswith("| eth")]
    assert "4 / 90 (stopped by hand: a better recipe)" in row
    (d / "superseded.txt").unlink()
    # an early stop stands until a later patience lifts it
    stop = [*events, {"event": "early_stop", "epoch": 4}]
    (d / "teacher_log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in stop))
    (row,) = [line for line in full_runs_section(tmp_path) if line.startswith("| eth")]
    assert "4 / 90 (stopped early)" in row and "resumed" not in row
    lifted = [*stop, {"event": "early_stop_lifted", "epoch": 4, "patience": None}, epoch(5, 0.2)]
    (d / "teacher_log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lifted))
    (row,) = [line for line in full_runs_section(tmp_path) if line.startswith("| eth")]
    assert "5 / 90 (unfinished)" in row and "| 5 | 0.200 / 0.400 |" in row
    assert "stopped early at epoch 4, then resumed toward the schedule's end" in row
    done = [*lifted, *(epoch(n, 0.2) for n in range(6, 91))]
    (d / "teacher_log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in done))
    (row,) = [line for line in full_runs_section(tmp_path) if line.startswith("| eth")]
    assert "90 / 90 (done)" in row and "then resumed to the schedule's end" in row
    # lifted twice at the same epoch (a call killed before its save), then stopped again
    lift = {"event": "early_stop_lifted", "epoch": 4, "patience": 30}
    again = [*stop, lift, lift, epoch(5, 0.2), {"event": "early_stop", "epoch": 5}]
    (d / "teacher_log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in again))
    (row,) = [line for line in full_runs_section(tmp_path) if line.startswith("| eth")]
    assert "(stopped early)" in row
    assert "stopped early at epoch 4, then resumed and stopped again at epoch 5" in row
    text = "\n".join(full_runs_section(tmp_path))
    assert "teachers run every epoch, students stop early after 20 epochs" in text


def test_the_cpd_configuration_is_chosen_by_the_stated_val_rule(tmp_path: Path) -> None:
    from cddm.data.ethucy import SCENES
    from tools.report.sweep import Candidate, candidates, choose, run_name

    cpu = tmp_path / "cpu"
    # paper/0.25 has the best val FDE; exact/0.5 is within the 1 mm tie, with a lower ADE
    fdes = {("exact", 0.5): 0.4405, ("paper", 0.25): 0.440, ("exact", 0.0): 0.47}
    for (target, lam), fde in fdes.items():
        for s in SCENES:
            res = _eval([2], 0.2 if target == "exact" else 0.25)
            res["results"]["2"]["min_fde"]["mean"] = fde
            _put(
                cpu,
                f"{s}/{run_name(target, lam)}.json",
                res,
                run_name(target, lam),
                split="val",
            )
    # an incomplete configuration (one scene missing) takes no part
    res = _eval([2], 0.1)
    res["results"]["2"]["min_fde"]["mean"] = 0.1
    _put(cpu, "eth/inc.json", res, run_name("paper", 0.75), split="val")
    cands = candidates(ResultIndex.open(cpu))
    assert {(c.target, c.lam) for c in cands} == set(fdes)
    best = choose(cands)
    assert best is not None and (best.target, best.lam) == ("exact", 0.5)
    assert choose(
        [Candidate("exact", 0.75, 0.2, 0.4), Candidate("exact", 0.25, 0.2, 0.4)]
    ) == Candidate("exact", 0.25, 0.2, 0.4)
    assert choose([]) is None
    # the drivers' entry point: not before all eight configurations are complete
    from tools.report.sweep import main as choose_main

    assert choose_main([str(cpu)]) == 1


def test_the_choice_is_printed_once_every_configuration_is_complete(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cddm.data.ethucy import SCENES
    from tools.report.sweep import LAMBDAS, TARGETS, main, run_name

    cpu = tmp_path / "cpu"
    for target in TARGETS:
        for lam in LAMBDAS:
            for s in SCENES:
                res = _eval([2], 0.2)
                # paper / 0.75 is best by val minFDE at K=2
                fde = 0.40 if (target, lam) == ("paper", 0.75) else 0.45
                res["results"]["2"]["min_fde"]["mean"] = fde
                name = run_name(target, lam)
                _put(cpu, f"{s}/{name}.json", res, name, split="val")
    assert main([str(cpu)]) == 0
    assert capsys.readouterr().out == "paper\t0.75\n"


def test_the_sweep_section_shows_every_configuration_and_the_choice(tmp_path: Path) -> None:
    from cddm.data.ethucy import SCENES
    from tools.report.sweep import LAMBDAS, TARGETS, run_name, sweep_section

    full = tmp_path / "full"
    assert sweep_section(tmp_path) == []  # nothing swept yet
    for target in TARGETS:
        for lam in LAMBDAS:
            for s in SCENES:
                if (target, lam, s) == ("paper", 0.75, "zara2"):
                    continue  # one cell missing: no average, no choice yet
                res = _eval([4, 2], 0.2)
                res["results"]["2"]["min_fde"]["mean"] = 0.40 if lam == 0.25 else 0.45
                name = run_name(target, lam)
                _put(full, f"{s}/{name}.json", res, name, split="val")
    text = "\n".join(sweep_section(tmp_path))
    assert "| exact | 0.25 | 2 | 0.202 / 0.400 |" in text
    assert "| paper | 0.75 | 2 | " in text and text.count(" – |") == 4  # zara2, average: K=4, 2
    assert "not yet (7 of 8" in text and "Vehicles" not in text
    assert "minFDE20, m, 10 val windows)" in text  # as the results say
    res = _eval([4, 2], 0.2)
    name = run_name("paper", 0.75)
    _put(full, f"zara2/{name}.json", res, name, split="val")
    text = "\n".join(sweep_section(tmp_path))
    assert "**target exact, lambda 0.25**" in text and "0.202 / 0.400)" in text


def test_nuscenes_chooses_on_its_own_val_split(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.report.sweep import LAMBDAS, TARGETS, main, run_name

    cpu = tmp_path / "cpu"
    for target in TARGETS:
        for lam in LAMBDAS:
            res = _eval([2], 0.5)
            fde = 0.9 if (target, lam) == ("exact", 0.25) else 1.0
            res["results"]["2"]["min_fde"]["mean"] = fde
            name = run_name(target, lam)
            _put(cpu, f"nuscenes/{name}.json", res, name, split="val")
    assert main([str(cpu)]) == 1  # the pedestrians' rule still waits for its five scenes
    capsys.readouterr()
    assert main([str(cpu), "--scenes", "nuscenes"]) == 0
    assert capsys.readouterr().out == "exact\t0.25\n"


def test_sampler_benchmark_section_marks_each_goal(tmp_path: Path) -> None:
    from tools.report.bench import write_benchmarks

    def row(steps: int, agents: int, fused_ms: float, plan_ms: float) -> dict:
        ms = {"fused": fused_ms, "plan": plan_ms, "module": plan_ms}
        return {
            "steps": steps,
            "agents": agents,
            "median_ms": ms,
            "p90_ms": ms,
            "plan_over_fused": plan_ms / fused_ms,
            "gflop": 1.0,
            "limit_ms": 1.0,
            "fused_gflops": 1.0,
            "max_abs_diff_m": 1e-6,
        }

    bench = {
        "machine": {"cpu": "X", "cores": 2, "torch": "t"},
        "model": "pedestrian",
        "registry": "registry",
        "samples": 20,
        "neighbours": 5,
        "gemm_best_gflops": 60.0,
        "wall_s": 3.0,
        "load_average": {"start": 0.1, "end": 0.2},
        # single K=2 met; the scene fast enough but not 3.5x the plan: NOT met
        "rows": [row(2, 1, 0.5, 3.0), row(2, 64, 20.0, 60.0), row(4, 1, 1.5, 5.0)],
    }
    (tmp_path / "bench_sampler.json").write_text(json.dumps(bench))
    out = write_benchmarks(tmp_path, tmp_path / "benchmarks.md")
    assert out is not None
    lines = [
        ln
        for ln in out.read_text().splitlines()
        if ln.startswith("| 2 |") or ln.startswith("| 4 |")
    ]
    assert lines[0].endswith("<= 0.6 ms: met |")
    assert lines[1].endswith("<= 25 ms and >= 3.5x the plan: NOT met |")
    assert lines[2].endswith("<= 1.1 ms: NOT met |")


def test_served_benchmark_section_marks_each_goal(tmp_path: Path) -> None:
    from tools.report.bench import write_benchmarks

    def lat(p50: float) -> dict:
        return {"p50": p50, "p90": p50 + 1, "p99": p50 + 2, "n": 100}

    bench = {
        "machine": {"cpu": "X", "cores": 2},
        "wall_s": 10.0,
        "block_s": 6.0,
        "load_average": {"start": 0.1, "end": 0.2},
        "low_rate": {"rest/fused": lat(2.0), "grpc/fused": lat(2.6), "rest/torch": lat(5.0)},
        "scene": {"rest": lat(29.0), "grpc": lat(31.0)},
        "sweep": [
            {"connections": 8, "achieved_rps": 900, "p50": 5, "p99": 20, "ok": 4500},
            {"connections": 16, "achieved_rps": 1000, "p50": 9, "p99": 40, "ok": 5000},
            {"connections": 24, "achieved_rps": 1100, "p50": 9, "p99": 45, "ok": 5500, "non2xx": 3},
            {"connections": 32, "achieved_rps": 1700, "p50": 30, "p99": 80, "ok": 8500},
        ],
        "raw_agents_per_s": 1200.0,
    }
    (tmp_path / "bench_served.json").write_text(json.dumps(bench))
    out = write_benchmarks(tmp_path, tmp_path / "benchmarks.md")
    assert out is not None
    text = out.read_text()
    assert "| rest | fused | 2.00 | 3.00 | 4.00 | 100 | <= 3 ms: met |" in text
    assert "| grpc | fused | 2.60 | 3.60 | 4.60 | 100 | <= 2.5 ms: NOT met |" in text
    assert "| rest | 29.00 | 30.00 | 31.00 | 100 | <= 30 ms: met |" in text
    assert "| grpc | 31.00 | 32.00 | 33.00 | 100 | <= 30 ms: NOT met |" in text
    # 1,000/s is the best step within p99 50 ms without failures: under 1,500 but 0.83 of
    # the raw rate
    assert "1000 agent-predictions/s (goal >= 1500: NOT met)" in text
    assert "served / raw 0.83 (goal >= 0.8: met)" in text


def test_overload_section_marks_each_goal(tmp_path: Path) -> None:
    from tools.report.bench import write_benchmarks

    def lat(p50: float, p99: float) -> dict:
        return {"p50": p50, "p90": p99, "p99": p99, "n": 50}

    bench = {
        "machine": {"cpu": "X", "cores": 2},
        "wall_s": 70.0,
        "unloaded": lat(2.0, 3.0),
        "heavy": {"big": {"status": 200, "ms": 1800.0}, "small_during": lat(2.5, 7.0)},
        "overload": {
            "offered_per_s": 99.0,
            "seconds": 60.0,
            "scene_saturation_per_s": 33.0,
            "server_alive": True,
            "answers": {"200": 900, "429": 4000, "500": 1},
            "admitted": lat(500.0, 990.0),
            "shed": lat(1.0, 2.0),
            "recovered_after_s": 0.5,
        },
    }
    (tmp_path / "bench_overload.json").write_text(json.dumps(bench))
    text = write_benchmarks(tmp_path, tmp_path / "benchmarks.md").read_text()
    assert "p99 7.00 ms (goal <= 2x the unloaded p99 = 6.00 ms: NOT met)" in text
    assert "no other status: NOT met" in text  # one 500
    assert "p99 990 ms (goal <= 1000 ms: met)" in text
    assert "0.50 s after the overload (goal <= 2 s: met)" in text


def test_nuscenes_section_puts_ours_beside_the_paper_with_targets(tmp_path: Path) -> None:
    results = tmp_path / "results"
    results.mkdir()
    radius = {
        "split": "val",
        "samples": 4936,
        "benchmark_windows": {"train": 19299, "val": 4936, "test": 5466},
        "close_m": 10.0,
        "recall_goal": 0.95,
        "rows": [
            {"radius_m": 30.0, "neighbours_mean": 1.8, "neighbours_p95": 6.0,
             "neighbours_max": 11, "close_vehicles": 2812, "recall": 0.909},
            {"radius_m": 40.0, "neighbours_mean": 2.3, "neighbours_p95": 8.0,
             "neighbours_max": 13, "close_vehicles": 2812, "recall": 0.964},
        ],
        "chosen_radius_m": 40.0,
        "configured_radius_m": 40.0,
        "wall_s": 9.0,
    }  # fmt: skip
    (results / "nuscenes_radius.json").write_text(json.dumps(radius))
    out = tmp_path / "docs" / "results.md"
    text = write_results(results, out).read_text()
    assert "train 19,299 / val 4,936 / test 5,466" in text and "**40 m**" in text
    assert "| CDDM (H=16) | 2 | 0.69 / 0.96 | not run yet |" in text
    assert not (out.parent / "nuscenes_steps.png").exists()  # nothing of ours to draw
    test = results / "full" / "nuscenes" / "test"
    test.mkdir(parents=True)
    # CDDM at K=2 inside the paper's row, at K=4 outside it; the teacher at 128 inside
    k2 = _eval([2], 0.3)  # 0.302 / 0.6
    for m, se in (("min_ade", 0.0123), ("min_fde", 0.0234)):
        k2["results"]["2"][m]["window_se"] = se
    (test / "cddm-k2.json").write_text(json.dumps(k2))
    # per-window errors of CDDM and PD at K=2 on the same 4 windows: a paired difference
    (test / "pd-k2.json").write_text(json.dumps(_eval([2], 0.35)))
    for run, first in (("cddm", 1.0), ("pd", 1.5)):
        ade = torch.tensor([first, 2.0, 3.0, 4.0])
        errors = {(2, 0): {"min_ade": ade, "min_fde": 2 * ade}}
        save_window_errors(test / f"{run}-k2.windows.safetensors", np.arange(4), errors)
    (test / "cddm-k4.json").write_text(json.dumps(_eval([4], 0.58)))  # 0.584 / 1.16
    (test / "baseline-k128.json").write_text(json.dumps(_eval([128], 0.2)))  # 0.328 / 0.4
    text = write_results(results, out).read_text()
    assert (
        "| CDDM (H=16) | 2 | 0.69 / 0.96 | 0.302 / 0.600 (± 0.012 / 0.023) | 10 of 364 | 3 | "
        "0.0 min | <= 0.69 / 0.96: met |" in text
    )
    assert "| CDDM (H=16) | 4 | 0.59 / 0.95 | 0.584 / 1.160 |" in text and "NOT met" in text
    assert "| Baseline (H=256) | 128 | 0.47 / 0.76 | 0.328 / 0.400 |" in text
    # the teacher on the whole split, once it exists, instead of the test stage's subset
    (test / "baseline-all-k128.json").write_text(json.dumps(_eval([128], 0.1, windows=364)))
    whole = write_results(results, out).read_text()
    assert "| Baseline (H=256) | 128 | 0.47 / 0.76 | 0.228 / 0.200 | 364 of 364 |" in whole
    (test / "baseline-all-k128.json").unlink()
    assert "| PD (H=16) | 4 | 0.62 / 1.09 | not run yet |" in text
    # differences -0.5, 0, 0, 0 (FDE twice that): mean -0.125, standard error 0.25 / 2
    assert "- K=2, CDDM - PD: -0.125 ± 0.125 / -0.250 ± 0.250 m." in text
    assert "CDDM - DDIM" not in text  # no per-window errors of DDIM
    assert (out.parent / "nuscenes_steps.png").stat().st_size > 0
    # every K of every student in one table, with the teacher's retention (its error
    # over the student's): the teacher 0.328 / 0.4 against CDDM K=2's 0.302 / 0.6
    assert "| 2 | – | 0.352 / 0.700 (93% / 57%) | 0.302 / 0.600 (109% / 67%) |" in text
    assert "| 4 | – | – | 0.584 / 1.160 (56% / 34%) |" in text and "\n| 8 | " not in text
    assert "Constant velocity" not in text
    cv = {"nuscenes": {s: {"ade": 1.5, "fde": 3.25, "windows": 5466} for s in ("val", "test")}}
    (results / "cv_baseline.json").write_text(json.dumps(cv))
    text = write_results(results, out).read_text()
    assert (
        "| Constant velocity (no parameters, one future) | – | – | 1.500 / 3.250 | 5,466 |" in text
    )


def test_nuscenes_teacher_gap_pairs_the_teacher_with_the_students(tmp_path: Path) -> None:
    from tools.report.nuscenes import _teacher_gap

    results = tmp_path / "results"
    test = results / "full" / "nuscenes" / "test"
    test.mkdir(parents=True)
    assert _teacher_gap(results) == []  # no teacher on the whole split yet
    windows = np.arange(4)
    teacher = torch.tensor([1.0, 2.0, 3.0, 4.0])  # mean 2.5
    res = _eval([128], 0.6, windows=4)  # 0.728 / 1.2: above the target 0.52 / 0.84
    (test / "baseline-all-k128.json").write_text(json.dumps(res))
    errors = {(128, 0): {"min_ade": teacher, "min_fde": 2 * teacher}}
    save_window_errors(test / "baseline-all-k128.windows.safetensors", windows, errors)
    # DDIM K=64: 0.1 worse than the teacher on every window at seed 0 (seed 1 unshared)
    (test / "ddim-k64.json").write_text(json.dumps(_eval([64], 0.7, windows=4)))
    ddim = {(64, s): {"min_ade": teacher + 0.1 * (s + 1), "min_fde": 2 * teacher} for s in (0, 1)}
    save_window_errors(test / "ddim-k64.windows.safetensors", windows, ddim)
    # CDDM K=2 on other windows: not paired
    (test / "cddm-k2.json").write_text(json.dumps(_eval([2], 0.7, windows=3)))
    cddm = {(2, 0): {"min_ade": teacher[:3], "min_fde": teacher[:3]}}
    save_window_errors(test / "cddm-k2.windows.safetensors", np.arange(3), cddm)
    log = [
        {"event": "epoch", "epoch": e, "val_min_ade": 0.6 - 0.01 * e, "val_min_fde": 1.0}
        for e in range(1, 10)
    ]
    root = results / "full" / "nuscenes"
    (root / "teacher_log.jsonl").write_text("\n".join(json.dumps(e) for e in log))
    student = [{"event": "epoch", "epoch": 3, "val_min_ade": 0.55, "val_min_fde": 0.9}]
    (root / "student_log.jsonl").write_text(json.dumps(student[0]))
    text = "\n".join(_teacher_gap(results))
    # -0.1 on every window (standard error 0), against the student's 2.6 at seed 0
    assert (
        "the table above): -0.100 ± 0.000 / +0.000 ± 0.000 m (-3.8% / +0.0% of its errors)." in text
    )
    assert "CDDM student" not in text
    assert "all 4 test windows and the teacher's sampling seed (0)" in text
    assert "teacher's best is 0.510 / 1.000 (epoch 9)" in text
    assert "student's 0.550 / 0.900 (epoch 3)" in text
    assert "first 6 epochs was 0.540 / 1.000" in text and "moved it by -0.030 / +0.000 m" in text
    # 0.728 / 1.2 against 0.52 / 0.84, and the width's 0.1 / 0 m (in metres, both)
    assert "fall a further 0.208 / 0.360 m (28.6% / 30.0% of its errors)." in text
    assert "Its 16x wider denoiser buys 0.100 / 0.000 m over the pretrained H=16 student" in text
    assert "A map encoder is outside what this data allows." in text
    # what was tried on val is named only where its results are; the log's 9 epochs
    # are not the paper's budget
    assert "Tried on val" not in text and "the paper's budget" not in text
    (results / "mirror_ab").mkdir()
    assert "Tried on val to narrow it, in the sections above: mirrored training windows." in (
        "\n".join(_teacher_gap(results))
    )
    # a teacher that meets its target gets no explanation of a miss
    res["results"]["128"]["min_ade"]["mean"] = res["results"]["128"]["min_fde"]["mean"] = 0.5
    (test / "baseline-all-k128.json").write_text(json.dumps(res))
    assert "would have to fall" not in "\n".join(_teacher_gap(results))


def test_nuscenes_frame_table_compares_with_the_pedestrians_recipe(tmp_path: Path) -> None:
    """scripts/frame_ab.py's runs: each variant's val score and its change against the
    world frame / velocity target; none: no table."""
    results = tmp_path / "results"
    (results / "frame_ab").mkdir(parents=True)
    radius = {
        "split": "val", "samples": 10, "close_m": 10.0, "recall_goal": 0.95,
        "benchmark_windows": {"train": 1, "val": 2, "test": 3},
        "rows": [{"radius_m": 40.0, "neighbours_mean": 2.3, "neighbours_p95": 8.0,
                  "neighbours_max": 13, "close_vehicles": 5, "recall": 0.96}],
        "chosen_radius_m": 40.0, "configured_radius_m": 40.0, "wall_s": 1.0,
    }  # fmt: skip
    (results / "nuscenes_radius.json").write_text(json.dumps(radius))
    out = tmp_path / "docs" / "results.md"
    assert "### Frame and target" not in write_results(results, out).read_text()

    def run(frame: str, target: str, ade: float, fde: float) -> None:
        r = {
            "frame": frame, "target": target, "val": {"min_ade": ade, "min_fde": fde},
            "eval_windows": 1024, "eval_steps": 8, "best_epoch": 6, "epochs": 6,
            "windows_per_epoch": 16384, "batch_size": 256, "preset": "full",
            "train_seconds": 1500.0, "eval_seconds": 300.0, "threads": 1,
            "machine": {"cpu": "Test CPU"},
        }  # fmt: skip
        (results / "frame_ab" / f"{frame}-{target}.json").write_text(json.dumps(r))

    run("heading", "cv-residual", 0.6, 1.0)
    run("world", "velocity", 0.8, 1.25)
    text = write_results(results, out).read_text()
    assert "### Frame and target (val)" in text and "Test CPU" in text
    assert "| world | velocity | 0.800 / 1.250 | – | 6 of 6 | 30 min |" in text
    assert "| heading | cv-residual | 0.600 / 1.000 | -25% / -20% | 6 of 6 | 30 min |" in text
    assert text.index("| world | velocity") < text.index("| heading | cv-residual")


@pytest.mark.parametrize("gain", [0.10, 0.02])
def test_nuscenes_mirror_table_pairs_the_arms_and_applies_its_rule(
    tmp_path: Path, gain: float
) -> None:
    """scripts/frame_ab.py --mirror: both arms' val scores, their paired difference on
    the same windows, and the rule's verdict from the measured gain; without the
    per-window errors of both arms, no section."""
    from tools.report.nuscenes import MIRROR_GAIN, _mirror_table

    root = tmp_path / "results" / "mirror_ab"
    root.mkdir(parents=True)
    assert _mirror_table(root.parent) == []
    windows = np.arange(5)
    base_ade = torch.tensor([0.4, 0.5, 0.6, 0.7, 0.8])
    base_fde = 2 * base_ade
    for mirror in (False, True):
        scale = 1.0 - gain if mirror else 1.0
        ade, fde = base_ade * scale, base_fde * (1.0 - gain / 2 if mirror else 1.0)
        name = "heading-cv-residual" + ("-mirror" if mirror else "")
        r = {
            "frame": "heading", "target": "cv-residual", "mirror": mirror,
            "val": {"min_ade": float(ade.mean()), "min_fde": float(fde.mean())},
            "eval_windows": 5, "eval_steps": 8, "best_epoch": 6, "epochs": 6,
            "windows_per_epoch": 16384, "batch_size": 256, "preset": "full",
            "train_seconds": 1500.0, "eval_seconds": 300.0, "threads": 1,
            "machine": {"cpu": "Test CPU"},
        }  # fmt: skip
        (root / f"{name}.json").write_text(json.dumps(r))
        if mirror:
            assert _mirror_table(root.parent) == []  # its per-window errors not written yet
        save_window_errors(
            root / f"{name}.windows.safetensors",
            windows,
            {(8, 0): {"min_ade": ade, "min_fde": fde}},
        )
    text = "\n".join(_mirror_table(root.parent))
    assert "| as recorded | 0.600 / 1.200 | 6 of 6 | 30 min |" in text
    assert f"| half mirrored | {0.6 * (1 - gain):.3f} / " in text
    assert f"paired over the 5 val windows (seed 0, K=8): {-0.6 * gain:+.3f} ± " in text
    assert f"({-gain:+.1%} of the minADE20)" in text
    verdict = "so it is retrained with them" if gain >= MIRROR_GAIN else "keeps the windows as"
    assert verdict in text
    assert "load average" not in text  # not recorded: not claimed
    for i, name in enumerate(("heading-cv-residual", "heading-cv-residual-mirror")):
        r = json.loads((root / f"{name}.json").read_text())
        r["load_average"] = {"start": 1.0 + i, "end": 2.0}
        (root / f"{name}.json").write_text(json.dumps(r))
    assert "load average 1.0 to 2.0 and 2.0 to 2.0 (start to end)" in "\n".join(
        _mirror_table(root.parent)
    )
    r["threads"] = 2  # the mirrored arm run otherwise: no comparison
    (root / "heading-cv-residual-mirror.json").write_text(json.dumps(r))
    text = "\n".join(_mirror_table(root.parent))
    assert "differ in threads: not compared" in text and "paired" not in text


def test_round_schedule_section_compares_each_cap_with_the_preset(tmp_path: Path) -> None:
    from tools.report.round_schedule import section

    root = tmp_path / "round_schedule"
    assert section(root) == []  # nothing run yet

    def score(ade: float, fde: float, k: int) -> dict[str, object]:
        metric = {"min_ade": {"mean": ade, "std": 0.002}, "min_fde": {"mean": fde, "std": 0.004}}
        return {"windows_evaluated": 1024, "results": {str(k): metric}}

    for cap, its, k2 in ((4000, (600, 700), (0.30, 0.60)), (800, (800, 500), (0.27, 0.54))):
        run = root / f"cap{cap}"
        run.mkdir(parents=True)
        ran = DistillConfig(iterations=cap, val_every=100, round_patience=4, round_min_delta=0.01)
        (run / "config.json").write_text(json.dumps({"distill_config": ran.to_dict()}))
        for n, (k, it) in enumerate(zip((64, 32), its, strict=True), start=1):
            (run / f"round{n}-k{k}.json").write_text(json.dumps({"iterations": it, "seconds": 60}))
        (run / "val-k2.json").write_text(json.dumps(score(*k2, 2)))
        if cap == 800:  # its K=4 score not in yet
            continue
        (run / "val-k4.json").write_text(json.dumps(score(0.25, 0.5, 4)))
    (root / "cap100").mkdir()  # no round finished: not shown
    rows = [line for line in section(root) if line.startswith("| ") and "iterations |" in line]
    assert rows == [
        "| 800 iterations | 800, 500 (2 rounds) | 2 min | not run yet | "
        "0.270 / 0.540 (± 0.002 / 0.004) | -10.0% (ADE + FDE) |",
        "| 4,000 iterations | 600, 700 (2 rounds) | 2 min | 0.250 / 0.500 (± 0.002 / 0.004) | "
        "0.300 / 0.600 (± 0.002 / 0.004) | – |",
    ]
    assert any("1024 val windows" in line for line in section(root))
    # the stop rule the runs' records say, not the preset's of today
    assert any("every 100 iterations, patience 4, 1.00% minimum gain" in x for x in section(root))
    assert "- 800: not complete yet." in section(root)
    (root / "cap800" / "val-k4.json").write_text(json.dumps(score(0.255, 0.51, 4)))
    assert "- 800: K=2 -10.0%, K=4 +2.0% against the preset's: not adopted; the preset stays." in (
        section(root)
    )
    (root / "cap800" / "val-k4.json").write_text(json.dumps(score(0.25, 0.505, 4)))
    assert "- 800: K=2 -10.0%, K=4 +0.7% against the preset's: adopted." in section(root)


def test_full_test_section_marks_every_issue_target(tmp_path: Path) -> None:
    from tools.report.full_test import full_test_section

    def result(ade: float, fde: float, ks: tuple[int, ...], n: int = 100, se: bool = False) -> str:
        res: dict[str, Any] = {
            str(k): {"min_ade": {"mean": ade}, "min_fde": {"mean": fde}, "seconds": 60.0}
            for k in ks
        }
        if se:  # the teacher's: the average's is sqrt(5 x 0.01^2) / 5 = 0.0045 (FDE 0.0089)
            for r in res.values():
                r["min_ade"]["window_se"], r["min_fde"]["window_se"] = 0.01, 0.02
        out: dict[str, Any] = {"results": res, "windows_evaluated": n, "windows_total": 400}
        if not se:  # the students' results say where they ran; the teacher's predate that
            out["machine"] = {"cpu": "Test CPU", "cores": 2, "threads": 1}
        return json.dumps(out)

    lines = full_test_section(tmp_path)
    assert any("No pedestrian (ETH-UCY) paper-budget model has been evaluated" in x for x in lines)
    assert sum("not measured yet" in line for line in lines) == 6
    for scene in SCENES:
        test = tmp_path / "full" / scene / "test"
        test.mkdir(parents=True)
        (test / "baseline-k128.json").write_text(result(0.25, 0.44, (128,), n=256, se=True))
        (test / "ddim.json").write_text(result(0.30, 0.55, (4, 2)))
        for k in (4, 2):
            (test / f"pd-k{k}.json").write_text(result(0.27, 0.46, (k,)))
            # CDDM: ahead of DDIM, not of PD on FDE at K=2; K=2 within the ADE goal only
            fde = 0.45 if k == 4 else 0.50
            (test / f"cddm-k{k}.json").write_text(result(0.26, fde, (k,)))
        for run, first in (("cddm", 1.0), ("pd", 1.5)):  # per scene: -0.25 +- 0.25 at K=2
            ade = torch.tensor([first, 2.0])
            errors = {(2, 0): {"min_ade": ade, "min_fde": 2 * ade}}
            save_window_errors(test / f"{run}-k2.windows.safetensors", np.arange(2), errors)
    lines = full_test_section(tmp_path, tmp_path / "docs")
    text = "\n".join(lines)
    assert "| eth | ours Baseline | 0.250 / 0.440 | – |" in text
    assert "| 256 of 400 |" in text and "| average | ours CDDM |" in text
    # the results say no precision: fp32 (from before the field was resolved)
    teacher = "- Teacher H=256 at 128 steps (sampled in fp32) <= 0.26 / 0.46, ours 0.250 / 0.440"
    assert f"{teacher} (± 0.004 / 0.009 over the windows): met." in lines
    # beside it, the paper's average with its ETH row divided by MID's 0.6: context only
    at = lines.index(f"{teacher} (± 0.004 / 0.009 over the windows): met.")
    assert "(0.291 / 0.513 m;" in lines[at + 1] and lines[at + 1].endswith("-14% / -14%.")
    # sampling time per method (60 s a K a scene) and the machines the results name
    timing = next(line for line in lines if line.startswith("Sampling time"))
    assert "Baseline 5 min, DDIM 10 min, PD 10 min, CDDM 10 min;" in timing
    assert "Machines: Test CPU, 2 cores, 1 torch thread(s); not recorded by eth Baseline," in timing
    assert "- CDDM H=16 at K=4 <= 0.27 / 0.47, ours 0.260 / 0.450: met." in lines
    assert "- CDDM H=16 at K=2 <= 0.28 / 0.49, ours 0.260 / 0.500: NOT met." in lines
    retention = next(line for line in lines if line.startswith("- Retention"))
    assert retention.endswith("ours 96.2% / 88.0%: NOT met.")
    assert not any("teacher's own windows" in line for line in lines)  # it kept none
    ahead = [line for line in lines if "ahead of PD and DDIM" in line]
    assert (
        ahead[0].startswith("- CDDM 0.260 / 0.450 ahead of PD and DDIM at K=4")
        and ": met;" in ahead[0]
    )
    assert ": NOT met;" in ahead[1] and "PD 0.270 / 0.460 (-0.010 / +0.040 m)" in ahead[1]
    # the five scenes' paired differences: mean -0.25, standard error sqrt(5 x 0.25^2) / 5
    assert ahead[1].endswith("standard error): PD -0.250 ± 0.112 / -0.500 ± 0.224 m.")
    assert "paired" not in ahead[0]  # none kept at K=4
    assert (tmp_path / "docs" / "full_test_steps.png").is_file()
    # the retention again over only the windows the teacher sampled (here window 1)
    for scene in SCENES:
        t = torch.tensor([0.2])
        errors = {(128, 0): {"min_ade": t, "min_fde": 2 * t}}
        test = tmp_path / "full" / scene / "test"
        save_window_errors(test / "baseline-k128.windows.safetensors", np.array([1]), errors)
    same = next(x for x in full_test_section(tmp_path) if "teacher's own windows" in x)
    assert "(CDDM 2.000 / 4.000 there" in same and same.endswith("12.5% / 11.0%: NOT met.")


def test_every_heading_of_the_page_follows_a_blank_line() -> None:
    from tools.report.results import spaced

    assert spaced(["# A", "text", "### B", "", "## C", "x"]) == [
        "# A",
        "text",
        "",
        "### B",
        "",
        "## C",
        "x",
    ]
    assert spaced(["```console", "$ a", "# a comment", "```"])[2] == "# a comment"
    assert spaced(["a", "", "", "", "b"]) == ["a", "", "b"]


def test_an_entry_whose_result_is_still_in_progress_is_left_out(tmp_path: Path, capsys) -> None:
    """`cddm evaluate --out X` appends its manifest entries before it writes X: killed in
    between, X is missing and its progress is in X.partial/. The report leaves that entry
    out (saying so) until the rerun writes X; an entry whose file is simply missing is
    still an error."""
    from cddm.eval.manifest import ManifestError

    cpu = tmp_path / "cpu"
    _put(cpu, "eth/ddim.json", _eval([2], 0.3), "ddim")
    _put(cpu, "eth/cddm.json", _eval([2], 0.2), "cddm")
    (cpu / "eth/cddm.json").unlink()
    (cpu / "eth/cddm.json.partial").mkdir()
    index = ResultIndex.open(cpu)
    assert {e.run for e in index.entries} == {"ddim"}
    assert "eth/cddm.json is not written yet" in capsys.readouterr().err
    (cpu / "eth/cddm.json.partial").rmdir()
    with pytest.raises(ManifestError, match=r"eth/cddm\.json, which is missing"):
        ResultIndex.open(cpu)


def test_full_extras_tables_iv_to_vi(tmp_path: Path) -> None:
    from tools.report.full_extras import full_extras_section

    results = tmp_path / "results"
    assert full_extras_section(results) == []  # nothing run on ETH yet
    eth = results / "full" / "eth"
    (eth / "test").mkdir(parents=True)
    (eth / "extras").mkdir()
    (eth / "test" / "cddm-k4.json").write_text(json.dumps(_eval([4], 0.3)))  # 0.304 / 0.6
    (eth / "test" / "cddm-k2.json").write_text(json.dumps(_eval([2], 0.3)))  # 0.302 / 0.6
    (eth / "extras" / "cddm-h64-k2.json").write_text(json.dumps(_eval([2], 0.25)))
    (eth / "extras" / "abl-no-init-k4.json").write_text(json.dumps(_eval([4], 0.5)))
    (eth / "extras" / "bestof-n5-k4.json").write_text(json.dumps(_eval([4], 0.4)))
    text = "\n".join(full_extras_section(results))
    assert "(not chosen yet) at other denoiser widths" in text
    # Table IV: counted parameters and FLOPs beside the paper's; H=16 from the test job
    assert "| 16 | 153K | 52K (56K) | 5.29M | 0.304 / 0.600 | 0.46 / 0.69 | 4.10M | " in text
    assert "| 64 | 153K | 433K (526K) |" in text and "| 0.252 / 0.500 | 0.51 / 0.72 |" in text
    assert "| 256 | 153K | 5,389K (9,043K) |" in text and "not run yet" in text
    assert "training precision" not in text  # no chain's record yet
    cfg = {"config": {"precision": "fp32"}}
    (eth / "extras" / "cpd-h64-train.json").write_text(json.dumps(cfg | {"rounds": [{}]}))
    rounds = [{"student_precision": "fp32"}, {"student_precision": "bf16"}]
    (eth / "extras" / "cpd-h256-train.json").write_text(json.dumps(cfg | {"rounds": rounds}))
    text = "\n".join(full_extras_section(results))
    assert "training precision: H=256 bf16, H=64 fp32, H=16 fp32" in text  # as the last round
    # Table V: the ablation run, the others pending, CDDM itself from the test job
    assert (
        "(random init, one round from the 8-step teacher) | 0.504 / 1.000 | 0.60 / 0.76 |" in text
    )
    assert "| without data regularisation (lambda = 0) | not run yet | 0.52 / 0.73 |" in text
    assert "| CDDM (all components) | 0.304 / 0.600 | 0.46 / 0.69 |" in text
    # Table VI: N = 5 from the extras, N = 20 the test job's row
    assert "| 5 | 0.404 / 0.800 | 0.71 / 1.28 | not run yet | 0.71 / 1.26 |" in text
    assert "| 20 | 0.304 / 0.600 | 0.46 / 0.69 | 0.302 / 0.600 | 0.49 / 0.74 |" in text


def test_the_full_presets_cpd_iteration_is_shown_with_its_command_less_the_paused_pids(
    tmp_path: Path,
) -> None:
    from tools.report.training_speed import _cpd_full, _targets

    assert _cpd_full(tmp_path) == []

    def step(s: float, x: float) -> dict:
        return {"status": "ok", "median_s": s, "speedup": x, "gflops": 70.0 * x}

    argv = ["--threads", "1", "--kinds", "cpd", "--pause", "123", "456", "--out", "o.json"]
    bench = {
        "argv": argv,
        "threads": 1,
        "paused_pids": 2,
        "machine": {"cpu": "test cpu"},
        "settings": {"kinds": ["cpd"], "rounds_done": 3, "cpd_student_steps": 64},
        "wall_s": 120.0,
        "load": {"start": [1.5], "end": [1.0]},
        "variants": {
            "eager-fp32": {"steps": {"cpd": step(2.4, 1.0)}},
            "adopted": {"steps": {"cpd": step(2.0, 1.2)}},
            "adopted-large-bf16": {"steps": {"cpd": step(0.8, 3.0)}},
        },
    }
    bench["settings"]["batch_sizes"] = {"cpd": 256}
    (tmp_path / "bench_train_cpd.json").write_text(json.dumps(bench))
    text = "\n".join(_cpd_full(tmp_path))
    assert "`python scripts/bench_train.py --threads 1 --kinds cpd --out o.json`" in text
    assert "123" not in text and "2 processes" in text and "256 windows" in text
    assert "| adopted-large-bf16 | 0.800 | 3.00x | – |" in text
    assert "0.80 s an iteration against 2.00 s" in text and "2.50x faster" in text
    # a run of the CPD kind alone says nothing of the pretraining steps' targets
    assert _targets(bench) == []


def _image_record(path: Path, root: Path, rc: int) -> None:
    path.write_text(
        "$ deploy/test_image.sh --ci\n"
        "INFO: recorded 2026-12-24T21:40:00Z at commit abc1234; load average at the start 2.1\n"
        f"INFO: building cddm:test: podman build -f {root.resolve()}/deploy/Dockerfile .\n"
        "PASS: image size 814 MB (777 MiB) <= 900 MB\n"
        + ("FAIL: container not healthy\n" if rc else "PASS: image cddm:test: every check passed\n")
        + f"INFO: exit status {rc}\n"
    )


def test_the_image_check_block_is_the_last_record_with_no_machine_path(tmp_path: Path) -> None:
    from tools.report.image_check import BEGIN, END, write_image_check

    root, results = tmp_path / "repo", tmp_path / "results"
    root.mkdir()
    results.mkdir()
    page = tmp_path / "operations.md"
    page.write_text(f"# Ops\n\nbefore\n\n{BEGIN}\nold pasted output\n{END}\n\nafter\n")
    assert write_image_check(results, page, root) is None  # no record yet: left as it is
    assert "old pasted output" in page.read_text()
    _image_record(results / "image_check.txt", root, rc=0)
    write_image_check(results, page, root)
    text = page.read_text()
    assert "old pasted output" not in text
    assert text.startswith("# Ops\n\nbefore\n\n") and text.endswith(f"{END}\n\nafter\n")
    assert "podman build -f deploy/Dockerfile ." in text and str(root.resolve()) not in text
    assert (
        "2026-12-24T21:40:00Z, commit abc1234; the machine" in text
        and "every check passed." in text
    )
    # written again from a failed run: the page says so, and the block is replaced once
    _image_record(results / "image_check.txt", root, rc=1)
    write_image_check(results, page, root)
    text = page.read_text()
    assert "it failed (exit status 1)" in text and text.count(BEGIN) == 1


def test_the_image_check_needs_its_markers_and_a_whole_record(tmp_path: Path) -> None:
    from tools.report.image_check import BEGIN, END, write_image_check

    (tmp_path / "image_check.txt").write_text("PASS: image size 814 MB\n")  # cut short
    page = tmp_path / "ops.md"
    page.write_text("# Ops\n")
    with pytest.raises(ValueError, match=r"no .* block"):
        write_image_check(tmp_path, page, tmp_path)
    page.write_text(f"{BEGIN}\n{END}\n")
    with pytest.raises(ValueError, match="not a record"):
        write_image_check(tmp_path, page, tmp_path)


def test_operations_shows_the_recorded_image_check_as_it_was_recorded() -> None:
    from tools.report.image_check import BEGIN, END, RECORD, block

    root = Path(__file__).resolve().parent.parent
    lines = (root / "docs" / "operations.md").read_text().splitlines()
    shown = lines[lines.index(BEGIN) : lines.index(END) + 1]
    assert shown == block(root / "results" / RECORD, root)  # python -m tools.report


def test_the_budgets_cost_sums_what_each_run_recorded_once(tmp_path: Path) -> None:
    from tools.report.full_cost import full_cost_section, scene_cost

    def put(rel: str, obj: object) -> None:
        path = tmp_path / "full" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(obj))

    log = tmp_path / "full" / "eth" / "teacher_log.jsonl"
    log.parent.mkdir(parents=True)
    epochs = [
        {"event": "epoch", "epoch": 1, "seconds": 1000.0, "val_seconds": 200.0},
        {"event": "step", "epoch": 1, "loss": 0.1},
        {"event": "epoch", "epoch": 2, "seconds": 999.0},  # killed before its state save
        {"event": "epoch", "epoch": 2, "seconds": 1000.0, "val_seconds": 200.0},  # counts
    ]
    log.write_text("\n".join(json.dumps(e) for e in epochs) + "\n")
    put("eth/rounds/cpd-exact/round01-k64.json", {"seconds": 1800.0})
    put("eth/rounds/cpd-exact/config.json", {"seconds": 99999.0})  # not a round
    for target in ("exact", "paper"):  # one process trains the sweep's students
        for lam in ("lam0", "lam0.5"):
            put(f"eth/rounds/sweep-{target}/{lam}/round01-k64.json", {"seconds": 3600.0})
    put("eth/rounds/pd-exact/round01-k64.json", {"seconds": 120.0})
    put("eth/rounds/abl-no-init/round01-k4.json", {"seconds": 600.0})
    put("eth/val/ddim-k2.json", {"results": {"2": {"seconds": 30.0}}, "seconds": 31.0})
    put("eth/paired-val.json", {"wall_s": 20.0, "rows": []})
    put("eth/spread-val.json", {"rows": [{"seconds": 8.0}, {"seconds": 2.0}], "seed": 0})
    put("eth/teacher_train.json", {"seconds": 2400.0})  # the log's seconds, not again
    cost = scene_cost(tmp_path / "full" / "eth")
    assert cost == {
        "pretraining": 2400.0,
        "CPD chain": 1800.0,
        "val sweep": 3600.0,
        "PD": 120.0,
        "other distillation": 600.0,
        "evaluation": 60.0,
    }
    lost = tmp_path / "full" / "eth-lost"
    lost.mkdir()
    (lost / "superseded.txt").write_text("lost with a machine")
    (lost / "teacher_log.jsonl").write_text(json.dumps(epochs[0]) + "\n")
    text = "\n".join(full_cost_section(tmp_path))
    assert "| eth | 40 min | 30 min | 1.0 h | 2 min | 10 min | 1 min | 2.4 h |" in text
    assert "| eth-lost (lost with a machine) | 20 min |" in text
    assert "| **total kept** |" in text and "**2.4 h** |" in text
    assert "| **total** | 1.0 h |" in text and "**2.7 h** |" in text


def test_five_scene_paired_table_averages_each_scenes_paired_difference(tmp_path: Path) -> None:
    from tools.report.sweep import LAMBDAS, TARGETS, Candidate, five_scene_paired_table, run_name

    ref = Candidate("paper", 0.25, 0.0, 0.0)
    models = [run_name(t, lam) for t in TARGETS for lam in LAMBDAS] + ["pd", "ddim"]

    def write(scene: str, name: str, k: int, ade: list[float]) -> None:
        where = "val" if name in ("pd", "ddim") else "sweep"
        path = tmp_path / "full" / scene / where / f"{name}-k{k}.windows.safetensors"
        path.parent.mkdir(parents=True, exist_ok=True)
        t = torch.tensor(ade)
        save_window_errors(path, np.arange(2), {(k, 0): {"min_ade": t, "min_fde": 2 * t}})

    for i, scene in enumerate(SCENES):
        for name in models:
            for k in (4, 2):
                if name == "pd":  # PD worse by 0.1 + 0.1 i on one window of two
                    write(scene, name, k, [1.0 + 0.1 + 0.1 * i, 1.0])
                else:
                    write(scene, name, k, [1.0, 1.0])
    lines = five_scene_paired_table(tmp_path, ref)
    pd = [row for row in lines if row.startswith("| PD")]
    # per scene (0.1 + 0.1 i) / 2, mean 0.15; its se per scene (0.1 + 0.1 i) / 2, so the
    # mean's sqrt(sum of squares) / 5 = 0.0742 (FDE twice both)
    label = "PD (the exact target, lambda 0, self-distilled)"
    assert pd == [f"| {label} | {k} | +0.150 ± 0.074 | +0.300 ± 0.148 |" for k in (4, 2)]
    assert sum(row.startswith("| CDDM") for row in lines) == 14  # seven others, two K
    assert "(2 windows" not in lines[1] and "10 over the five scenes" in lines[1]
    assert lines[1].endswith("(0.0 min in all, the evaluations they found reused) on not recorded.")
    # one scene without a model's errors: no table
    (tmp_path / "full" / "zara2" / "val" / "ddim-k2.windows.safetensors").unlink()
    assert five_scene_paired_table(tmp_path, ref) == []
