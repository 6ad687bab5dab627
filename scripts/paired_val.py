"""Paired differences on val: every CPD sweep configuration, PD and DDIM against the
configuration the val rule chooses, on the same windows and sampling seeds.

Best-of-20 errors are heavy-tailed, so a 512-window val mean moves by about
0.05 m minFDE20 with the windows drawn (its ``window_se``), more than the sweep's
configurations differ. Differences between models scored on the same windows
with the same seeds are far less noisy; this puts a standard error on each.

    CDDM_NUSCENES_ROOT=... python scripts/paired_val.py --scene nuscenes

For each configuration of the scene's val sweep (``results/full/<scene>/sweep/``)
it reads the per-window errors beside its result, or re-evaluates the checkpoint
with the result's own settings where the sweep kept none (the means must then
match the recorded ones); the PD chain's rounds and the pretrained student at
K = 4 and 2 (DDIM) are evaluated on the same windows and seeds into
``results/full/<scene>/val/``. The reference is the configuration the sweep's rule
(``tools.report.sweep``) chooses on this scene's val alone (for nuScenes, its
choice). Writes ``results/full/<scene>/paired-val.json``; val only, test unread.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tools/: run from a checkout

from cddm.cli import _data_root
from cddm.eval.evaluate import evaluate_checkpoint
from cddm.eval.machine import describe
from cddm.eval.paired import (
    PAIRED_METRICS,
    WindowErrors,
    load_window_errors,
    paired_difference,
    windows_path,
)
from cddm.store.checkpoint import read_card
from tools.report.index import ResultIndex
from tools.report.sweep import LAMBDAS, TARGETS, candidates, choose, run_name
from tools.rounds import round_checkpoint

ROOT = Path(__file__).resolve().parents[1]
STEPS = (4, 2)


def _evaluate(
    ckpt: Path, k: int, like: dict[str, Any], out: Path | None, windows: Path
) -> dict[str, Any]:
    """``ckpt`` at K on the windows and seeds of the result ``like``: the result into
    ``out`` (None: not kept), its per-window errors into ``windows``."""
    card = read_card(ckpt)
    dataset = str((card.data or {}).get("dataset", "eth_ucy"))
    res = evaluate_checkpoint(
        ckpt,
        data_root=_data_root(dataset, None),
        scene=like["scene"],
        split="val",
        steps=[k],
        seeds=like["seeds"],
        num_samples=like["num_samples"],
        max_windows=like["windows_evaluated"],
        precision=like["precision"],
        windows_out=windows,
    )
    if out is not None:
        path = Path(res["checkpoint"]["path"]).resolve()  # no path of this machine in results
        if path.is_relative_to(ROOT):
            res["checkpoint"]["path"] = str(path.relative_to(ROOT))
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2) + "\n")
    return res


def sweep_errors(results: Path, runs: Path, scene: str, name: str, k: int) -> WindowErrors:
    """The per-window errors of one sweep result, re-evaluated where none were kept."""
    out = results / "full" / scene / "sweep" / f"{name}-k{k}.json"
    recorded = json.loads(out.read_text())
    path = windows_path(out)
    if not path.is_file():
        target, lam = name.removeprefix("sweep-").split("-lam")
        sweep = runs / "full" / scene / f"sweep-{target}" / f"lam{lam}"
        tmp = path.with_name(path.name + ".again")
        again = _evaluate(round_checkpoint(sweep, "student", k), k, recorded, None, tmp)
        for m in PAIRED_METRICS:
            was, now = recorded["results"][str(k)][m]["mean"], again["results"][str(k)][m]["mean"]
            if abs(was - now) > 1e-4:
                tmp.unlink()
                raise RuntimeError(f"{out}: {m} re-evaluated {now:.5f}, recorded {was:.5f}")
        tmp.replace(path)  # the same numbers: keep their per-window errors
    return load_window_errors(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", required=True)
    ap.add_argument("--runs", type=Path, default=ROOT / "runs")
    ap.add_argument("--results", type=Path, default=ROOT / "results")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    scene = args.scene
    ref = choose(candidates(ResultIndex.open(args.results / "full"), scenes=(scene,)))
    if ref is None:
        print(f"no complete sweep configuration on {scene}'s val yet", file=sys.stderr)
        return 1
    ref_name = run_name(ref.target, ref.lam)
    run = args.runs / "full" / scene
    rows = []
    for k in STEPS:
        base = sweep_errors(args.results, args.runs, scene, ref_name, k)
        sweep_dir = args.results / "full" / scene / "sweep"
        like = json.loads((sweep_dir / f"{ref_name}-k{k}.json").read_text())
        others: list[tuple[str, WindowErrors]] = []
        for target in TARGETS:
            for lam in LAMBDAS:
                name = run_name(target, lam)
                if name != ref_name and (sweep_dir / f"{name}-k{k}.json").is_file():
                    others.append((name, sweep_errors(args.results, args.runs, scene, name, k)))
        for name, ckpt in (
            ("pd", round_checkpoint(run / "pd-exact", "student", k)),
            ("ddim", run / "student" / "best"),
        ):
            out = args.results / "full" / scene / "val" / f"{name}-k{k}.json"
            if not windows_path(out).is_file():
                _evaluate(ckpt, k, like, out, windows_path(out))
            others.append((name, load_window_errors(windows_path(out))))
        for name, errors in others:
            ade, fde = (paired_difference(errors, k, base, k, m) for m in PAIRED_METRICS)
            rows.append(
                {
                    "k": k,
                    "model": name,
                    "min_ade": {"difference": ade.difference, "se": ade.se},
                    "min_fde": {"difference": fde.difference, "se": fde.se},
                    "windows": ade.windows,
                    "seeds": ade.seeds,
                }
            )
    report = {
        "scene": scene,
        "split": "val",
        "reference": {"target": ref.target, "lam": ref.lam, "run": ref_name},
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
        "machine": describe(),
    }
    dest = args.results / "full" / scene / "paired-val.json"
    dest.write_text(json.dumps(report, indent=2) + "\n")
    print(f"{dest}: {len(rows)} paired differences against {ref_name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
