"""One-off migration: the results manifest for results evaluated before it existed.

``python -m tools.migrate_manifest`` writes ``results/cpu/manifest.jsonl`` for
the evaluation results already under ``results/cpu/<scene>/`` (refusing to
overwrite a manifest), ``--check`` verifies that an existing manifest covers
every one of them. Since then ``cddm evaluate --manifest ... --run ...`` records
every new result itself.

This is the only code that decodes the old result file names
(``[val-]<run>-<role>-k<K>.json``, ``bestof-n<N>-k<K>.json``,
``[val-]ddim-student.json``, ``teacher.json`` / ``student.json``), and only for
what the files do not say themselves: the run's name and its method. Scene,
split, seeds, N, the window count and the K of each entry are read from the
result JSON, and K is checked against the name and against the checkpoint's
recorded steps. Every other file under ``results/cpu`` must be a known
non-evaluation artifact, else the migration stops.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path
from typing import Any

from cddm.eval.manifest import MANIFEST_NAME, ManifestEntry, read_manifest

# Files under results/cpu that are not `cddm evaluate` results, and who reads them.
NOT_EVALUATIONS: tuple[tuple[str, str], ...] = (
    (r"machine\.json", "machine description (python -m cddm.eval.machine)"),
    (r"[^/]+/(teacher|student)_(card|train)\.json", "pretraining card / summary"),
    (r"[^/]+/(teacher|student)_log\.jsonl", "pretraining log"),
    (r"[^/]+/teacher_val_raw_vs_ema\.json", "scripts/check_ema.py"),
    (r"[^/]+/teacher_val_(fp32|bf16)\.json", "scripts/check_precision.sh (fixed name)"),
    (r"[^/]+/distill/spread\.json", "scripts/sample_spread.py"),
    (r"[^/]+/distill/.+-train\.json", "distillation training summary"),
)
_ROUND = re.compile(r"(?P<run>.+)-(?P<role>student|teacher)-k(?P<k>\d+)")
_BESTOF = re.compile(r"bestof-n(?P<n>\d+)-k(?P<k>\d+)")


Decoded = tuple[str, str, str, int | None, int | None]  # run, method, role, K, N


class MigrationError(ValueError):
    pass


def _method(run: str) -> str:
    """The old run names' methods: abl-<ablation>, cpd-..., pd-..."""
    if run.startswith("abl-"):
        return run[len("abl-") :]
    for prefix, method in (("cpd-", "cpd"), ("pd-", "pd")):
        if run.startswith(prefix):
            return method
    raise MigrationError(f"no method known for the old run name {run!r}")


def decode(rel: str) -> Decoded | None:
    """(run, method, role, K in the name, N in the name) of an old result file name
    relative to results/cpu, or None for a file that is not an evaluation result."""
    parts = rel.split("/")
    if len(parts) == 2 and parts[1] in ("teacher.json", "student.json"):
        return "pretrain", "pretrain", parts[1][: -len(".json")], None, None
    if len(parts) != 3 or parts[1] != "distill" or not parts[2].endswith(".json"):
        return None
    stem = parts[2][: -len(".json")].removeprefix("val-")
    if stem == "ddim-student":
        return "ddim", "pretrain", "student", None, None
    if m := _BESTOF.fullmatch(stem):
        return "cpd-exact", "cpd", "student", int(m["k"]), int(m["n"])
    if m := _ROUND.fullmatch(stem):
        return m["run"], _method(m["run"]), m["role"], int(m["k"]), None
    return None


def _entries(cpu: Path, rel: str, decoded: Decoded) -> list[ManifestEntry]:
    run, method, role, k_name, n_name = decoded
    res: dict[str, Any] = json.loads((cpu / rel).read_text())
    where = cpu / rel
    ks = [int(k) for k in res["results"]]
    scene, split = res["scene"], res["split"]
    if scene != rel.split("/")[0]:
        raise MigrationError(f"{where}: scene {scene!r} outside its scene directory")
    if rel.split("/")[-1].startswith("val-") != (split == "val"):
        raise MigrationError(f"{where}: split {split!r} does not match the name")
    if k_name is not None and ks != [k_name]:
        raise MigrationError(f"{where}: evaluated K {ks}, the name says {k_name}")
    trained = res["checkpoint"].get("train_steps")
    if k_name is not None and trained != k_name:
        raise MigrationError(f"{where}: checkpoint trained for {trained} steps, not {k_name}")
    if n_name is not None and res["num_samples"] != n_name:
        raise MigrationError(f"{where}: N = {res['num_samples']}, the name says {n_name}")
    if res["checkpoint"].get("role") != role:
        raise MigrationError(f"{where}: checkpoint role {res['checkpoint'].get('role')!r}")
    return [
        ManifestEntry(
            run=run,
            method=method,
            role=role,
            scene=scene,
            split=split,
            steps=k,
            seeds=tuple(res["seeds"]),
            num_samples=int(res["num_samples"]),
            windows_evaluated=int(res["windows_evaluated"]),
            file=rel,
        )
        for k in ks
    ]


def migrate(cpu: Path) -> tuple[list[ManifestEntry], dict[str, str]]:
    """The entries of every old evaluation result under ``cpu``, and the other files
    with what they are. Unknown files raise MigrationError."""
    entries: list[ManifestEntry] = []
    others: dict[str, str] = {}
    for path in sorted(p for p in cpu.rglob("*") if p.is_file()):
        rel = path.relative_to(cpu).as_posix()
        if rel == MANIFEST_NAME:
            continue
        decoded = decode(rel)
        if decoded is not None:
            entries += _entries(cpu, rel, decoded)
            continue
        why = next((w for pat, w in NOT_EVALUATIONS if re.fullmatch(pat, rel)), None)
        if why is None:
            raise MigrationError(f"{path}: neither an old evaluation result nor a known artifact")
        others[rel] = why
    keys = [e.key for e in entries]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise MigrationError(f"two old files stand for the same entry: {dup}")
    return entries, others


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.migrate_manifest", description=__doc__)
    p.add_argument("--results", default="results/cpu", help="default: results/cpu")
    p.add_argument("--check", action="store_true", help="verify the manifest covers every file")
    args = p.parse_args(argv)
    cpu = Path(args.results)
    manifest = cpu / MANIFEST_NAME
    try:
        entries, others = migrate(cpu)
    except (MigrationError, KeyError, json.JSONDecodeError) as exc:
        print(f"migrate_manifest: error: {exc}", file=sys.stderr)
        return 2
    files = sorted({e.file for e in entries})
    if args.check:
        have = set(read_manifest(manifest)) if manifest.is_file() else set()
        missing = [e for e in entries if e not in have]
        for e in missing[:10]:
            print(f"not in {manifest}: {e.file} K={e.steps}", file=sys.stderr)
        if len(missing) > 10:
            print(f"... and {len(missing) - 10} more entries", file=sys.stderr)
        print(
            f"{len(files)} evaluation files ({len(entries)} entries): "
            f"{len(files) - len({e.file for e in missing})} covered; "
            f"{len(others)} other files, not evaluation results"
        )
        return 1 if missing else 0
    if manifest.exists():
        print(f"migrate_manifest: error: {manifest} exists (use --check)", file=sys.stderr)
        return 2
    tmp = manifest.with_name(manifest.name + ".tmp")
    tmp.write_text("".join(json.dumps(e.to_json(), sort_keys=True) + "\n" for e in entries))
    os.replace(tmp, manifest)
    print(f"wrote {manifest}: {len(entries)} entries for {len(files)} evaluation files")
    for rel, why in sorted(others.items()):
        print(f"  not an evaluation result: {rel} ({why})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
