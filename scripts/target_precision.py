"""How far bf16 moves CPD's targets: the frozen teacher's two half-steps with its network
in fp32 and in bf16 autocast (``DistillConfig.teacher_precision``), the same batches and
draws, at every round of a finished chain.

    CDDM_DATA_ROOT=... python scripts/target_precision.py --chain runs/full/eth/cpd-exact

For each round n (student steps K) the frozen teacher is the one round n distilled from
(the pretrained teacher for round 1, else round n-1's accelerated teacher) and the student
is round n's. Per target (exact, paper) it reports the mean square of the fp32 target,
the mean square of the bf16 target's difference from it, and that difference against the
round's own student's error on the fp32 target (what the student is trained to lower):
a ratio far below 1 means the noise bf16 adds to the targets is lost in what the student
has still to learn. It times ``round_inputs`` both ways, interleaved, and says how many
threads. Train windows only; no val, no test. Writes ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from cddm.data.ethucy import DATA_ROOT_ENV
from cddm.data.windows import load_windows
from cddm.diffusion.target import TARGETS
from cddm.eval.machine import describe
from cddm.store.checkpoint import load_checkpoint, read_card
from cddm.training.distill import PRESETS, frozen_encode, round_inputs

PRECISIONS = ("fp32", "bf16")


def rounds_of(chain: Path) -> list[tuple[int, int, Path]]:
    """(round, K, directory) of every finished round of ``chain``, in order."""
    out = []
    for d in sorted(chain.glob("round*-k*")):
        if (d / "report.json").is_file():
            n, k = d.name.removeprefix("round").split("-k")
            out.append((int(n), int(k), d))
    return out


def frozen_teacher(chain: Path, n: int, rounds: list[tuple[int, int, Path]], first: Path) -> Path:
    """The teacher round ``n`` distilled from (round 1: ``first``, checked against the
    teacher the chain's record names)."""
    if n == 1:
        named = json.loads((chain / "config.json").read_text())["teacher"]
        if read_card(first).weights_sha256 != named:
            raise SystemExit(f"{first} is not the teacher {chain} distilled from ({named[:12]})")
        return first
    (before,) = [d for m, _, d in rounds if m == n - 1]
    return before / "teacher"


def measure(
    teacher: Any, student: Any, train: Any, k: int, batches: int, seed: int
) -> dict[str, Any]:
    cfg = PRESETS["full"]
    encode, conv = frozen_encode(teacher), teacher.config.sampler
    cpu = torch.device("cpu")
    sums: dict[str, dict[str, list[float]]] = {t: {} for t in TARGETS}
    times: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    for b in range(batches):
        got = {}
        for p in PRECISIONS if b % 2 == 0 else PRECISIONS[::-1]:  # interleaved
            gen = torch.Generator().manual_seed(seed + b)
            t0 = time.perf_counter()
            got[p] = round_inputs(
                replace(cfg, teacher_precision=p),
                teacher,
                train,
                gen,
                k,
                conv,
                cpu,
                encode,
                TARGETS,
            )
            times[p].append(time.perf_counter() - t0)
        f, a = got["fp32"]
        b16 = got["bf16"][1]
        with torch.no_grad():
            for t in TARGETS:
                v_s = student.velocity(a[t].z_t, a[t].label, f)
                row = {
                    "target_ms": a[t].v_teacher.pow(2).mean().item(),
                    "bf16_diff_ms": (b16[t].v_teacher - a[t].v_teacher).pow(2).mean().item(),
                    "student_err_ms": (v_s - a[t].v_teacher).pow(2).mean().item(),
                }
                for name, v in row.items():
                    sums[t].setdefault(name, []).append(v)
    out: dict[str, Any] = {"k": k, "batches": batches, "batch_size": cfg.batch_size}
    for t in TARGETS:
        means = {name: statistics.fmean(vs) for name, vs in sums[t].items()}
        means["ratio"] = means["bf16_diff_ms"] / means["student_err_ms"]
        out[t] = means
    out["seconds"] = {p: statistics.median(v) for p, v in times.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chain", type=Path, default=Path("runs/full/eth/cpd-exact"))
    ap.add_argument("--scene", default="eth")
    ap.add_argument(
        "--teacher",
        type=Path,
        default=None,
        help="round 1's teacher (runs/full/<scene>/teacher/best)",
    )
    ap.add_argument("--batches", type=int, default=4, help="batches per round")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--out", type=Path, default=Path("results/teacher-precision_check/targets.json")
    )
    args = ap.parse_args(argv)
    root = os.environ.get(DATA_ROOT_ENV)
    if not root:
        ap.error(f"set {DATA_ROOT_ENV} to the ETH-UCY root")
    rounds = rounds_of(args.chain)
    if not rounds:
        ap.error(f"{args.chain} holds no finished round")
    torch.set_num_threads(args.threads)
    train = load_windows(Path(root), args.scene, "train", full_only=True)
    t0 = time.perf_counter()
    rows = []
    for n, k, d in rounds:
        first = args.teacher or Path(f"runs/full/{args.scene}/teacher/best")
        teacher, _ = load_checkpoint(frozen_teacher(args.chain, n, rounds, first))
        student, _ = load_checkpoint(d / "student")
        row = measure(teacher.eval(), student.eval(), train, k, args.batches, args.seed)
        rows.append({"round": n, **row})
        print(json.dumps(rows[-1]), flush=True)
    result = {
        "chain": str(args.chain),
        "scene": args.scene,
        "threads": args.threads,
        "machine": describe(),
        "wall_s": time.perf_counter() - t0,
        "load_end": os.getloadavg(),
        "rounds": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
