"""CPD's configuration chosen on val, by a rule fixed before any sweep result exists.

The rule: among target in {exact, paper} x lambda in {0, 0.25, 0.5, 0.75}, the
configuration with the lowest **val** minFDE20 at K = 2, averaged over the five
leave-one-out scenes (each scene's val split holds its training scenes); a tie
(to 1 mm) goes to the lower minADE20, then to the smaller lambda. Only complete
configurations (all five scenes evaluated) take part. The test split plays no
part; the chosen configuration is then evaluated on test once.

nuScenes (issue 14) runs its own sweep by the same rule over its one val split
(``--scenes nuscenes``), so the vehicles' benchmark does not wait for the five
pedestrian scenes; the rule was fixed before any of its sweep results existed.

Sweep results are ``cddm evaluate --split val --manifest ... --run sweep-<target>-lam<lambda>``
entries (``scripts/run_val_sweep.sh``).
"""

from __future__ import annotations

import json
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cddm.data.ethucy import SCENES
from cddm.eval.paired import (
    PAIRED_METRICS,
    Paired,
    WindowErrors,
    load_window_errors,
    mean_of_independent,
    paired_difference,
    windows_path,
)
from tools.report.index import ResultIndex
from tools.report.markdown import machine_text

TARGETS = ("exact", "paper")
LAMBDAS = (0.0, 0.25, 0.5, 0.75)
CHOICE_STEPS = 2
TIE_M = 1e-3


def run_name(target: str, lam: float) -> str:
    return f"sweep-{target}-lam{lam:g}"


@dataclass(frozen=True)
class Candidate:
    target: str
    lam: float
    val_ade: float  # five-scene average, metres
    val_fde: float


def candidates(
    idx: ResultIndex, steps: int = CHOICE_STEPS, scenes: tuple[str, ...] = SCENES
) -> list[Candidate]:
    """Every configuration whose val result exists for all ``scenes`` at ``steps``
    (its ``val_*`` the average over them)."""
    out = []
    for target in TARGETS:
        for lam in LAMBDAS:
            cells = [idx.metric(run_name(target, lam), s, steps, split="val") for s in scenes]
            if any(c is None for c in cells):
                continue
            ade = statistics.fmean(c[0]["mean"] for c in cells if c is not None)
            fde = statistics.fmean(c[1]["mean"] for c in cells if c is not None)
            out.append(Candidate(target, lam, ade, fde))
    return out


def choose(cands: list[Candidate]) -> Candidate | None:
    """The rule of the module docstring."""
    if not cands:
        return None
    best_fde = min(c.val_fde for c in cands)
    tied = [c for c in cands if c.val_fde <= best_fde + TIE_M]
    return min(tied, key=lambda c: (c.val_ade, c.lam))


def _cell(idx: ResultIndex, target: str, lam: float, scene: str, steps: int) -> str:
    m = idx.metric(run_name(target, lam), scene, steps, split="val")
    return "–" if m is None else f"{m[0]['mean']:.3f} / {m[1]['mean']:.3f}"


def _table(idx: ResultIndex, scenes: tuple[str, ...], title: str) -> list[str]:
    """One benchmark's sweep: every configuration at K = 4 and 2 per scene, the average
    over the scenes (only where all have it) and the configuration the rule chose."""
    have = any(
        idx.metric(run_name(t, lam), s, k, split="val") is not None
        for t in TARGETS
        for lam in LAMBDAS
        for s in scenes
        for k in (4, CHOICE_STEPS)
    )
    if not have:
        return []
    avg_head = " average |" if len(scenes) > 1 else ""
    lines = [
        "",
        title,
        "",
        "| target | lambda | K | " + " | ".join(scenes) + " |" + avg_head,
        "|---|---|---|" + "---|" * (len(scenes) + (len(scenes) > 1)),
    ]
    steps = (4, CHOICE_STEPS)
    avgs = {k: {(c.target, c.lam): c for c in candidates(idx, k, scenes)} for k in steps}
    for target in TARGETS:
        for lam in LAMBDAS:
            for k in steps:
                row = f"| {target} | {lam:g} | {k} | "
                row += " | ".join(_cell(idx, target, lam, s, k) for s in scenes) + " |"
                if len(scenes) > 1:
                    avg = avgs[k].get((target, lam))
                    row += " – |" if avg is None else f" {avg.val_ade:.3f} / {avg.val_fde:.3f} |"
                lines.append(row)
    cands = candidates(idx, CHOICE_STEPS, scenes)
    want = len(TARGETS) * len(LAMBDAS)
    best = choose(cands) if len(cands) == want else None
    lines.append("")
    if best is None:
        lines.append(
            f"Chosen: not yet ({len(cands)} of {want} configurations have a val result "
            f"at K = {CHOICE_STEPS} on all of {', '.join(scenes)})."
        )
    else:
        lines.append(
            f"Chosen by the rule: **target {best.target}, lambda {best.lam:g}** (val minADE20 / "
            f"minFDE20 at K = {CHOICE_STEPS}: {best.val_ade:.3f} / {best.val_fde:.3f})."
        )
    return lines


def _model_label(name: str) -> str:
    if name in ("pd", "ddim"):
        return {"pd": "PD (the exact target, lambda 0, self-distilled)", "ddim": "DDIM"}[name]
    target, lam = name.removeprefix("sweep-").split("-lam")
    return f"CDDM {target}, lambda {lam}"


def _own_se(results_root: Path, scene: str, ref: dict[str, Any]) -> str:
    """The chosen configuration's own K=2 mean's standard error over the windows."""
    path = results_root / "full" / scene / "sweep" / f"{ref['run']}-k{CHOICE_STEPS}.json"
    if not path.is_file():
        return ""
    m = json.loads(path.read_text())["results"][str(CHOICE_STEPS)]
    if "window_se" not in m["min_fde"]:
        return ""
    return (
        f" Beside it, the standard error of that configuration's own K={CHOICE_STEPS} mean over "
        f"the windows: {m['min_ade']['window_se']:.3f} / {m['min_fde']['window_se']:.3f} m."
    )


def paired_table(results_root: Path, scene: str) -> list[str]:
    """``scripts/paired_val.py``'s differences against the chosen configuration."""
    path = results_root / "full" / scene / "paired-val.json"
    if not path.is_file():
        return []
    r = json.loads(path.read_text())
    ref = r["reference"]
    rows = r["rows"]
    lines = [
        "",
        f"Paired on val (`python scripts/paired_val.py --scene {scene}`; its last run "
        f"{r['wall_s'] / 60:.1f} min on {machine_text(r.get('machine'))} beside the queue, the "
        "evaluations it finds reused): each model minus the "
        f"chosen configuration (CDDM {ref['target']}, lambda {ref['lam']:g}) on the same "
        f"{rows[0]['windows']:,} val windows and {rows[0]['seeds']} sampling seeds, each "
        "window's difference averaged over the seeds; ± its standard error over the windows. "
        f"Positive: the chosen configuration is better.{_own_se(results_root, scene, ref)}",
        "",
        "| model | K | minADE20 difference | minFDE20 difference |",
        "|---|---|---|---|",
    ]
    for row in sorted(rows, key=lambda x: (-x["k"], x["model"] in ("pd", "ddim"))):
        a, f = row["min_ade"], row["min_fde"]
        lines.append(
            f"| {_model_label(row['model'])} | {row['k']} | {a['difference']:+.3f} ± "
            f"{a['se']:.3f} | {f['difference']:+.3f} ± {f['se']:.3f} |"
        )
    return lines


def five_scene_paired_table(results_root: Path, ref: Candidate) -> list[str]:
    """Each sweep configuration, PD and DDIM minus the five-scene choice ``ref``, paired
    per scene over the same val windows and seeds (the per-window errors that
    ``scripts/paired_val.py`` keeps beside each result), then averaged over the scenes:
    the standard error of that mean of five independent differences is the root of the
    sum of their squares over five. Empty until every scene has all of them."""
    full = results_root / "full"
    ref_name = run_name(ref.target, ref.lam)

    def errors(scene: str, name: str, k: int) -> WindowErrors | None:
        where = "val" if name in ("pd", "ddim") else "sweep"
        path = windows_path(full / scene / where / f"{name}-k{k}.json")
        return load_window_errors(path) if path.is_file() else None

    models = [run_name(t, lam) for t in TARGETS for lam in LAMBDAS]
    models = [m for m in models if m != ref_name] + ["pd", "ddim"]
    rows, avg = [], None
    for k in (4, CHOICE_STEPS):
        for name in models:
            per_metric: list[list[Paired]] = [[] for _ in PAIRED_METRICS]
            for scene in SCENES:
                a, b = errors(scene, name, k), errors(scene, ref_name, k)
                if a is None or b is None:
                    return []
                for out, m in zip(per_metric, PAIRED_METRICS, strict=True):
                    out.append(paired_difference(a, k, b, k, m))
            ade, fde = (mean_of_independent(d) for d in per_metric)
            avg = ade  # its windows and seeds: the same for every row
            rows.append(
                f"| {_model_label(name)} | {k} | {ade.difference:+.3f} ± {ade.se:.3f} | "
                f"{fde.difference:+.3f} ± {fde.se:.3f} |"
            )
    if avg is None:
        return []
    runs = [full / s / "paired-val.json" for s in SCENES]
    recorded = [json.loads(r.read_text()) for r in runs if r.is_file()]
    where = sorted({machine_text(r.get("machine")) for r in recorded}) or ["not recorded"]
    wall = sum(r.get("wall_s", 0.0) for r in recorded)
    return [
        "",
        f"Paired on val, five scenes: each model minus the chosen configuration (CDDM "
        f"{ref.target}, lambda {ref.lam:g}) on the same val windows ({avg.windows:,} over the "
        f"five scenes) and {avg.seeds} sampling seeds, per scene (the per-window errors that "
        "`python scripts/paired_val.py --scene <s>` keeps), then the five scenes' mean; ± "
        "its standard error. Positive: the chosen configuration is better. Val only. The "
        f"per-window errors: the sweep's evaluations and paired_val.py's runs ({wall / 60:.1f} "
        f"min in all, the evaluations they found reused) on {'; '.join(where)}.",
        "",
        "| model | K | minADE20 difference | minFDE20 difference |",
        "|---|---|---|---|",
        *rows,
    ]


def sweep_section(results_root: Path) -> list[str]:
    """The val sweep of CPD's target and lambda (issue 11; nuScenes' own, issue 14)."""
    idx = ResultIndex.open(results_root / "full")
    ped = _table(idx, SCENES, "### Pedestrians: val, five leave-one-out scenes")
    cands = candidates(idx, CHOICE_STEPS, SCENES)
    if ped and len(cands) == len(TARGETS) * len(LAMBDAS):
        best = choose(cands)
        if best is not None:
            ped += five_scene_paired_table(results_root, best)
    veh = _table(idx, ("nuscenes",), "### Vehicles: nuScenes val (its own sweep)")
    if veh:
        veh += paired_table(results_root, "nuscenes")
    if not ped and not veh:
        return []
    windows = sorted(
        {
            e.windows_evaluated
            for e in idx.entries
            if e.split == "val" and e.run.startswith("sweep-")
        }
    )
    counted = " or ".join(f"{w:,}" for w in windows) or "–"
    return [
        "",
        "## CPD's target and lambda chosen on val (`full` preset)",
        "",
        "`scripts/run_val_sweep.sh` (nuScenes: `STAGE=sweep scripts/run_nuscenes_full.sh`): the",
        "co-distilled CPD chain (exact target, lambda 0.5), then one student per target x lambda",
        "on that chain's teachers, each round at K = 4 and 2 evaluated on val (minADE20 /",
        f"minFDE20, m, {counted} val windows). The rule, fixed before any result: the lowest val",
        f"minFDE20 at K = {CHOICE_STEPS} averaged over the scenes; a tie within 1 mm goes to the",
        "lower minADE20, then the smaller lambda. The test split plays no part.",
        *ped,
        *veh,
    ]


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.report.sweep RESULTS [--scenes ...]``: print the chosen
    ``TARGET<TAB>LAMBDA`` once every configuration has its val result on every scene
    (exit 1 until then), for the drivers that evaluate the choice on test and publish it."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("results", type=Path, help="a results directory with a manifest.jsonl")
    ap.add_argument(
        "--scenes",
        nargs="+",
        default=list(SCENES),
        help="the scenes whose val average decides (default: the five leave-one-out "
        "scenes; nuScenes: nuscenes)",
    )
    args = ap.parse_args(argv)
    scenes = tuple(args.scenes)
    cands = candidates(ResultIndex.open(args.results), scenes=scenes)
    want = len(TARGETS) * len(LAMBDAS)
    if len(cands) < want:
        print(
            f"{len(cands)} of {want} configurations have val results on all of {', '.join(scenes)}",
            file=sys.stderr,
        )
        return 1
    best = choose(cands)
    assert best is not None
    print(f"{best.target}\t{best.lam:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
