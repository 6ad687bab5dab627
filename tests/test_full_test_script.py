"""The test-evaluation driver end to end on the smoke preset and the synthetic scene:
the val sweep's chosen student, PD, DDIM and the Baseline evaluated on test, and
registry-benchmark/ built from the chosen student of every round."""

from __future__ import annotations

import json
from pathlib import Path

from cddm.cli import main
from cddm.eval.manifest import read_manifest
from cddm.store.registry import Registry
from tests.scripts import driver_env, run_driver


def test_full_test_driver_evaluates_once_and_publishes(
    tmp_path: Path, synthetic_root: Path
) -> None:
    runs, results, reg = tmp_path / "runs", tmp_path / "results", tmp_path / "bench-registry"
    common = ["--preset", "smoke", "--data-root", str(synthetic_root), "--no-progress"]
    assert main(["pretrain", "--scene", "eth", *common, "--out", str(runs / "eth")]) == 0
    pd = ["--teacher", str(runs / "eth" / "student" / "best"), "--method", "pd", "--lam", "0"]
    out = ["--out", str(runs / "eth" / "pd-exact")]
    assert main(["distill", "--scene", "eth", *common, *pd, "--target", "exact", *out]) == 0
    env = driver_env(
        PRESET="smoke",
        RUNS=str(runs),
        RESULTS=str(results),
        SCENES="eth",
        LAMS="0.5",  # one lambda per target is enough here
        WINDOWS="8",
        TEACHER_WINDOWS="4",
        REGISTRY=str(reg),
        GOLDEN_DIR=str(tmp_path / "golden"),
        CDDM_DATA_ROOT=str(synthetic_root),
    )
    # the baseline alone needs no choice: it runs before the sweep, and the whole run
    # later finds it done (the manifest below holds it once)
    base = run_driver("run_full_test", {**env, "STAGE": "baseline"})
    assert base.returncode == 0, base.stdout + base.stderr
    assert {p.name.split(".")[0] for p in (results / "eth" / "test").iterdir()} == {"baseline-k128"}
    assert not reg.exists()
    assert run_driver("run_full_test", {**env, "STAGE": "bogus"}).returncode == 2
    sweep = run_driver("run_val_sweep", env)
    assert sweep.returncode == 0, sweep.stdout + sweep.stderr
    # one scene of five: the stated rule refuses to choose, so the driver stops
    refused = run_driver("run_full_test", env)
    assert refused.returncode != 0 and "configurations" in refused.stderr
    # a lambda written by hand as 0.50 names the folder cddm wrote (lam0.5)
    env["CHOICE"] = "exact 0.50"
    for _ in range(2):  # the second run finds everything done
        res = run_driver("run_full_test", env)
        assert res.returncode == 0, res.stdout + res.stderr
    assert "target exact, lambda 0.5\n" in res.stdout
    test = [e for e in read_manifest(results / "manifest.jsonl") if e.split == "test"]
    got = sorted((e.run, e.steps) for e in test)
    assert got == sorted(
        [
            ("baseline", 128),
            ("ddim", 4),
            ("ddim", 2),
            ("pd", 4),
            ("pd", 2),
            ("cddm", 4),
            ("cddm", 2),
        ]
    )
    # the teacher: one sampling seed (over more windows); the students: three
    done = results / "eth" / "test"
    seeds = {
        n: json.loads((done / f"{n}.json").read_text())["seeds"] for n in ("baseline-k128", "ddim")
    }
    assert seeds == {"baseline-k128": [0], "ddim": [0, 1, 2]}
    # the teacher in bf16 where native (TEACHER_PRECISION=auto), the students in fp32
    from cddm.eval.evaluate import resolve_precision

    ran = {n: json.loads((done / f"{n}.json").read_text())["precision"] for n in seeds}
    assert ran == {"baseline-k128": resolve_precision("auto"), "ddim": "fp32"}
    registry = Registry(reg)
    assert registry.models() == ["eth"]
    assert set(registry.servable("eth")) == {4, 2}
    assert all(registry.card("eth", v).lam == 0.5 for v in registry.versions("eth"))
    answers = json.loads((tmp_path / "golden" / "eth.json").read_text())  # pinned answers
    assert [a["model"] for a in answers.values()] == ["eth", "eth"]
    assert {a["version"] for a in answers.values()} == set(registry.servable("eth").values())
