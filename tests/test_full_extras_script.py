"""scripts/run_full_extras.sh end to end on the smoke preset and the synthetic scene:
Tables IV-VI of the chosen configuration (best of N, the ablations, other denoiser
widths), every result recorded once on test."""

from __future__ import annotations

import json
from pathlib import Path

from cddm.cli import main
from cddm.eval.evaluate import resolve_precision
from cddm.eval.manifest import read_manifest
from cddm.store.checkpoint import load_checkpoint
from cddm.training.config import PRESETS
from tests.scripts import driver_env, run_driver


def test_extras_driver_runs_tables_iv_to_vi_once(tmp_path: Path, synthetic_root: Path) -> None:
    runs, results = tmp_path / "runs", tmp_path / "results"
    common = ["--preset", "smoke", "--data-root", str(synthetic_root), "--no-progress"]
    assert main(["pretrain", "--scene", "eth", *common, "--out", str(runs / "eth")]) == 0
    env = driver_env(
        PRESET="smoke",
        RUNS=str(runs),
        RESULTS=str(results),
        SCENES="eth",
        LAMS="0,0.5",  # the chosen lambda and 0 (the no-data-reg ablation)
        WINDOWS="8",
        CDDM_DATA_ROOT=str(synthetic_root),
    )
    sweep = run_driver("run_val_sweep", env)
    assert sweep.returncode == 0, sweep.stdout + sweep.stderr
    # one scene of five: the stated rule refuses to choose, so the driver stops
    refused = run_driver("run_full_extras", env)
    assert refused.returncode != 0 and "configurations" in refused.stderr
    # the smoke teacher samples in 8 steps: it is the 8-step teacher of the ablations
    smoke = PRESETS["smoke"]
    assert smoke.teacher.steps == 8
    env |= {"CHOICE": "exact 0.5", "K8_TEACHER": str(runs / "eth" / "teacher" / "best")}
    env |= {"HIDDENS": str(3 * smoke.student.hidden), "BEST_OF": "1 5"}
    out = results / "eth" / "extras"
    # the queue's two jobs: Tables V-VI, then Table IV (on two slots: either order)
    res = run_driver("run_full_extras", env | {"PART": "tables"})
    assert res.returncode == 0, res.stdout + res.stderr
    assert (out / "bestof-n5-k2.json").is_file() and (out / "abl-no-init-k4.json").is_file()
    assert not list(out.glob("cddm-h*")) and "Table IV" not in res.stdout
    res = run_driver("run_full_extras", env | {"PART": "widths"})
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Table VI" not in res.stdout and list(out.glob("cddm-h*-k2.json"))
    # the whole driver then finds everything done
    res = run_driver("run_full_extras", env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "target exact, lambda 0.5" in res.stdout
    bad = run_driver("run_full_extras", env | {"PART": "widht"})
    assert bad.returncode == 2 and "PART must be all, tables or widths" in bad.stderr
    test = [e for e in read_manifest(results / "manifest.jsonl") if e.split == "test"]
    wide, narrow = smoke.teacher.hidden, 3 * smoke.student.hidden
    got = sorted((e.run, e.steps, e.num_samples) for e in test)
    assert got == sorted(
        [
            *[("cddm", k, n) for k in (4, 2) for n in (1, 5)],
            *[(f"abl-{a}", 4, 20) for a in ("no-collab-accel", "no-collab-compress", "no-init")],
            ("abl-no-data-reg", 4, 20),
            *[(f"cddm-h{h}", k, 20) for h in (narrow, wide) for k in (4, 2)],
        ]
    )  # each once: the last run evaluated nothing again
    # the ablations: their settings in the round cards, lambda and target the chosen ones
    eth = runs / "eth"
    for a, method in (("no-collab-accel", "pd"), ("no-collab-compress", "cpd"), ("no-init", "cpd")):
        assert (out / f"abl-{a}-train.json").is_file(), a
        rounds = sorted(p for p in (eth / f"abl-{a}").glob("round*") if p.is_dir())
        _, card = load_checkpoint(rounds[-1] / "student")
        assert (card.steps, card.lam, card.target) == (4, 0.5, "exact"), a
        assert (card.method, card.ablation) == (method, a), a
    one_round = [p.name for p in (eth / "abl-no-init").glob("round*") if p.is_dir()]
    assert len(one_round) == 1  # the 8-step teacher to K = 4 in one round
    # no-data-reg is the sweep's lam0 student of the chosen target: its own checkpoint
    no_reg = json.loads((out / "abl-no-data-reg-k4.json").read_text())["checkpoint"]["path"]
    assert "sweep-exact/lam0/" in no_reg
    # Table IV: a pretrained student of the other width, and one as wide as the teacher
    narrow_ck = json.loads((out / f"cddm-h{narrow}-k2.json").read_text())["checkpoint"]
    wide_ck = json.loads((out / f"cddm-h{wide}-k2.json").read_text())["checkpoint"]
    assert narrow_ck["hidden"] == narrow and wide_ck["hidden"] == wide
    _, card = load_checkpoint(eth / f"student-h{narrow}" / "best")
    assert card.hidden == narrow
    # the wide student trains as the teachers do (bf16 where native), the narrow in fp32
    for h, how in ((narrow, "fp32"), (wide, resolve_precision("auto"))):
        last = sorted(p for p in (eth / f"cpd-h{h}").glob("round*") if p.is_dir())[-1]
        _, card = load_checkpoint(last / "student")
        assert card.precision is not None and card.precision["train"] == how, h
    assert (out / f"student-h{narrow}_log.jsonl").is_file()
    best_of = json.loads((out / "bestof-n1-k4.json").read_text())
    assert best_of["num_samples"] == 1 and best_of["windows_evaluated"] == 8
