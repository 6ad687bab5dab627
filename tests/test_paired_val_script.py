"""scripts/paired_val.py on a `full` layout (smoke preset, synthetic scene): the sweep's
configurations, PD and DDIM against the val choice, paired on the same windows, and
the report's table from the file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cddm.cli import main as cli
from cddm.eval.paired import windows_path
from tests.scripts import load_script
from tools.report.sweep import paired_table


def test_paired_val_against_the_chosen_configuration(
    tmp_path: Path, synthetic_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    paired_val = load_script("paired_val", monkeypatch)
    runs, results = tmp_path / "runs", tmp_path / "results"
    scene = runs / "full" / "eth"
    common = ["--scene", "eth", "--preset", "smoke", "--data-root", str(synthetic_root)]
    assert cli(["pretrain", *common, "--no-progress", "--out", str(scene)]) == 0
    pair = ["--teacher", str(scene / "teacher/best"), "--student", str(scene / "student/best")]
    chain = ["--method", "cpd", "--target", "exact", "--lam", "0.5", "--no-progress"]
    assert cli(["distill", *common, *pair, *chain, "--out", str(scene / "cpd-exact")]) == 0
    sweep = ["--method", "cpd", "--lams", "0,0.5", "--teachers-from", str(scene / "cpd-exact")]
    out = ["--no-progress", "--out", str(scene / "sweep-exact")]
    assert cli(["distill", *common, *pair, *sweep, *out]) == 0
    pd = ["--teacher", str(scene / "student/best"), "--method", "pd", "--lam", "0"]
    assert cli(["distill", *common, *pd, "--no-progress", "--out", str(scene / "pd-exact")]) == 0
    manifest = results / "full" / "manifest.jsonl"
    for lam in ("0", "0.5"):  # what scripts/run_val_sweep.sh records
        for k in (4, 2):
            ck = next((scene / f"sweep-exact/lam{lam}").glob(f"round*-k{k}/student"))
            res = results / "full" / "eth" / "sweep" / f"sweep-exact-lam{lam}-k{k}.json"
            ev = ["evaluate", "--scene", "eth", "--data-root", str(synthetic_root)]
            ev += ["--checkpoint", str(ck), "--steps", "card", "--split", "val"]
            ev += ["--max-windows", "12", "--num-samples", "20", "--seeds", "0,1"]
            ev += ["--manifest", str(manifest), "--run", f"sweep-exact-lam{lam}", "--out", str(res)]
            assert cli(ev) == 0
    # a sweep evaluated before per-window errors were kept: re-evaluated, same numbers
    dropped = windows_path(results / "full" / "eth" / "sweep" / "sweep-exact-lam0.5-k2.json")
    dropped.unlink()
    monkeypatch.setenv("CDDM_DATA_ROOT", str(synthetic_root))
    assert paired_val.main(["--scene", "eth", "--runs", str(runs), "--results", str(results)]) == 0
    assert dropped.is_file()
    got = json.loads((results / "full" / "eth" / "paired-val.json").read_text())
    assert got["machine"]["cpu"] and got["machine"]["threads"] >= 1  # where it ran
    chosen = got["reference"]["run"]
    assert chosen in ("sweep-exact-lam0", "sweep-exact-lam0.5")
    other = ({"sweep-exact-lam0", "sweep-exact-lam0.5"} - {chosen}).pop()
    assert sorted((r["k"], r["model"]) for r in got["rows"]) == sorted(
        (k, m) for k in (4, 2) for m in (other, "pd", "ddim")
    )
    for r in got["rows"]:
        assert r["windows"] == 12 and r["seeds"] == 2 and r["min_fde"]["se"] >= 0
    # at K=2 the rule's choice has the lower val minFDE20 of the two: other - chosen >= 0
    k2 = next(r for r in got["rows"] if r["k"] == 2 and r["model"] == other)
    assert k2["min_fde"]["difference"] >= -1e-6
    pd_val = json.loads((results / "full" / "eth" / "val" / "pd-k2.json").read_text())
    assert pd_val["split"] == "val" and pd_val["windows_evaluated"] == 12
    lines = paired_table(results, "eth")
    assert (
        sum(x.startswith("| PD ") for x in lines) == 2 and sum("| DDIM |" in x for x in lines) == 2
    )
