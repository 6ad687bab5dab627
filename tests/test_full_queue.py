"""The paper-budget queue (scripts/full_queue.py) runs jobs by priority and dependency."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import time
from pathlib import Path

import pytest

from cddm.training import state as run_state
from tests.scripts import load_script

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def queue(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    mod = load_script("full_queue", monkeypatch)
    monkeypatch.setattr(mod, "QUEUE", tmp_path / "queue")
    (tmp_path / "queue").mkdir()
    return mod


def _sh(queue, name: str, script: str, after: tuple[str, ...] = ()):
    return queue.Job(name, ["sh", "-c", script], {}, after)


def test_jobs_run_after_their_dependencies_and_a_failure_blocks_its_dependants(
    queue, tmp_path: Path
) -> None:
    order = tmp_path / "order"
    jobs = [
        _sh(queue, "a", f"sleep 0.2; echo a >> {order}"),
        _sh(queue, "b", f"echo b >> {order}", after=("a",)),
        _sh(queue, "c", f"echo c >> {order}; exit 3"),
        _sh(queue, "d", f"echo d >> {order}", after=("c",)),
    ]
    assert queue.run(jobs, slots=1, threads=1, poll=0.05) == 1  # d never became ready
    assert order.read_text().split() == ["a", "b", "c"]
    assert [queue.state(j) for j in jobs] == ["done", "done", "failed", "waiting"]
    assert "exit 3" in (tmp_path / "queue" / "c.failed").read_text()
    # run again: done jobs are not repeated, the failed one is not retried
    assert queue.run(jobs, slots=2, threads=1, poll=0.05) == 1
    assert order.read_text().split() == ["a", "b", "c"]


def test_two_slots_run_two_jobs_at_once(queue, tmp_path: Path) -> None:
    marks = tmp_path / "m"

    # each job waits until the other has started: only possible with two slots
    def wait(me: str, other: str) -> str:
        return (
            f"touch {marks}.{me}; for i in $(seq 100); do "
            f"[ -f {marks}.{other} ] && exit 0; sleep 0.05; done; exit 1"
        )

    jobs = [_sh(queue, "x", wait("x", "y")), _sh(queue, "y", wait("y", "x"))]
    assert queue.run(jobs, slots=2, threads=1, poll=0.05) == 0


def test_the_pipeline_has_every_scene_and_no_unknown_dependency(queue) -> None:
    jobs = queue.jobs(nuscenes=False)
    names = [j.name for j in jobs]
    # a scene's longest job first where one slot is free: the sweep before PD
    assert names[:7] == [
        "pretrain-eth", "sweep-eth", "pd-eth", "spread-eth", "paired-eth", "pretrain-eth-h64",
        "pretrain-all",
    ]  # fmt: skip
    # then each other scene's short jobs after its sweep (a scene finished, and its chain's
    # round teachers freed, before another teacher starts), then the other scenes'
    # teachers, before any of their sweeps (the last teacher to end sets when the
    # five-scene choice can be made)
    others = [s for s in queue.SCENES if s != "eth"]
    short = [f"{k}-{s}" for s in others for k in ("pd", "spread", "paired")]
    assert names[7 : 7 + len(short)] == short
    teachers = 7 + len(short)
    assert names[teachers : teachers + 4] == [f"pretrain-{s}" for s in others]
    assert all(n.startswith("sweep-") for n in names[teachers + 4 : teachers + 8])
    for scene in queue.SCENES:
        assert {f"pretrain-{scene}", f"pd-{scene}", f"sweep-{scene}"} <= set(names)
    assert all(set(j.after) <= set(names) for j in jobs)
    # after every sweep and PD run, and every scene's baseline on test: those need no
    # choice, so they come after every scene's chain, each after its teacher
    test = next(j for j in jobs if j.name == "test")
    kinds = ("sweep", "pd", "baseline")
    assert set(test.after) == {f"{k}-{s}" for s in queue.SCENES for k in kinds}
    first = names.index("baseline-eth")
    assert names[first : first + 6] == [*(f"baseline-{s}" for s in queue.SCENES), "test"]
    chains = [n for n in names if n.split("-")[0] in ("pretrain", "sweep", "pd", "paired")]
    assert all(names.index(n) < first for n in chains)
    assert next(j for j in jobs if j.name == "baseline-zara2").after == ("pretrain-zara2",)
    assert all((ROOT / j.command[0]).exists() for j in jobs)


def test_a_job_started_by_an_earlier_queue_is_adopted_not_started_again(
    queue, tmp_path: Path
) -> None:
    import subprocess

    order = tmp_path / "order"
    job = _sh(queue, "a", f"echo a >> {order}")
    other = subprocess.Popen(["sleep", "30"])  # stands for the job an earlier queue started
    try:
        (tmp_path / "queue" / "a.pid").write_text(f"{other.pid}\n")
        assert queue.state(job) == "running"
        (tmp_path / "queue" / "a.rc").write_text("0\n")  # it ends
        assert queue.run([job], slots=1, threads=1, poll=0.05) == 0
    finally:
        other.kill()
        other.wait()
    assert queue.state(job) == "done" and not order.exists()  # never run a second time


def test_stop_ends_the_queue_and_its_jobs_without_recording_a_failure(
    queue, tmp_path: Path
) -> None:
    import subprocess

    q = tmp_path / "queue"
    # a queue: it holds queue.lock and has written its pid
    fake_queue = subprocess.Popen(
        [sys.executable, "-c", (
            "import fcntl, os, time\n"
            f"f = open({str(q / 'queue.lock')!r}, 'w')\n"
            "fcntl.flock(f, fcntl.LOCK_EX)\n"
            f"open({str(q / 'queue.pid')!r}, 'w').write(str(os.getpid()))\n"
            "time.sleep(60)\n"
        )]
    )  # fmt: skip
    # the training process under the job's wrapper, paused (as before a park)
    job = _sh(queue, "long", f"sleep 30 & echo $! > {tmp_path / 'child'}; wait")
    child = queue.start(job, threads=1)
    ended = _sh(queue, "ended", "true")  # a job that had ended before the stop
    (q / "ended.rc").write_text("0\n")
    try:
        for _ in range(500):  # both have written their pids
            pids = (q / "queue.pid", q / "long.pid", tmp_path / "child")
            if all(f.is_file() and f.read_text().strip() for f in pids):
                break
            time.sleep(0.01)
        assert queue.state(job) == "running" and queue._held(q / "queue.lock")
        sleeper = int((tmp_path / "child").read_text())
        os.kill(sleeper, signal.SIGSTOP)
        assert queue.stop(grace=5) == ["long"]
        assert fake_queue.wait(timeout=5) != 0 and child.wait(timeout=5) != 0
        with pytest.raises(ProcessLookupError):  # the paused process too, not just its wrapper
            os.kill(sleeper, 0)
    finally:
        fake_queue.kill()
        child.kill()
    assert not queue._held(q / "queue.lock")
    assert queue.state(job) == "waiting"  # to be started again, not failed
    assert [p.name for p in q.glob("long.*")] == ["long.log"]
    queue.settle(ended)
    assert queue.state(ended) == "done"  # its own exit status kept
    assert queue.stop(grace=1) == []  # nothing left to stop


def test_the_vehicle_chain_joins_where_its_data_is_set(queue) -> None:
    names = [j.name for j in queue.jobs(nuscenes=False)]
    assert not any("nuscenes" in n or "vehicle" in n for n in names)
    jobs = queue.jobs(nuscenes=True)
    names = [j.name for j in jobs]
    ns = ["pretrain-nuscenes", "pd-nuscenes", "sweep-nuscenes", "test-nuscenes"]
    assert set(ns) <= set(names) and all(set(j.after) <= set(names) for j in jobs)
    # first: the benchmark closest to its end, then ETH's chain, `all`, the other scenes
    assert (
        names.index("pretrain-nuscenes")
        < names.index("sweep-eth")
        < names.index("pretrain-all")
        < names.index("pretrain-hotel")
    )
    by_name = {j.name: j for j in jobs}
    # its own val sweep: nothing of the pedestrians' is waited for
    assert not any("nuscenes" not in a for n in ns for a in by_name[n].after)
    assert set(by_name["test-nuscenes"].after) == {"pd-nuscenes", "sweep-nuscenes"}
    assert all(j.env.get("STAGE") for j in jobs if j.name in ns)
    # the served vehicle model uses the configuration the benchmark's test stage used
    # and is trained on train + val beside the benchmark, right after its stages
    assert set(by_name["ship-vehicle"].after) == {"sweep-nuscenes", "pretrain-vehicle"}
    assert by_name["ship-vehicle"].env == {"STAGE": "ship"}
    assert by_name["pretrain-vehicle"].after == ()
    assert by_name["pretrain-vehicle"].env == {"STAGE": "trainval"}
    assert names.index("pd-nuscenes") < names.index("pretrain-vehicle")
    # the spread diagnostic once its scene's chains are done, right after them (it frees
    # the chain's round teachers); the vehicles': behind ETH's chain, so the park that
    # drops their chain's teachers is not the one carrying the served model
    for scene in (*queue.SCENES, "nuscenes"):
        assert set(by_name[f"spread-{scene}"].after) == {f"pd-{scene}", f"sweep-{scene}"}
        before = "paired-eth" if scene == "nuscenes" else f"pd-{scene}"
        assert names.index(f"spread-{scene}") == names.index(before) + 1
        # and the paired differences on val, right after it
        assert set(by_name[f"paired-{scene}"].after) == {f"pd-{scene}", f"sweep-{scene}"}
        assert names.index(f"paired-{scene}") == names.index(f"spread-{scene}") + 1
    assert names.index("ship-vehicle") < names.index("pretrain-hotel")
    # the teacher on the whole test split: after the test stage, behind the served model
    assert by_name["teacher-all-nuscenes"].after == ("test-nuscenes",)
    assert names.index("ship-vehicle") < names.index("teacher-all-nuscenes")
    # DDIM's other step counts for the figure: once the PD chain says which K
    assert by_name["ddim-steps-nuscenes"].after == ("pd-nuscenes", "test-nuscenes")
    assert by_name["ddim-steps-nuscenes"].env == {"STAGE": "ddim-steps"}
    assert names.index("ship-vehicle") < names.index("ddim-steps-nuscenes")
    assert names.index("ddim-steps-nuscenes") < names.index("teacher-all-nuscenes")
    assert names.index("teacher-all-nuscenes") < names.index("pretrain-eth")


def test_tables_iv_to_vi_wait_for_the_choice_and_free_the_eth_chain(queue, tmp_path: Path) -> None:
    jobs = {j.name: j for j in queue.jobs(nuscenes=False)}
    names = list(jobs)
    extras = jobs["extras-eth"]
    sweeps = {f"sweep-{s}" for s in queue.SCENES}  # the five-scene choice
    # Tables V-VI and Table IV: two jobs of the driver, for two slots
    for part in ("tables", "widths"):
        job = jobs[f"extras-eth-{part}"]
        assert job.command == ["scripts/run_full_extras.sh"]
        assert job.env == {"SCENE": "eth", "HIDDENS": "64", "PART": part}
        assert set(job.after) == {"pretrain-eth-h64", "spread-eth", *sweeps}
        assert names.index(job.name) > names.index("test") and job.frees == ()
    # then a join that frees what both read
    assert extras.command[1:] == ["-c", "pass"] and extras.after == (
        "extras-eth-tables",
        "extras-eth-widths",
    )
    assert names.index("extras-eth") > names.index("extras-eth-widths")
    # the other width's student: as soon as ETH's teacher is done, beside ETH's chain
    h64 = jobs["pretrain-eth-h64"]
    assert h64.after == ("pretrain-eth",)
    assert h64.command[:2] == [".venv/bin/cddm", "train"]
    assert h64.command[h64.command.index("--hidden") + 1] == "64"
    assert h64.command[h64.command.index("--out") + 1] == "runs/full/eth/student-h64"
    assert names.index("pretrain-eth-h64") < names.index("pretrain-all")
    # its chain's teachers: freed by the extras, not by the spread diagnostic
    assert jobs["spread-eth"].frees == ()
    assert "eth/cpd-exact/round*/teacher/*" in extras.frees
    assert jobs["spread-hotel"].frees == ("hotel/cpd-exact/round*/teacher/*",)
    # one scene alone: no five-scene choice, so no extras; and ETH's teachers are still
    # not freed by its spread job (a park with fewer scenes must not drop them)
    alone = {j.name: j for j in queue.jobs(("eth",), nuscenes=False)}
    assert "extras-eth" not in alone and alone["spread-eth"].frees == ()
    (tmp_path / "spread-eth.done").write_text("")
    (tmp_path / "spread-hotel.done").write_text("")
    assert queue.park_leave_out(("eth", "hotel"), tmp_path) == ["hotel/cpd-exact/round*/teacher/*"]


def test_the_shipped_model_waits_for_the_five_scene_choice(queue) -> None:
    jobs = {j.name: j for j in queue.jobs(nuscenes=False)}
    ship = jobs["ship-all"]
    assert set(ship.after) == {"pretrain-all", *(f"sweep-{s}" for s in queue.SCENES)}
    assert ship.command == ["scripts/ship_full_registry.sh"]
    assert "ship-all" not in {j.name for j in queue.jobs(("eth",), nuscenes=False)}


def test_collect_copies_changed_pretraining_logs_and_round_reports(queue, tmp_path: Path) -> None:
    runs, results = tmp_path / "runs", tmp_path / "results"
    for scene, role, text in (
        ("eth", "teacher", "a\n"),
        ("nuscenes", "student", "b\n"),
        ("eth", "pd-exact", "c\n"),  # a distillation run's log: its stage keeps its results
    ):
        (runs / scene / role).mkdir(parents=True)
        (runs / scene / role / "log.jsonl").write_text(text)
    (results / "eth").mkdir(parents=True)
    (results / "eth" / "teacher_log.jsonl").write_text("a\n")  # already up to date
    assert queue.collect(runs, results) == [results / "nuscenes" / "student_log.jsonl"]
    assert (results / "nuscenes" / "student_log.jsonl").read_text() == "b\n"
    assert not (results / "eth" / "pd-exact_log.jsonl").exists()
    (runs / "eth" / "teacher" / "log.jsonl").write_text("a\nmore\n")
    assert queue.collect(runs, results) == [results / "eth" / "teacher_log.jsonl"]
    assert queue.collect(runs, results) == []
    # finished rounds' reports, a chain's and a sweep lambda's; a round in progress has none
    for rel in ("eth/pd-exact/round01-k64", "eth/sweep-exact/lam0.5/round02-k32"):
        (runs / rel).mkdir(parents=True)
        (runs / rel / "report.json").write_text(f'{{"run": "{rel}"}}')
    (runs / "eth/pd-exact/round02-k32").mkdir()
    (runs / "eth/sweep-exact/config.json").write_text('{"distill_config": {}}')
    (runs / "eth/teacher/config.json").write_text("{}")  # not a distillation run's
    rounds = results / "eth" / "rounds"
    assert queue.collect(runs, results) == [
        rounds / "pd-exact" / "round01-k64.json",
        rounds / "sweep-exact" / "lam0.5" / "round02-k32.json",
        rounds / "sweep-exact" / "config.json",
    ]
    assert json.loads((rounds / "pd-exact" / "round01-k64.json").read_text()) == {
        "run": "eth/pd-exact/round01-k64"
    }
    assert queue.collect(runs, results) == []


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def _write_tree(root: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(data)


def test_park_carries_what_a_new_checkout_needs_and_unpark_restores_it(
    queue, tmp_path: Path
) -> None:
    here, parked, fresh = tmp_path / "here", tmp_path / "parked", tmp_path / "fresh"
    running = {"learner": {}, "epoch": 2, "train_config": {"epochs": 90}}
    # finished by code from before finished.json: known by its state's epoch
    ended = {"learner": {"big": 1}, "epoch": 90, "best_epoch": 80, "train_config": {"epochs": 90}}
    stopped = {**ended, "epoch": 23, "best_epoch": 2, "stopped_early": 23}
    files = {
        # a running teacher: its state, best checkpoint and log
        "runs/full/eth/teacher/state/state.json": json.dumps(running).encode(),
        "runs/full/eth/teacher/state/state.safetensors": b"s" * 100,
        "runs/full/eth/teacher/best/weights.safetensors": b"w",
        "runs/full/eth/teacher/log.jsonl": b"a\n",
        # a student that ran its schedule: its best checkpoint and record, not its state
        "runs/full/eth/student/finished.json": json.dumps(ended).encode(),
        "runs/full/eth/student/state/state.safetensors": b"big",
        "runs/full/eth/student/best/weights.safetensors": b"v",
        # one stopped early keeps its state too: a longer patience would go on from it
        "runs/full/zara1/student/finished.json": json.dumps(stopped).encode(),
        "runs/full/zara1/student/state/state.json": json.dumps(stopped).encode(),
        "runs/full/zara1/student/state/state.safetensors": b"small",
        "runs/full/zara1/student/best/weights.safetensors": b"z",
        "runs/full/hotel/teacher/state/state.json": json.dumps(ended).encode(),
        "runs/full/hotel/teacher/state/state.safetensors": b"big",
        "runs/full/hotel/teacher/best/weights.safetensors": b"u",
        # a distillation round in progress: the state of the moment of a swap
        "runs/full/eth/cpd-exact/round1-k64/state.old/state.json": b"{}",
        "runs/full/eth/cpd-exact/round1-k64/state.tmp/state.json": b"half",
        "runs/full/eth/cpd-exact/.lock": b"123\n",
        "runs/queue/pretrain-eth.done": b"12:00\n",
        "runs/queue/pretrain-eth.log": b"log\n",
        "runs/queue/sweep-eth.pid": b"123\n",
        "runs/ns.log": b"x\n",
    }
    _write_tree(here, files)
    # refused while a run trains into its directory
    busy = pytest.raises(RuntimeError, match="still running: full/eth/cpd-exact")
    with run_state.exclusive(here / "runs/full/eth/cpd-exact"), busy:
        queue.park(here / "runs", parked, max_mb=1)
    assert not parked.exists() and not (tmp_path / "parked.tmp").exists()
    manifest = queue.park(here / "runs", parked, max_mb=1)
    carried = {
        "runs/full/eth/teacher/state/state.json",
        "runs/full/eth/teacher/state/state.safetensors",
        "runs/full/eth/teacher/best/weights.safetensors",
        "runs/full/eth/teacher/log.jsonl",
        "runs/full/eth/student/finished.json",
        "runs/full/eth/student/best/weights.safetensors",
        "runs/full/zara1/student/finished.json",
        "runs/full/zara1/student/state/state.json",
        "runs/full/zara1/student/state/state.safetensors",
        "runs/full/zara1/student/best/weights.safetensors",
        "runs/full/hotel/teacher/best/weights.safetensors",
        "runs/full/hotel/teacher/finished.json",
        "runs/full/eth/cpd-exact/round1-k64/state.old/state.json",
        "runs/queue/pretrain-eth.done",
    }
    assert set(manifest["files"]) == carried
    assert set(_tree(parked)) == carried | {"MANIFEST.json"}
    record = json.loads((parked / "runs/full/hotel/teacher/finished.json").read_text())
    assert record == {k: v for k, v in ended.items() if k != "learner"}
    # a new checkout gets every run back as it was parked, and the done markers
    units = ["runs/full/eth/cpd-exact", "runs/full/eth/student", "runs/full/eth/teacher",
             "runs/full/hotel/teacher", "runs/full/zara1/student",
             "runs/queue/pretrain-eth.done"]  # fmt: skip
    assert queue.unpark(parked, fresh) == [Path(u) for u in units]
    got = _tree(fresh)
    assert got.pop("runs/queue/unparked.sha256")
    assert got == {name: (parked / name).read_bytes() for name in carried}
    assert not list(fresh.rglob("*.unpark.tmp"))
    # once: a run deleted on purpose afterwards stays deleted
    shutil.rmtree(fresh / "runs/full/eth/student")
    assert queue.unpark(parked, fresh) == []
    # a machine that went on after the park keeps its newer runs, and its own done markers
    other = tmp_path / "other"
    (other / "runs/full/eth/teacher").mkdir(parents=True)
    (other / "runs/full/eth/teacher/log.jsonl").write_bytes(b"a\nb\n")
    assert queue.unpark(parked, other) == [Path(u) for u in units[:-1] if "eth/teacher" not in u]
    assert (other / "runs/full/eth/teacher/log.jsonl").read_bytes() == b"a\nb\n"
    assert not (other / "runs/queue/pretrain-eth.done").exists()
    # a parked file that does not match its manifest is refused before anything is copied
    (parked / "runs/full/eth/teacher/log.jsonl").write_bytes(b"changed\n")
    with pytest.raises(ValueError, match="differs"):
        queue.unpark(parked, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
    # too much to park is refused, naming what is big
    (here / "runs/full/eth/teacher/state/state.safetensors").write_bytes(b"s" * 2_000_000)
    with pytest.raises(ValueError, match=r"full/eth/teacher 2 MB"):
        queue.park(here / "runs", parked, max_mb=1, compact_mb=10)
    assert not (tmp_path / "parked.tmp").exists()


def test_park_leaves_out_what_no_job_still_to_run_reads(queue, tmp_path: Path) -> None:
    """A CPD chain's round teachers (22 MB each at H=256) go into parked/ while its
    scene's sweep or spread diagnostic may still read them, and are left out once the
    spread diagnostic (the last of them) is done."""
    runs, parked = tmp_path / "runs", tmp_path / "parked"
    files = {
        "full/eth/cpd-exact/round01-k64/teacher/weights.safetensors": b"t" * 10,
        "full/eth/cpd-exact/round01-k64/student/weights.safetensors": b"s",
        "full/eth/cpd-exact/round01-k64/report.json": b"{}",
        "full/eth/sweep-exact/lam0.5/round01-k64/student/weights.safetensors": b"l",
        "full/eth/pd-exact/round01-k64/student/weights.safetensors": b"p",
        "full/hotel/cpd-exact/round01-k64/teacher/weights.safetensors": b"h",
        "full/all/cpd-exact-lam0.5/round01-k64/teacher/weights.safetensors": b"a",
        "full/registry-all-exact-lam0.5/pedestrian/r01-teacher-k64/weights.safetensors": b"r",
        "queue/pretrain-eth.done": b"",
    }
    _write_tree(runs, files)
    everything = {f"runs/{n}" for n in files}
    pipeline = queue.jobs(nuscenes=True)
    assert queue.freed(pipeline, runs / "queue") == []
    manifest = queue.park(runs, parked, max_mb=1, leave_out=queue.freed(pipeline, runs / "queue"))
    assert set(manifest["files"]) == everything
    assert manifest["left_out"] == {"patterns": [], "files": 0, "bytes": 0}
    # eth's sweep done: its spread diagnostic still reads them
    (runs / "queue/sweep-eth.done").write_bytes(b"")
    assert queue.freed(pipeline, runs / "queue") == []
    # and that done: on ETH the extras (Tables IV-VI) still read them
    (runs / "queue/spread-eth.done").write_bytes(b"")
    assert queue.freed(pipeline, runs / "queue") == []
    # and those done: its chain's teachers are read by nothing still to run
    (runs / "queue/extras-eth.done").write_bytes(b"")
    unread = queue.freed(pipeline, runs / "queue")
    manifest = queue.park(runs, parked, max_mb=1, leave_out=unread)
    teacher = "runs/full/eth/cpd-exact/round01-k64/teacher/weights.safetensors"
    done = {f"runs/queue/{j}-eth.done" for j in ("sweep", "spread", "extras")}
    assert set(manifest["files"]) == everything - {teacher} | done
    assert manifest["left_out"]["files"] == 1 and manifest["left_out"]["bytes"] == 10
    assert not (parked / teacher).exists() and (runs / teacher.removeprefix("runs/")).exists()
    # the shipped model's chain and staging registry once its ship job is done
    (runs / "queue/ship-all.done").write_bytes(b"")
    manifest = queue.park(runs, parked, max_mb=1, leave_out=queue.freed(pipeline, runs / "queue"))
    gone = {teacher} | {f"runs/{n}" for n in files if n.startswith(("full/all/", "full/registry"))}
    assert len(gone) == 3
    assert set(manifest["files"]) == everything - gone | done | {"runs/queue/ship-all.done"}
    # every spread and ship job frees something, and nothing a later stage reads
    frees = {j.name: j.frees for j in pipeline if j.frees}
    assert set(frees) == {f"spread-{s}" for s in (*queue.SCENES, "nuscenes") if s != "eth"} | {
        "ship-all",
        "ship-vehicle",
        "extras-eth",
    }
    read_later = [
        "eth/teacher/best/weights.safetensors",
        "eth/student/best/weights.safetensors",
        "eth/cpd-exact/round01-k64/student/weights.safetensors",
        "eth/cpd-exact/round01-k64/report.json",
        "eth/sweep-paper/lam0/round06-k2/student/card.json",
        "eth/student-h64/best/weights.safetensors",
        "eth/abl-no-init/round01-k4/student/weights.safetensors",
        "nuscenes-trainval/teacher/best/weights.safetensors",
    ]
    for rel in read_later:
        assert not queue._matches(Path("full", rel), [p for ps in frees.values() for p in ps])


def test_park_keeps_big_state_small(queue, tmp_path: Path, synthetic_windows) -> None:
    import torch

    from cddm.store.checkpoint import load_tensors
    from cddm.training.pretrain import pretrain
    from cddm.training.state import save_state
    from tests.conftest import TINY

    train, val = synthetic_windows
    runs = tmp_path / "here" / "runs"
    teacher = runs / "full" / "eth" / "teacher"
    kw = {"role": "teacher", "train_set": train, "val_set": val, "progress": False}
    kw["data"] = {"dataset": "synthetic"}
    pretrain(TINY.override(epochs=3), out=teacher, stop_after=1, **kw)
    # a distillation round in progress: a learner's weights and AdamW moments
    rnd = runs / "full" / "eth" / "cpd-exact" / "round1-k64"
    save_state(
        rnd,
        {"a.model.w": torch.ones(3), "a.opt.0.exp_avg": torch.ones(3), "rng": torch.ones(2)},
        {"done": 300, "extra": {"sums": {}, "seconds": 1.0}, "learners": {}, "stops": {}},
    )
    (rnd.parent / "log.jsonl").write_text("r\n")
    parked = tmp_path / "parked"
    manifest = queue.park(runs, parked, max_mb=10, compact_mb=0)  # every state is "big"
    assert manifest["snapshots"] == ["runs/full/eth/teacher"]
    assert manifest["compacted"] == ["runs/full/eth/cpd-exact/round1-k64"]
    assert not any(name.startswith("runs/full/eth/teacher") for name in manifest["files"])
    assert "runs/full/eth/cpd-exact/log.jsonl" in manifest["files"]
    # held, the snapshot and the compacted round stay as they were parked, listed as such
    pipeline = queue.jobs(nuscenes=False)
    held = queue.park(runs, parked, max_mb=10, compact_mb=0, hold=["eth"], pipeline=pipeline)
    assert held["files"] == manifest["files"] and held["change"]["written"] == 0
    assert held["snapshots"] == manifest["snapshots"]
    assert held["compacted"] == manifest["compacted"]
    fresh = tmp_path / "fresh"
    assert queue.unpark(parked, fresh) == [
        Path("runs/full/eth/cpd-exact"), Path("runs/full/eth/teacher")
    ]  # fmt: skip
    round_state = fresh / "runs/full/eth/cpd-exact/round1-k64/state"
    tensors = load_tensors(round_state / "state.safetensors")
    assert set(tensors) == {"a.model.w", "rng"} and tensors["a.model.w"].dtype == torch.float16
    assert json.loads((round_state / "state.json").read_text())["extra"]["compacted_at"] == [300]
    meta = json.loads((fresh / "runs/full/eth/teacher/state/state.json").read_text())
    assert meta["epoch"] == 1 and meta["restored_from_snapshot"] == [1]
    # and the restored run goes on to its end
    info = pretrain(TINY.override(epochs=3), out=fresh / "runs/full/eth/teacher", **kw)
    assert info.epochs_run == 3


_FAKE_RUN = """
import contextlib, json, sys, time
from pathlib import Path
import torch
from cddm.training.state import exclusive, save_state
out, mode = Path(sys.argv[1]), sys.argv[2]
with contextlib.ExitStack() as held, (out / "log.jsonl").open("a") as log:
    for d in [out, *map(Path, sys.argv[3:])]:  # a sweep over targets: one lock per target
        held.enter_context(exclusive(d))
    for n in range(1, 100_000):
        time.sleep(0.8)
        if mode == "ends":  # within the wait for the others
            time.sleep(2.0)
            break
        if mode == "pretrain":  # the epoch's line flushed, then the state saved
            log.write(json.dumps({"event": "epoch", "epoch": n}) + "\\n")
            log.flush()
            meta = {"epoch": n, "learner": {}, "train_config": {"epochs": 100_000}}
            save_state(out, {"w": torch.full((4,), float(n))}, meta)
            log.write(json.dumps({"event": "step", "epoch": n}) + "\\n")  # not flushed yet
        elif mode == "distill":  # a round's state saved, its log flushed a little later
            save_state(out / "round01-k64", {"w": torch.zeros(2)}, {"done": n})
            time.sleep(0.1)
            log.write(json.dumps({"event": "saved", "done": n}) + "\\n")
            log.flush()
"""


def _meta(state: Path) -> dict:
    return json.loads((state / "state.json").read_text())


def _proc_state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def test_live_park_copies_each_running_run_just_after_its_save_and_lets_it_go_on(
    queue, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import subprocess

    runs = tmp_path / "runs"
    teacher, chain = runs / "full/eth/teacher", runs / "full/eth/cpd-exact"
    idle, ends = runs / "full/eth/sweep-exact/lam0.5", runs / "full/hotel/teacher"
    other = runs / "round_schedule/cap800"  # not parked: not waited for
    finished = runs / "full/eth/sweep-exact/lam0"
    # a sweep over two targets: one process, a lock per target, its state under the first's
    sweep, paired = runs / "full/zara1/sweep-exact", runs / "full/zara1/sweep-paper"
    for d in (teacher, chain, idle, ends, other, finished, sweep, paired, runs / "queue"):
        d.mkdir(parents=True)
    (finished / "report.json").write_text("{}")
    (runs / "queue/pretrain-eth.done").write_text("12:00\n")
    (runs / "queue/sweep-eth.log").write_text("log\n")
    run_state.save_state(idle, {}, {"done": 100})  # a round between two saves
    modes = {teacher: "pretrain", chain: "distill", idle: "idle", ends: "ends", other: "idle"}
    procs = {
        d: subprocess.Popen([sys.executable, "-c", _FAKE_RUN, str(d), m], start_new_session=True)
        for d, m in modes.items()
    }
    args = [sys.executable, "-c", _FAKE_RUN, str(sweep), "distill", str(paired)]
    procs[sweep] = procs[paired] = subprocess.Popen(args, start_new_session=True)
    try:
        for _ in range(3000):  # all hold their locks, the two that save have saved
            locked = all(queue._lock_pid(d / ".lock") for d in [*modes, sweep, paired])
            if locked and (teacher / "state").is_dir() and (chain / "round01-k64/state").is_dir():
                break
            time.sleep(0.01)
        stage = tmp_path / "stage"
        copy, states, when = queue._copy_tree, {}, {}

        def watched(src: Path, dest: Path, leave: frozenset[Path] = frozenset()) -> None:
            if src in (teacher, chain, idle, sweep, paired):  # its process's state (T: stopped)
                states[src] = _proc_state(procs[src].pid)
                when[src] = time.monotonic()
            copy(src, dest, leave)

        monkeypatch.setattr(queue, "_copy_tree", watched)
        # settle 0.5 s: the distillation run flushes its log 0.1 s after its save
        start = time.monotonic()
        how = queue.stage_live(runs, stage, wait=4.0, settle=0.5, poll=0.01)
        assert how == {
            "full/eth/teacher": "copied after its state save",
            "full/eth/cpd-exact": "copied after its state save",
            "full/eth/sweep-exact/lam0.5": "copied without a new save",
            "full/hotel/teacher": "ended before its copy",
            "full/zara1/sweep-exact": "copied after its state save",
            "full/zara1/sweep-paper": "copied after its state save (with full/zara1/sweep-exact)",
        }
        assert states == {teacher: "T", chain: "T", idle: "T", sweep: "T", paired: "T"}
        # the directory that never saves went with the one that did, not at the deadline
        assert when[paired] - when[sweep] < 0.5 and when[paired] - start < 3.0
        # each copy is of one instant: the log on disk reaches exactly its state
        staged = stage / "full/eth/teacher"
        lines = [json.loads(x) for x in (staged / "log.jsonl").read_text().splitlines()]
        epoch = _meta(staged / "state")["epoch"]
        assert lines[-1] == {"event": "epoch", "epoch": epoch}
        assert [x["event"] for x in lines].count("epoch") == epoch
        staged = stage / "full/eth/cpd-exact"  # its log flushed 0.1 s after the save
        last = json.loads((staged / "log.jsonl").read_text().splitlines()[-1])
        assert last == {"event": "saved", "done": _meta(staged / "round01-k64/state")["done"]}
        assert (stage / "full/eth/sweep-exact/lam0/report.json").is_file()
        assert (stage / "full/eth/sweep-exact/lam0.5/state/state.json").is_file()
        assert (stage / "queue/pretrain-eth.done").is_file()
        assert (
            not (stage / "queue/sweep-eth.log").exists() and not (stage / "round_schedule").exists()
        )
        assert not list(stage.rglob(".lock"))
        # none is left stopped, and the saving ones go on saving
        before = _meta(teacher / "state")["epoch"]
        for _ in range(500):
            if _meta(teacher / "state")["epoch"] > before:
                break
            time.sleep(0.01)
        assert _meta(teacher / "state")["epoch"] > before
        alive = [d for d, p in procs.items() if d != ends]
        assert all(procs[d].poll() is None and _proc_state(procs[d].pid) != "T" for d in alive)
        # and the copy parks while the runs still hold their locks
        with pytest.raises(RuntimeError, match="still running"):
            queue.park(runs, tmp_path / "parked", max_mb=1)
        manifest = queue.park(stage, tmp_path / "parked", max_mb=1)
        assert "runs/full/eth/teacher/state/state.json" in manifest["files"]
        assert "runs/full/eth/cpd-exact/round01-k64/state/state.json" in manifest["files"]
    finally:
        for p in procs.values():
            p.kill()
            p.wait()


def test_a_paused_run_goes_on_when_the_parking_process_is_told_to_end(queue) -> None:
    import subprocess

    # Python's own SIGINT handler, also where the suite was started in the background (a
    # shell starts those with SIGINT ignored, and Python then leaves it ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    sleeper = subprocess.Popen(["sleep", "30"], start_new_session=True)
    try:
        with pytest.raises(KeyboardInterrupt), queue._paused(sleeper.pid) as stopped:
            assert stopped and _proc_state(sleeper.pid) == "T"
            os.kill(os.getpid(), signal.SIGINT)  # held while the run is stopped
            assert _proc_state(sleeper.pid) == "T"
        assert _proc_state(sleeper.pid) != "T"
    finally:
        sleeper.kill()
        sleeper.wait()
        signal.signal(signal.SIGINT, previous)


def test_list_shows_where_each_running_run_is(queue, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    teacher, chain, idle = runs / "full/eth/teacher", runs / "full/eth/cpd-exact", runs / "full/x"
    for d in (teacher, chain, idle):
        d.mkdir(parents=True)
    epochs = [
        {"event": "epoch", "epoch": 1, "seconds": 50.0, "val_seconds": 10.0, "best": True,
         "val_min_ade": 0.3, "val_min_fde": 0.6},
        {"event": "step", "epoch": 1, "step": 10, "loss": 0.5},
        {"event": "epoch", "epoch": 2, "seconds": 60.0, "val_seconds": 0.0, "best": False},
    ]  # fmt: skip
    (teacher / "log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in epochs))
    run_state.save_state(teacher, {}, {"epoch": 2, "train_config": {"epochs": 12}})
    events = [
        {"event": "iter", "steps": 64, "iter": 75, "loss": 0.1},
        {"event": "round_val", "iter": 100, "score": 0.61234},
        {"event": "round", "round": 1, "steps": 64},
        {"event": "iter", "steps": 32, "iter": 25, "loss": 0.1},
    ]
    (chain / "log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events) + '{"cut')
    (idle / "log.jsonl").write_text(json.dumps(epochs[0]) + "\n")
    sweep = runs / "full/eth/sweep-exact"  # a lambda sweep logs no iterations, only scores
    sweep.mkdir()
    events = [
        {"event": "resume", "steps": 16, "iter": 200},
        {"event": "round_val", "iter": 300, "score": 0.5},
        {"event": "round", "round": 3, "steps": 16},  # the round finished
        {"event": "round_val", "iter": 100, "score": 0.4},
    ]
    # the round in progress is the one with a mid-round state (a finished one's is gone)
    (sweep / "round03-k16").mkdir()
    (sweep / "round04-k8" / "state").mkdir(parents=True)
    paper = runs / "full/eth/sweep-paper"  # the same sweep's other target: its state there
    paper.mkdir()
    paper_val = {"event": "round_val", "iter": 100, "score": 0.3}
    (paper / "log.jsonl").write_text(json.dumps(paper_val) + "\n")
    (sweep / "log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    assert queue.progress(runs) == []  # nothing trains
    cut = len(json.dumps(epochs[-1])) + 5  # the tail starts inside the line before: dropped
    assert queue._tail_events(teacher / "log.jsonl", nbytes=cut) == [epochs[-1]]
    with (
        run_state.exclusive(teacher),
        run_state.exclusive(chain),
        run_state.exclusive(idle),
        run_state.exclusive(sweep),
        run_state.exclusive(paper),
    ):
        (idle / "log.jsonl").unlink()
        assert queue.progress(runs) == [
            "full/eth/cpd-exact: round K=32, iteration 25, last val score 0.6123 "
            "(1 rounds done in the log's tail)",
            "full/eth/sweep-exact: round K=8, iteration 100, last val score 0.4000 "
            "(1 rounds done in the log's tail)",
            "full/eth/sweep-paper: round K=8, iteration 100, last val score 0.3000 "
            "(0 rounds done in the log's tail)",
            "full/eth/teacher: epoch 2/12, best val 0.300 / 0.600 at epoch 1, "
            "1.0 min/epoch, at most 0.2 h left",
            "full/x: started, nothing logged yet",
        ]


def test_park_counts_what_it_writes_and_removes_and_refuses_above_the_cap(
    queue, tmp_path: Path
) -> None:
    """A submission's diffs are capped and a removed file counts as much as an added one,
    so a park says what it changes in parked/ and refuses above --max-change-mb."""
    runs, parked = tmp_path / "runs", tmp_path / "parked"
    files = {
        "full/eth/cpd-exact/round01-k64/teacher/weights.safetensors": b"t" * 600_000,
        "full/eth/student/best/weights.safetensors": b"s" * 1000,
    }
    _write_tree(runs, files)
    first = queue.park(runs, parked, max_mb=10, max_change_mb=1)
    assert first["change"] == {"written": 601_000, "removed": 0, "replaced": 0}
    # the same runs again: nothing changes
    assert queue.park(runs, parked, max_mb=10, max_change_mb=0)["change"] == {
        "written": 0,
        "removed": 0,
        "replaced": 0,
    }
    # the chain's teacher freed and the student changed: 600 kB removed, 1 kB written
    (runs / "full/eth/student/best/weights.safetensors").write_bytes(b"S" * 1000)
    (runs / "queue").mkdir(parents=True, exist_ok=True)
    (runs / "queue/extras-eth.done").write_bytes(b"")
    unread = queue.freed(queue.jobs(nuscenes=False), runs / "queue")
    before = (parked / "MANIFEST.json").read_text()
    with pytest.raises(ValueError, match=r"remove 1 MB.*--max-change-mb 0\.5"):
        queue.park(runs, parked, max_mb=10, leave_out=unread, max_change_mb=0.5)
    assert (parked / "MANIFEST.json").read_text() == before  # refused: parked/ untouched
    again = queue.park(runs, parked, max_mb=10, leave_out=unread, max_change_mb=1)
    # the changed student counts twice: its new contents and the old ones they replace
    assert again["change"] == {"written": 1000, "removed": 600_000, "replaced": 1000}


def test_a_held_scene_keeps_its_parked_copy_and_a_new_checkout_goes_on_from_it(
    queue, tmp_path: Path
) -> None:
    """--hold keeps scenes (their runs and their jobs' done markers) as the last park left
    them, so that one session's park can drop a chain's teachers without also carrying
    another scene's progress; never where a done job of another scene reads them."""
    runs, parked = tmp_path / "runs", tmp_path / "parked"
    pipeline = queue.jobs(nuscenes=False)
    meta = {"learner": {}, "train_config": {"epochs": 9}}
    _write_tree(
        runs,
        {
            "full/all/teacher/state/state.json": json.dumps({"epoch": 1, **meta}).encode(),
            "full/all/teacher/state/state.safetensors": b"1" * 1000,
            "full/eth/student/best/weights.safetensors": b"s" * 100,
            # a ship job's staging registry goes with its run's scene
            "full/registry-all-exact-lam0.5/ped/r01.json": b"1",
            "queue/pretrain-eth.done": b"",
        },
    )
    with pytest.raises(ValueError, match="--hold all: nothing parked to keep"):
        queue.park(runs, parked, max_mb=10, hold=["all"], pipeline=pipeline)
    with pytest.raises(ValueError, match="--hold needs the pipeline"):
        queue.park(runs, parked, max_mb=10, hold=["all"])
    first = queue.park(runs, parked, max_mb=10)
    # both scenes go on: the teacher two epochs further, ETH's PD chain done
    _write_tree(
        runs,
        {
            "full/all/teacher/state/state.json": json.dumps({"epoch": 3, **meta}).encode(),
            "full/all/teacher/state/state.safetensors": b"3" * 1000,
            "full/all/teacher/new.json": b"{}",
            "full/registry-all-exact-lam0.5/ped/r02.json": b"2",
            "full/eth/pd-exact/round01-k64/student/weights.safetensors": b"p" * 100,
            "queue/pd-eth.done": b"",
        },
    )
    kept = queue.park(runs, parked, max_mb=10, hold=["eth", "all"], pipeline=pipeline)
    assert kept["held"] == {"eth": first["parked"], "all": first["parked"]}
    assert kept["files"] == first["files"]  # PD's run and its marker wait with ETH
    assert kept["change"] == {"written": 0, "removed": 0, "replaced": 0}
    again = queue.park(runs, parked, max_mb=10, hold=["all"], pipeline=pipeline)
    assert again["held"] == {"all": first["parked"]}  # the copy's time, not the last park's
    assert {"runs/queue/pd-eth.done"} < set(again["files"])
    assert again["change"]["written"] == 100
    # a new checkout goes on from the held copy of `all` (epoch 1), and ETH's as it is
    fresh = tmp_path / "fresh"
    queue.unpark(parked, fresh)
    teacher = fresh / "runs/full/all/teacher"
    assert json.loads((teacher / "state/state.json").read_text())["epoch"] == 1
    assert not (teacher / "new.json").exists()
    staging = fresh / "runs/full/registry-all-exact-lam0.5/ped"
    assert sorted(p.name for p in staging.iterdir()) == ["r01.json"]
    done = sorted(p.name for p in (fresh / "runs/queue").glob("*.done"))
    assert done == ["pd-eth.done", "pretrain-eth.done"]
    # a scene never parked can be held: none of it is parked (a new checkout starts it)
    _write_tree(runs, {"full/hotel/teacher/log.jsonl": b"epoch 1\n"})
    new = queue.park(runs, parked, max_mb=10, hold=["hotel", "all"], pipeline=pipeline)
    assert new["held"] == {"hotel": None, "all": first["parked"]}
    assert not any(n.startswith("runs/full/hotel/") for n in new["files"])
    # refused: a scene that is not there; a held scene read by a job of another scene,
    # done since the park or running
    with pytest.raises(ValueError, match="--hold zara1: not a scene of runs/full"):
        queue.park(runs, parked, max_mb=10, hold=["zara1"], pipeline=pipeline)
    (runs / "queue/test.done").write_bytes(b"")  # test reads every scene's sweep and PD
    with pytest.raises(ValueError, match="test is done since the park held"):
        queue.park(runs, parked, max_mb=10, hold=["eth"], pipeline=pipeline)
    (runs / "queue/test.done").unlink()
    (runs / "queue/test.pid").write_text(str(os.getpid()))
    with pytest.raises(ValueError, match="test is running and reads the held"):
        queue.park(runs, parked, max_mb=10, hold=["eth"], pipeline=pipeline)
    (runs / "queue/test.pid").unlink()
    # a live park stages a held scene as an empty directory, its runs not waited for
    stage = tmp_path / "stage"
    queue.stage_live(runs, stage, wait=0, skip_scenes=("all",))
    assert (stage / "full/all").is_dir() and not any((stage / "full/all").iterdir())
    assert (stage / "full/eth/pd-exact/round01-k64/student/weights.safetensors").is_file()
    staged = queue.park(stage, parked, max_mb=10, hold=["all"], pipeline=pipeline)
    assert staged["held"] == {"all": first["parked"]}
    assert "runs/full/all/teacher/state/state.json" in staged["files"]
    # without --hold every scene's progress is parked
    last = queue.park(runs, parked, max_mb=10)
    assert "held" not in last
    assert {"runs/queue/pd-eth.done", "runs/full/all/teacher/new.json"} <= set(last["files"])


def test_park_leaves_out_the_vehicles_frees_without_their_data_root(
    queue, tmp_path: Path, monkeypatch
) -> None:
    """A park from a shell without CDDM_NUSCENES_ROOT (whose queue would list no vehicle
    jobs) still leaves out what the done ship-vehicle job frees."""
    monkeypatch.delenv("CDDM_NUSCENES_ROOT", raising=False)
    done = tmp_path / "markers"
    done.mkdir()
    (done / "ship-vehicle.done").write_text("")
    assert "ship-vehicle" not in {j.name for j in queue.jobs()}
    assert queue.freed(queue.jobs(), done) == []
    assert set(queue.park_leave_out(queue.SCENES, done)) == set(queue.shipped("vehicle"))


@pytest.mark.parametrize("live", [False, True])
@pytest.mark.parametrize("killed_at", [2, 3])
def test_park_carries_the_best_checkpoint_its_state_names(
    queue, tmp_path: Path, synthetic_windows, monkeypatch, killed_at: int, live: bool
) -> None:
    """A run stopped between the save of its state and the swap of the best it staged
    (at epoch 2 of 3: unfinished; at 3: finished) is parked with that staged best as
    its best/, the one the state names, and never with the staged directory itself;
    alike when parked from a live park's copy of the runs (a run paused there)."""
    from cddm.store import checkpoint
    from cddm.training.pretrain import pretrain
    from tests.conftest import TINY

    train, val = synthetic_windows
    teacher = tmp_path / "here" / "runs" / "full" / "eth" / "teacher"
    kw = {"role": "teacher", "train_set": train, "val_set": val, "progress": False}
    kw["data"] = {"dataset": "synthetic"}
    real, calls = run_state.promote_best, {"n": 0}

    def stopped(out: Path) -> None:
        calls["n"] += 1
        if calls["n"] == killed_at:
            raise KeyboardInterrupt
        real(out)

    monkeypatch.setattr(run_state, "promote_best", stopped)
    cfg = TINY.override(epochs=3, lr=3e-3)
    with pytest.raises(KeyboardInterrupt):
        pretrain(cfg, out=teacher, **kw)
    monkeypatch.undo()
    assert checkpoint.read_card(teacher / "best.staged").epoch == killed_at
    assert checkpoint.read_card(teacher / "best").epoch == killed_at - 1
    runs = teacher.parent.parent.parent
    if live:  # what --park --live copies of a paused run, then parks
        queue._copy_tree(runs, tmp_path / "stage")
        runs = tmp_path / "stage"
    parked = tmp_path / "parked"
    manifest = queue.park(runs, parked, max_mb=10)
    assert not any("best.staged" in name for name in manifest["files"])
    assert "runs/full/eth/teacher/best/card.json" in manifest["files"]
    fresh = tmp_path / "fresh"
    queue.unpark(parked, fresh)
    moved = fresh / "runs/full/eth/teacher"
    assert checkpoint.read_card(moved / "best").epoch == killed_at
    checkpoint.load_checkpoint(moved / "best")  # whole
    info = pretrain(cfg, out=moved, **kw)  # goes on (or, finished, stays) from there
    assert info.epochs_run == 3 and checkpoint.read_card(moved / "best").epoch == info.best_epoch


def _echo_jobs(queue, order: Path, *names_after: tuple[str, tuple[str, ...]]) -> list:
    """Jobs that write their name to ``order`` as they run, each after the named ones."""
    return [_sh(queue, n, f"echo {n} >> {order}", after=after) for n, after in names_after]


def test_deferred_jobs_are_not_started_and_the_rest_run_past_them(queue, tmp_path: Path) -> None:
    order = tmp_path / "order"
    jobs = _echo_jobs(queue, order, ("sweep-a", ()), ("spread-a", ("sweep-a",)), ("baseline-a", ()))
    # the deferred chain and what waits on it stay waiting; the baseline takes the slot
    assert queue.run(jobs, slots=1, threads=1, poll=0.05, defer=("sweep-*",)) == 1
    assert order.read_text().split() == ["baseline-a"]
    assert [queue.state(j) for j in jobs] == ["waiting", "waiting", "done"]
    # a later queue without --defer goes on with them
    assert queue.run(jobs, slots=1, threads=1, poll=0.05) == 0
    assert order.read_text().split() == ["baseline-a", "sweep-a", "spread-a"]


def test_first_jobs_take_a_free_slot_before_earlier_ready_ones(queue, tmp_path: Path) -> None:
    order = tmp_path / "order"
    jobs = _echo_jobs(
        queue,
        order,
        ("sweep-a", ()),
        ("spread-a", ("sweep-a",)),
        ("baseline-a", ()),
        ("ship-all", ("sweep-a",)),
    )
    # ship-all is ready only after the sweep; then it goes ahead of spread and baseline
    assert queue.run(jobs, slots=1, threads=1, poll=0.05, first=("ship-*",)) == 0
    assert order.read_text().split() == ["sweep-a", "ship-all", "spread-a", "baseline-a"]


@pytest.mark.parametrize("flag, typo", [("--defer", "sweep-zarra1"), ("--first", "shipall")])
def test_a_pattern_that_matches_no_job_is_refused(queue, capsys, flag: str, typo: str) -> None:
    with pytest.raises(SystemExit):
        queue.main([flag, typo])
    assert f"{flag}: no job matches {typo}" in capsys.readouterr().err
