"""The paper-budget pipeline (issue 11) as a queue of resumable jobs on a few slots.

Every job is a command that can be run again after an interruption and picks up
where it stopped (training state every epoch, distillation state every val
score, finished evaluations skipped), so a machine that is shared by sessions
only has to run this again. It starts, in priority order, every job whose
dependencies are done while a slot is free (default two slots of one torch
thread each: two runs at once are the best use of two cores).

State under ``runs/queue/``: ``<job>.done`` after exit status 0, ``<job>.failed``
(exit status and time) otherwise, ``<job>.log`` the job's output, ``<job>.pid``
while it runs. Jobs run in their own sessions and outlive the queue, so the
queue can be stopped and started again (with new jobs, say) without touching
the running ones: it adopts them. A failed job is not retried unless
``--retry`` is given; jobs that depend on it wait.

    CDDM_DATA_ROOT=... nohup .venv/bin/python scripts/full_queue.py > runs/queue.log 2>&1 &
    .venv/bin/python scripts/full_queue.py --list     # the jobs and their state
    .venv/bin/python scripts/full_queue.py --collect  # running pretraining logs -> results/
    .venv/bin/python scripts/full_queue.py --park --live  # runs/ -> parked/, runs go on
    .venv/bin/python scripts/full_queue.py --stop     # the queue and its jobs
    .venv/bin/python scripts/full_queue.py --park     # runs/ -> parked/, once stopped

A new checkout of main is all that goes from one machine to the next, and ``runs/``
is not tracked: at the end of a session ``--park`` copies what the runs need to go on
(every run's state or, once finished, its best checkpoint; done markers; not what no job
still to run reads, such as a CPD chain's round teachers once its sweep is done) into the
tracked ``parked/``, and a queue started in a new checkout restores it run by run
before it starts anything. ``--park --live`` leaves the jobs running: it copies each
running run just after its next save (every epoch, or every val score), paused for the
copy, and parks the copy; plain ``--park`` wants them stopped first.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import fnmatch
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
QUEUE = ROOT / "runs" / "queue"
RUNS, RESULTS = ROOT / "runs" / "full", ROOT / "results" / "full"
PARKED = ROOT / "parked"  # tracked: what a new checkout needs to go on (--park)
SCENES = ("eth", "hotel", "univ", "zara1", "zara2")


@dataclass(frozen=True)
class Job:
    name: str
    command: list[str]
    env: dict[str, str]
    after: tuple[str, ...] = ()
    # what no later job reads once this one is done (glob patterns of files under
    # runs/full): --park leaves them out then. A CPD chain's accelerated teachers (an
    # H=256 model per round, 22 MB each: about 130 MB a chain) are read only by the
    # chain itself, its scene's lambda sweep and the spread diagnostic after them; a
    # shipped chain's only by its ship job.
    frees: tuple[str, ...] = ()
    # the directory of runs/full it writes ("": several, or none): --park --hold keeps a
    # held scene's done markers with its runs
    scene: str = ""


# a benchmark CPD chain's round teachers (scripts/run_val_sweep.sh's chain)
CHAIN_TEACHERS = "cpd-exact/round*/teacher/*"


# the run each shipped model is distilled from (scripts/ship_full_registry.sh)
SHIPPED_RUNS = {"pedestrian": "all", "vehicle": "nuscenes-trainval"}


def shipped(model: str) -> tuple[str, ...]:
    """What a ship job (scripts/ship_full_registry.sh) frees once done: its chain's round
    teachers, its staging registry (every round's teacher and student, published by the
    chain) and the fresh registry it swapped into registry/."""
    run = SHIPPED_RUNS[model]
    return (f"{run}/cpd-*/round*/teacher/*", f"registry-{run}-*", f"registry-ship-{model}/*")


def park_leave_out(scenes: tuple[str, ...], queue: Path) -> list[str]:
    """What ``--park`` leaves out: the ``frees`` of every done job of the whole pipeline,
    the vehicles' included whether or not CDDM_NUSCENES_ROOT is set in the parking shell
    (what a done job frees does not depend on it; without this a park from a plain shell
    carried a shipped chain's 140 MB of round teachers and staging registry)."""
    return freed(jobs(scenes, nuscenes=True), queue)


def freed(all_jobs: list[Job], queue: Path) -> list[str]:
    """The ``frees`` patterns of every done job (by the done markers in ``queue``)."""
    return [p for j in all_jobs if (queue / f"{j.name}.done").is_file() for p in j.frees]


def spread_job(scene: str, frees_teachers: bool = True) -> Job:
    """The sample-spread diagnostic on val (``scripts/sample_spread.py``) once a scene's
    PD chain and CPD sweep are done: 256 windows, the H=256 teacher at 128 steps its
    cost (about 20 minutes on one thread for the vehicles). It is the last reader of the
    CPD chain's round teachers (its H=256 rows at K = 4 and 2): they are freed after it,
    so it comes right after its scene's jobs."""
    cmd = [".venv/bin/python", "scripts/sample_spread.py", "--layout", "full", "--scene", scene]
    after = (f"sweep-{scene}", f"pd-{scene}")
    frees = (f"{scene}/{CHAIN_TEACHERS}",) if frees_teachers else ()
    return Job(f"spread-{scene}", [*cmd, "--max-windows", "256"], {}, after, frees, scene)


# the scene of the paper's Tables IV-VI (scripts/run_full_extras.sh), and the widths of
# its other students (Table IV; the teacher's own width is the other row)
EXTRAS_SCENE = "eth"
EXTRAS_HIDDENS = (64,)


def extras_jobs(scenes: tuple[str, ...]) -> list[Job]:
    """Tables IV-VI on ETH: the students of other widths pretrained as soon as ETH's
    teacher is (they need nothing else), then best-of-N, the ablations and the
    width chains once the five-scene choice is made (every sweep done). The extras read
    the CPD chain's round teachers (the 8-step one, and every one through
    --teachers-from), so on ETH they, not the spread diagnostic, free them; and the width
    chains' round students (as wide as the teacher: about 20 MB each) once scored.

    What that holds in parked/: ETH's round teachers (six of about 23 MB) stay parked
    until the last of the five sweeps is done and the extras have run, beside each other
    scene's chain until its spread job, and the H=256 width chain's round students while
    it runs; parks in those sessions need --max-mb above the default."""
    s = EXTRAS_SCENE
    run = f"runs/full/{s}"
    out = []
    for h in EXTRAS_HIDDENS:
        cmd = [
            ".venv/bin/cddm", "train", "--scene", s, "--role", "student", "--preset", "full",
            "--hidden", str(h), "--encoder-from", f"{run}/teacher/best",
            "--out", f"{run}/student-h{h}", "--no-progress",
        ]  # fmt: skip
        out.append(Job(f"pretrain-{s}-h{h}", cmd, {}, (f"pretrain-{s}",), scene=s))
    after = (
        *(f"pretrain-{s}-h{h}" for h in EXTRAS_HIDDENS),
        f"spread-{s}",
        *(f"sweep-{x}" for x in scenes),
    )
    env = {"SCENE": s, "HIDDENS": " ".join(map(str, EXTRAS_HIDDENS))}
    # two jobs on two slots: Tables V and VI (H=16 rounds and sampling, minutes; what
    # they leave parks small) and Table IV (the width chains, hours); then a join that
    # frees what both read, once neither does
    parts = [f"extras-{s}-{part}" for part in ("tables", "widths")]
    for name, part in zip(parts, ("tables", "widths"), strict=True):
        cmd = ["scripts/run_full_extras.sh"]
        out.append(Job(name, cmd, {**env, "PART": part}, after, scene=s))
    frees = (f"{s}/{CHAIN_TEACHERS}", f"{s}/cpd-h*/round*/student/*")
    join = [".venv/bin/python", "-c", "pass"]  # nothing to run: its done marker frees them
    out.append(Job(f"extras-{s}", join, {}, tuple(parts), frees, s))
    return out


def paired_job(scene: str) -> Job:
    """``scripts/paired_val.py`` once a scene's PD chain and CPD sweep are done: the sweep's
    configurations, PD and DDIM against the val choice, paired (minutes on one thread)."""
    cmd = [".venv/bin/python", "scripts/paired_val.py", "--scene", scene]
    return Job(f"paired-{scene}", cmd, {}, (f"sweep-{scene}", f"pd-{scene}"), scene=scene)


def jobs(scenes: tuple[str, ...] = SCENES, nuscenes: bool | None = None) -> list[Job]:
    """The pipeline in priority order: the vehicles', ETH's, then scene by scene;
    ``nuscenes``: the vehicles' chain too (None: where CDDM_NUSCENES_ROOT is set)."""
    out: list[Job] = []
    for scene in (*scenes, "all"):
        run = ["scripts/run_full_cpu.sh"]
        out.append(Job(f"pretrain-{scene}", run, {"SCENE": scene}, scene=scene))
        pd = [
            ".venv/bin/cddm", "distill", "--scene", scene, "--preset", "full", "--no-progress",
            "--teacher", f"runs/full/{scene}/student/best", "--method", "pd", "--lam", "0",
            "--target", "exact", "--out", f"runs/full/{scene}/pd-exact",
        ]  # fmt: skip
        if scene != "all":  # `all` is the serving model: no benchmark baselines, no sweep
            # the sweep (the CPD chain, then a student per target x lambda) before PD: it is
            # the longer, so one free slot starts it first
            sweep = ["scripts/run_val_sweep.sh"]
            after = (f"pretrain-{scene}",)
            out.append(Job(f"sweep-{scene}", sweep, {"SCENES": scene}, after, scene=scene))
            out.append(Job(f"pd-{scene}", pd, {}, after, scene=scene))
            # ETH's chain teachers are read by the extras (Tables IV-VI), which free them;
            # whatever the scene list (a park with fewer scenes must not drop them)
            out.append(spread_job(scene, frees_teachers=scene != EXTRAS_SCENE))
            out.append(paired_job(scene))
    # nuScenes vehicles (issue 14; where CDDM_NUSCENES_ROOT is set): its own val sweep,
    # so its chain needs nothing of the pedestrians' and can finish a benchmark sooner
    if nuscenes or (nuscenes is None and os.environ.get("CDDM_NUSCENES_ROOT")):
        ns = ["scripts/run_nuscenes_full.sh"]

        def stage(
            name: str, env: str, after: tuple[str, ...] = (), frees: tuple[str, ...] = (),
            scene: str = "nuscenes",
        ) -> Job:  # fmt: skip
            return Job(name, ns, {"STAGE": env}, after, frees, scene)

        out.append(stage("pretrain-nuscenes", "pretrain"))
        out.append(stage("sweep-nuscenes", "sweep", ("pretrain-nuscenes",)))
        out.append(stage("pd-nuscenes", "pd", ("pretrain-nuscenes",)))
        out.append(stage("test-nuscenes", "test", ("pd-nuscenes", "sweep-nuscenes")))
        # the served vehicle model: trained on train + val beside the benchmark's stages
        # (a teacher's hours off the chain's critical path), then distilled with the
        # configuration chosen on val, once the sweep is done: it needs nothing of the
        # test stage (hours of the H=256 teacher at 128 steps), so it does not wait for it
        out.append(stage("pretrain-vehicle", "trainval", scene="nuscenes-trainval"))
        ship_after = ("sweep-nuscenes", "pretrain-vehicle")
        trainval = "nuscenes-trainval"
        out.append(stage("ship-vehicle", "ship", ship_after, shipped("vehicle"), trainval))
        # DDIM at the PD chain's other K, for the steps figure (minutes, so before the
        # hours below; after the test stage: the K it scores in ddim.json are not redone)
        ddim_after = ("pd-nuscenes", "test-nuscenes")
        out.append(stage("ddim-steps-nuscenes", "ddim-steps", ddim_after))
        # the teacher on the whole test split (hours), after the served model's jobs
        whole = stage("teacher-all-nuscenes", "teacher-all", ("test-nuscenes",))
        out.append(whole)
        # the val diagnostics last (below ETH's pretraining): the spread job frees the CPD
        # chain's round teachers (about 130 MB of parked/), and the park that drops them
        # should not be the one that also carries a served model and a new snapshot
        out.append(spread_job("nuscenes"))
        out.append(paired_job("nuscenes"))
    # The vehicles' chain first (a whole benchmark, about a tenth of the pedestrians'
    # work, so the first to finish), then ETH's chain, `all` (the shipped model) and
    # the other leave-one-out scenes. The five-scene CPD choice needs every scene's
    # sweep, and each scene's chain is a teacher's hours, then its sweep's: the other
    # scenes' teachers start before any of their sweeps, so that the last teacher ends
    # as soon as it can and the sweeps left then fill both slots to the end (scene by
    # scene, the last teacher's sweep and PD would run alone beside an idle slot).
    ns_jobs = ("pretrain", "pd", "sweep", "test", "teacher-all", "ddim-steps")
    order: dict[str, float] = {f"{k}-nuscenes": 0 for k in ns_jobs}
    order["spread-nuscenes"] = order["paired-nuscenes"] = 1.5  # after ETH's chain starts
    order["spread-eth"] = order["paired-eth"] = 1
    order["pretrain-vehicle"] = order["ship-vehicle"] = 0
    order.update({"pretrain-eth": 1, "pd-eth": 1, "sweep-eth": 1, "pretrain-all": 2})
    # but a scene's short jobs after its sweep (PD, minutes; the spread, which frees the
    # chain's six H=256 round teachers, 132 MB that one session's park can hardly carry
    # beside anything else; the paired check) before another teacher starts: a scene is
    # finished, and parked small, as soon as its sweep is done
    for s in (s for s in scenes if s != EXTRAS_SCENE):
        order.update({f"pd-{s}": 2.5, f"spread-{s}": 2.5, f"paired-{s}": 2.5, f"pretrain-{s}": 3})
    out.sort(key=lambda j: order.get(j.name, 4))
    # test once, with the configuration chosen on val over all five scenes
    if tuple(scenes) == SCENES:
        # each scene's baseline on test (the H=256 teacher at 128 steps, about half an
        # hour a scene) needs nothing of the val choice: a job per scene, after every
        # scene's chain in the order, so that it takes a slot nothing of those is ready
        # for, and the test job waits for them (inside it they would run one by one)
        baselines = [
            Job(
                f"baseline-{s}",
                ["scripts/run_full_test.sh"],
                {"SCENES": s, "STAGE": "baseline"},
                (f"pretrain-{s}",),
                scene=s,
            )
            for s in scenes
        ]
        out.extend(baselines)  # after every scene's chain, before the jobs of the choice
        every = tuple(f"{k}-{s}" for s in scenes for k in ("sweep", "pd", "baseline"))
        out.append(Job("test", ["scripts/run_full_test.sh"], {}, every))
        # and the shipped pedestrian model rebuilt from `all` with that configuration
        sweeps = tuple(f"sweep-{s}" for s in scenes)
        ship = ["scripts/ship_full_registry.sh"]
        ship_all: tuple[str, ...] = ("pretrain-all", *sweeps)
        out.append(Job("ship-all", ship, {}, ship_all, shipped("pedestrian"), "all"))
        # Tables IV-VI on ETH: its other widths' pretraining beside ETH's chain, the rest
        # once the five-scene choice is made (the driver applies the rule itself; the
        # report takes their H=16, N=20 rows from the test job)
        extras = extras_jobs(tuple(scenes))
        pretrain_widths = [j for j in extras if j.name.startswith("pretrain-")]
        at = next(i for i, j in enumerate(out) if j.name == "pretrain-all")
        out[at:at] = pretrain_widths  # after ETH's chain (and its diagnostics)
        out.extend(j for j in extras if j not in pretrain_widths)
    return out


def _alive(pid_file: Path) -> bool:
    try:
        os.kill(int(pid_file.read_text().strip()), 0)
    except (FileNotFoundError, ValueError, ProcessLookupError):
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def settle(job: Job) -> str | None:
    """Record a finished job's exit status; returns it as a line for the log."""
    rc_file = QUEUE / f"{job.name}.rc"
    if not rc_file.is_file():
        return None
    rc = rc_file.read_text().strip()
    stamp = time.strftime("%H:%M:%S", time.gmtime())
    if rc == "0":
        (QUEUE / f"{job.name}.done").write_text(f"{stamp}\n")
    else:
        (QUEUE / f"{job.name}.failed").write_text(f"exit {rc} at {stamp}\n")
    rc_file.unlink()
    (QUEUE / f"{job.name}.pid").unlink(missing_ok=True)
    return f"{stamp} {job.name} exit {rc}"


def state(job: Job) -> str:
    """done, failed, running (also when started by an earlier queue) or waiting."""
    if (QUEUE / f"{job.name}.done").is_file():
        return "done"
    if (QUEUE / f"{job.name}.failed").is_file():
        return "failed"
    if (QUEUE / f"{job.name}.rc").is_file() or _alive(QUEUE / f"{job.name}.pid"):
        return "running"
    return "waiting"


def start(job: Job, threads: int) -> subprocess.Popen[bytes]:
    """Start a job in its own session (it outlives the queue: a queue started again
    adopts it by its pid file); its wrapper writes the exit status to ``<job>.rc``."""
    env = {
        **os.environ,
        **job.env,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "THREADS": str(threads),
    }
    log = (QUEUE / f"{job.name}.log").open("ab")
    stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    log.write(f"--- {stamp} start {' '.join(job.command)} {job.env}\n".encode())
    log.flush()
    pid, rc = QUEUE / f"{job.name}.pid", QUEUE / f"{job.name}.rc"
    wrapper = f'echo $$ > "{pid}"; "$@"; echo $? > "{rc}.tmp"; mv "{rc}.tmp" "{rc}"'
    return subprocess.Popen(
        ["bash", "-c", wrapper, job.name, *job.command],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=log,
        start_new_session=True,
    )


def run(
    all_jobs: list[Job],
    slots: int,
    threads: int,
    poll: float,
    defer: tuple[str, ...] = (),
    first: tuple[str, ...] = (),
) -> int:
    """Run every job to the end (or to a failure that blocks the rest); 0 if all are done.

    Jobs whose names match a pattern of ``defer`` are not started (a running one is
    adopted as usual): near the end of a session, a CPD chain that cannot finish before
    the park would leave 130 MB of round teachers too many to park, so the slot is given
    to jobs that end in time (a scene's test baseline, say) and the chain waits for the
    next queue. Jobs matching a pattern of ``first`` take a free slot before any other
    ready job (in the pipeline's order among themselves): the other way round, a chain
    that can still finish before the park goes ahead of the short, parkable jobs (a
    baseline's partial state parks in kilobytes; a chain cut at the park does not).
    """
    if first:  # stable: the pipeline's order within each group
        all_jobs = sorted(
            all_jobs, key=lambda j: not any(fnmatch.fnmatchcase(j.name, p) for p in first)
        )
    children: dict[str, subprocess.Popen[bytes]] = {}  # started by this queue
    names = {j.name for j in all_jobs}
    for j in all_jobs:
        missing = set(j.after) - names
        if missing:
            raise ValueError(f"job {j.name} depends on unknown jobs {sorted(missing)}")
    while True:
        for j in all_jobs:
            child = children.get(j.name)
            if child is not None and child.poll() is not None:  # exited (reaped)
                del children[j.name]
                if not (QUEUE / f"{j.name}.rc").is_file():  # killed before its wrapper ended
                    (QUEUE / f"{j.name}.rc").write_text(f"{child.returncode}\n")
            line = settle(j)
            if line:
                print(line, flush=True)
        states = {j.name: state(j) for j in all_jobs}
        for name in children:  # started, its pid file maybe not written yet
            states[name] = "running"
        busy = sum(s == "running" for s in states.values())
        for job in all_jobs:
            if busy >= slots:
                break
            ready = states[job.name] == "waiting" and all(states[d] == "done" for d in job.after)
            if ready and not any(fnmatch.fnmatchcase(job.name, p) for p in defer):
                children[job.name] = start(job, threads)
                states[job.name] = "running"
                busy += 1
                print(f"{time.strftime('%H:%M:%S', time.gmtime())} start {job.name}", flush=True)
        if busy == 0:
            blocked = [n for n, s in states.items() if s != "done"]
            print(
                f"queue idle; not done: {blocked or 'none'}"
                + (f" (deferred: {', '.join(defer)})" if defer else ""),
                flush=True,
            )
            return 1 if blocked else 0
        time.sleep(poll)


def collect(runs: Path, results: Path) -> list[Path]:
    """Copy what changed of what the report reads while runs go on: every pretraining log
    (``runs/<scene>/<role>/log.jsonl`` to ``results/<scene>/<role>_log.jsonl``, the
    progress table; a finished stage copies its own) and every finished distillation
    round's report (``runs/<scene>/<run>/round<n>-k<K>/report.json``, a lambda sweep's
    ``<run>/lam<l>/...`` too, to ``results/<scene>/rounds/<run>/round<n>-k<K>.json``, and
    the run's ``config.json`` beside them: the distillation-fit section). Returns the
    copies made."""
    pairs = []
    for log in sorted(runs.glob("*/*/log.jsonl")):
        role = log.parent.name
        if role in ("teacher", "student"):
            pairs.append((log, results / log.parent.parent.name / f"{role}_log.jsonl"))
    chains = set()
    for pattern in ("*/*/round*/report.json", "*/*/lam*/round*/report.json"):
        for rep in sorted(runs.glob(pattern)):
            rel = rep.parent.relative_to(runs)  # <scene>/<run>[/lam<l>]/round<n>-k<K>
            dest = results / rel.parts[0] / "rounds" / Path(*rel.parts[1:-1]) / f"{rel.name}.json"
            pairs.append((rep, dest))
            chains.add(Path(*rel.parts[:2]))
    for chain in sorted(chains):  # what each ran with (a sweep's: for all its lambdas)
        if (runs / chain / "config.json").is_file():
            dest = results / chain.parts[0] / "rounds" / chain.parts[1] / "config.json"
            pairs.append((runs / chain / "config.json", dest))
    copied = []
    for src, dest in pairs:
        text = src.read_bytes()
        if dest.is_file() and dest.read_bytes() == text:
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(text)
        copied.append(dest)
    return copied


def _tail_events(log: Path, nbytes: int = 1 << 18) -> list[dict[str, Any]]:
    """The events of the last ``nbytes`` of a run's log (a cut first line is dropped)."""
    try:
        with log.open("rb") as f:
            start = max(0, log.stat().st_size - nbytes)
            f.seek(start)
            lines = f.read().decode(errors="replace").splitlines()[1 if start else 0 :]
    except FileNotFoundError:
        return []
    out = []
    for line in lines:
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def _rounds_in_progress(owner: Path) -> list[int]:
    """The K of each round directory of ``owner`` holding a mid-round state."""
    return [
        int(d.name.rsplit("-k", 1)[1])
        for d in sorted(owner.glob("round*-k*"))
        if any((d / x).is_dir() for x in _STATE_DIRS) and d.name.rsplit("-k", 1)[1].isdigit()
    ]


def progress(runs: Path) -> list[str]:
    """A line for each run that trains now (its lock is held): a pretraining run's epoch,
    best val epoch, minutes per epoch and the most hours left; a distillation run's
    round (its K), iteration and last val score."""
    lines = []
    held = [k for k in sorted(_walk(runs, ".lock")) if k.parent != runs / "queue" and _held(k)]
    # the round in progress: the one holding a mid-round state (a sweep's "round" events
    # name the round just finished), shared by the directories one process holds (a
    # sweep over targets keeps its state under the first)
    by_pid: dict[int | None, list[int]] = {}
    for lock in held:
        by_pid.setdefault(_lock_pid(lock), []).extend(_rounds_in_progress(lock.parent))
    for lock in held:
        owner = lock.parent
        events = _tail_events(owner / "log.jsonl")
        epochs = [e for e in events if e.get("event") == "epoch"]
        name = owner.relative_to(runs).as_posix()
        if epochs:
            last = epochs[-1]
            try:
                meta = json.loads(run_json(owner).read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                meta = {}
            total = int(meta.get("train_config", {}).get("epochs", last["epoch"]))
            recent = [e["seconds"] + e.get("val_seconds", 0.0) for e in epochs[-4:]]
            per = sum(recent) / len(recent)
            bests = [e for e in epochs if e.get("best")]
            best = (
                f"best val {bests[-1]['val_min_ade']:.3f} / {bests[-1]['val_min_fde']:.3f} "
                f"at epoch {bests[-1]['epoch']}"
                if bests
                else "no better val in the log's tail"
            )
            left = (total - last["epoch"]) * per / 3600
            lines.append(
                f"{name}: epoch {last['epoch']}/{total}, {best}, "
                f"{per / 60:.1f} min/epoch, at most {left:.1f} h left"
            )
            continue
        # distillation: a chain logs its iterations; a lambda sweep only its val scores
        # (of every lambda in turn) and its resumes
        marks = [e for e in events if e.get("event") in ("iter", "resume", "round_val")]
        steps = [e["steps"] for e in events if e.get("event") in ("iter", "resume", "round")]
        scores = [e for e in events if e.get("event") == "round_val"]
        rounds = sum(e.get("event") == "round" for e in events)
        # the K: the run's own mid-round state, its last iteration's (a chain logs them),
        # the state of another directory its process holds, or its log's last
        own = _rounds_in_progress(owner)
        iters = [e["steps"] for e in events if e.get("event") == "iter"]
        current = own or iters[-1:] or by_pid.get(_lock_pid(lock), [])
        if current:
            steps.append(current[-1])
        if marks:
            k = f"K={steps[-1]}" if steps else "K unknown"
            score = f", last val score {scores[-1]['score']:.4f}" if scores else ""
            lines.append(
                f"{name}: round {k}, iteration {marks[-1]['iter']}{score} "
                f"({rounds} rounds done in the log's tail)"
            )
        else:
            lines.append(f"{name}: started, nothing logged yet")
    return lines


# What --park leaves out: a save in progress or superseded (the state that counts is
# ``state/``, or ``state.old/`` in the instant of a swap), locks, the queue's logs and pid
# files, and the training state of a finished pretraining run (``finished.json`` says it
# finished; its ``best/`` checkpoint is what the next stage reads).
_SKIP_DIRS = {"state.tmp", "__pycache__"}
# A pretraining run's staged best checkpoint (and the best/ a swap moved aside) is parked
# as its best/ where its state names it (cddm.training.state.best_for), never as itself;
# a live park's copy of the runs keeps both, for park to choose from.
_SKIP_WHEN_PARKED = {"best.staged", "best.old"}
_SKIP_FILES = {".lock"}
_STATE_DIRS = ("state", "state.old")


def _parked_files(runs: Path) -> list[Path]:
    """The files under ``runs`` that a new checkout needs to go on where this one stopped."""
    out = []
    for path in sorted(runs.rglob("*")):
        if not path.is_file() or path.name in _SKIP_FILES or path.suffix == ".tmp":
            continue
        rel = path.relative_to(runs)
        parts = set(rel.parts[:-1])
        if parts & (_SKIP_DIRS | _SKIP_WHEN_PARKED):
            continue
        state_dirs = [i for i, part in enumerate(rel.parts[:-1]) if part in _STATE_DIRS]
        if state_dirs:
            i = state_dirs[0]
            owner = runs.joinpath(*rel.parts[:i])
            if _done_for_good(owner / "finished.json"):
                continue  # a finished run: no state needed
            if rel.parts[i] == "state.old" and (owner / "state" / "state.json").is_file():
                continue  # superseded by a complete state/
        out.append(rel)
    return out


def _matches(rel: Path, patterns: tuple[str, ...] | list[str]) -> bool:
    """Whether ``rel`` (``full/...``) matches a glob pattern given under ``runs/full``."""
    under = Path(*rel.parts[1:]).as_posix()
    return any(fnmatch.fnmatchcase(under, p) for p in patterns)


def _sha256(path: Path) -> str:
    from cddm.store.checkpoint import sha256_file  # torch: only when parking

    return sha256_file(path)


def _state_owners(runs: Path, files: list[Path]) -> dict[Path, int]:
    """Every directory whose training state is parked, with the bytes of that state."""
    owners: dict[Path, int] = {}
    for f in files:
        hits = [i for i, part in enumerate(f.parts[:-1]) if part in _STATE_DIRS]
        if hits:
            owner = Path(*f.parts[: hits[0]])
            owners[owner] = owners.get(owner, 0) + (runs / f).stat().st_size
    return owners


def _held(lock: Path) -> bool:
    """Whether a live process holds the flock on ``lock`` (a run training, the queue)."""
    try:
        fd = os.open(lock, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def _done_for_good(record: Path) -> bool:
    """Whether the run whose ``finished.json`` is ``record`` needs no state in a park: it
    ran its whole schedule. One stopped early keeps its state (a student's is small; the
    full preset's teachers run every epoch): a later, longer patience goes on from it
    (cddm.training.pretrain), and without it would be refused."""
    if not record.is_file():
        return False
    return _finished_record(json.loads(record.read_text())) is not None


def _finished_record(meta: dict[str, Any]) -> dict[str, Any] | None:
    """``finished.json`` for a pretraining state that ran its whole schedule (a run
    finished by code from before the record existed), else None."""
    cfg = meta.get("train_config", {})
    if int(meta.get("epoch", 0)) >= int(cfg.get("epochs", 1 << 30)):
        return {k: v for k, v in meta.items() if k != "learner"}
    return None


def park_change(old: dict[str, Any] | None, new: dict[str, Any]) -> dict[str, int]:
    """What replacing the parked manifest ``old`` (None: nothing parked) with ``new``
    changes in the tracked tree, in bytes: files added or changed (their new contents),
    files removed (their old contents) and the old contents of the changed ones
    (``replaced``). A submission's diffs are limited, and a binary diff carries both
    directions: a removed file counts as much as an added one, a changed one about twice
    (an H=256 snapshot and best checkpoint, 44 MB changed, were 79 MB of diff)."""
    before = (old or {}).get("files", {})
    after = new["files"]
    changed = [n for n, f in after.items() if before.get(n, {}).get("sha256") != f["sha256"]]
    written = sum(after[n]["bytes"] for n in changed)
    replaced = sum(before[n]["bytes"] for n in changed if n in before)
    removed = sum(f["bytes"] for n, f in before.items() if n not in after)
    return {"written": written, "removed": removed, "replaced": replaced}


def park(
    runs: Path,
    dest: Path,
    max_mb: float,
    compact_mb: float = 20.0,
    leave_out: tuple[str, ...] | list[str] = (),
    max_change_mb: float | None = None,
    hold: tuple[str, ...] | list[str] = (),
    pipeline: list[Job] | None = None,
) -> dict[str, Any]:
    """Copy what a new checkout needs from ``runs`` (``runs/full`` and the queue's done
    markers) into ``dest`` (tracked in git: a new checkout of main is all that is carried
    between machines), replacing what ``dest`` held. Returns the manifest written to
    ``dest/MANIFEST.json`` (every file with its size and SHA-256). Refused while a run
    trains (its lock is held) or the queue runs: ``--stop`` first, or park a copy made
    by :func:`stage_live` (``--park --live``).

    Files are copied as they are, except training state above ``compact_mb`` (an H=256
    model's, 88 MB with its EMA and AdamW moments): an unfinished pretraining run is
    parked as its snapshot (``cddm.training.snapshot``: fp16, no moments, ~32 MB; the
    restored run is marked), and the state of a distillation round in progress is
    compacted the same way (``compact_round_state``; the resumed round logs it). A
    finished pretraining run is parked without its state, by ``finished.json``. Refused
    above ``max_mb`` (git keeps every parked version in its history). ``leave_out``: glob
    patterns of files under ``runs/full`` that no job still to run reads (:func:`freed`),
    left out and counted in the manifest; they stay in ``runs``. ``max_change_mb``:
    refused where the files written and removed in ``dest`` (:func:`park_change`, against
    what ``dest`` holds now) add up to more (a session's submitted diffs are capped, and
    a park that drops a chain's teachers and adds a snapshot can pass the cap alone);
    the change is recorded in the manifest as ``change``. ``hold``: scenes (directories
    of ``runs/full``) parked as the last park left them, their runs and their jobs' done
    markers (:func:`scene_of`) alike, their progress since carried by a later park: one
    session's park cannot both drop a chain's teachers and add another's. The manifest
    records each under ``held`` with the park its copy comes from. Refused where a job
    of another scene that reads a held scene's work (by ``pipeline``'s dependencies) is
    done since that park: its outputs would be parked beside older inputs."""
    from cddm.training import snapshot  # torch: only when parking
    from cddm.training import state as run_state

    busy = [lock.parent for lock in sorted(runs.rglob(".lock")) if _held(lock)]
    if _held(runs / "queue" / "queue.lock"):
        busy.append(runs / "queue")
    if busy:
        names = ", ".join(str(b.relative_to(runs)) for b in busy)
        raise RuntimeError(f"still running: {names}; stop them first (--stop)")
    files = [
        f
        for f in _parked_files(runs)
        if f.parts[0] == "full" or (f.parts[0] == "queue" and f.suffix == ".done")
    ]
    previous = None
    if (dest / "MANIFEST.json").is_file():
        previous = json.loads((dest / "MANIFEST.json").read_text())
    scene_of = {j.name: j.scene for j in pipeline or []}
    held = _scenes_to_hold(runs, previous, hold, pipeline or [])
    held_files, held_entries = _parked_copies(previous, held, scene_of)
    files = [f for f in files if _scene_part(f, scene_of) not in held]
    unread = [f for f in files if f.parts[0] == "full" and _matches(f, leave_out)]
    files = [f for f in files if f not in set(unread)]
    snapshots, compacted, records = [], [], {}
    best_from: dict[Path, Path] = {}  # a run's best/ taken from where its state names it
    for owner, size in _state_owners(runs, files).items():
        meta = json.loads(run_json(runs / owner).read_text())
        if "learner" in meta:  # a pretraining run
            best = run_state.best_for(runs / owner, int(meta.get("best_epoch", -1)))
            if best is not None and best != runs / owner / run_state.BEST_DIR:
                # (a run paused between its save and the swap of the best it staged)
                best_from[owner] = best
                files = [f for f in files if not f.is_relative_to(owner / run_state.BEST_DIR)]
            record = _finished_record(meta)
            if record is not None:  # finished: its best/ and the record, not its state
                records[owner] = record
                files = [f for f in files if not _in_state(f, owner)]
                continue
        if size <= compact_mb * 1e6:
            continue
        if "learner" in meta:  # unfinished: all of it goes in its snapshot
            snapshots.append(owner)
            files = [f for f in files if not f.is_relative_to(owner)]
        else:  # a distillation round: its state compacted
            compacted.append(owner)
            files = [f for f in files if not _in_state(f, owner)]
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir(parents=True)
        for f in files:
            (tmp / "runs" / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(runs / f, tmp / "runs" / f)
        for owner, best in best_from.items():
            if owner not in snapshots:  # (a snapshot takes its best by the same rule)
                shutil.copytree(best, tmp / "runs" / owner / run_state.BEST_DIR)
        for owner, record in records.items():
            (tmp / "runs" / owner / "finished.json").write_text(json.dumps(record, indent=2))
        for owner in snapshots:
            snapshot.save_snapshot(runs / owner, tmp / "snapshots" / owner)
        for owner in compacted:
            snapshot.compact_round_state(runs / owner, tmp / "runs" / owner)
        for name in held_files:
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(dest / name, tmp / name)
            if _sha256(tmp / name) != previous["files"][name]["sha256"]:  # type: ignore[index]
                raise ValueError(f"{dest / name} differs from {dest / 'MANIFEST.json'}")
        parked = sorted(p for p in tmp.rglob("*") if p.is_file())
        total = sum(p.stat().st_size for p in parked)
        if total > max_mb * 1e6:
            sizes: dict[str, int] = {}
            for p in parked:
                unit = "/".join(p.relative_to(tmp).parts[:4])
                sizes[unit] = sizes.get(unit, 0) + p.stat().st_size
            big = ", ".join(f"{u} {b / 1e6:.0f} MB" for u, b in sorted(sizes.items()) if b > 1e6)
            raise ValueError(f"{total / 1e6:.0f} MB to park is above --max-mb {max_mb:g} ({big})")
        manifest: dict[str, Any] = {
            "parked": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "snapshots": sorted(
                [f"runs/{o.as_posix()}" for o in snapshots] + held_entries["snapshots"]
            ),
            "compacted": sorted(
                [f"runs/{o.as_posix()}" for o in compacted] + held_entries["compacted"]
            ),
            "left_out": {
                "patterns": sorted(set(leave_out)),
                "files": len(unread),
                "bytes": sum((runs / f).stat().st_size for f in unread),
            },
            "files": {
                p.relative_to(tmp).as_posix(): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
                for p in parked
            },
        }
        if held:
            manifest["held"] = held
        change = park_change(previous, manifest)
        moved = sum(change.values()) / 1e6
        if max_change_mb is not None and moved > max_change_mb:
            raise ValueError(
                f"the park would write {change['written'] / 1e6:.0f} MB (replacing "
                f"{change['replaced'] / 1e6:.0f} MB) and remove "
                f"{change['removed'] / 1e6:.0f} MB of parked/, {moved:.0f} MB in all, above "
                f"--max-change-mb {max_change_mb:g}: park before the job that frees or "
                "adds that much finishes, or raise the cap knowing the submission's limit"
            )
        manifest["change"] = change
        (tmp / "MANIFEST.json").write_text(json.dumps(manifest, indent=1) + "\n")
        shutil.rmtree(dest, ignore_errors=True)
        tmp.rename(dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def _scene_part(rel: Path, scene_of: dict[str, str]) -> str:
    """The scene of a parked path: ``full/<scene>/...`` (a ship job's registries,
    ``full/registry-<run>-*`` and ``full/registry-ship-<model>``, its run's), or the
    queue's done marker of a job of ``scene_of`` (job name -> its ``Job.scene``); ""
    for anything else."""
    if rel.parts[0] == "full" and len(rel.parts) > 2:
        top = rel.parts[1]
        for model, run in SHIPPED_RUNS.items():
            if top == f"registry-ship-{model}" or top.startswith(f"registry-{run}-"):
                return run
        return top
    if rel.parts[0] == "queue" and rel.suffix == ".done":
        return scene_of.get(rel.stem, "")
    return ""


def _scenes_to_hold(
    runs: Path,
    previous: dict[str, Any] | None,
    hold: tuple[str, ...] | list[str],
    pipeline: list[Job],
) -> dict[str, str]:
    """Each scene of ``hold`` with the time of the park its parked copy comes from (None:
    never parked, so a new checkout starts it over); refused by name where nothing was
    parked before, where the scene is not one of ``runs/full`` (nor of that park), or
    where a job of another scene that reads a held scene's jobs (by ``pipeline``, all of
    it) is done since that park or running (a live pid file in ``runs/queue``)."""
    if not hold:
        return {}
    if not pipeline:
        raise ValueError("--hold needs the pipeline, to keep each scene's done markers")
    if previous is None:
        raise ValueError(f"--hold {','.join(hold)}: nothing parked to keep")
    parked_scenes = {_scene_part(Path(*Path(n).parts[1:]), {}) for n in previous["files"]}
    out: dict[str, str] = {}
    for scene in hold:
        there = (runs / "full" / scene).is_dir() or scene in parked_scenes
        if "/" in scene or scene.startswith("registry-") or not there:
            raise ValueError(f"--hold {scene}: not a scene of runs/full")
        when = previous["parked"] if scene in parked_scenes else None
        out[scene] = previous.get("held", {}).get(scene, when)
    by_name = {j.name: j for j in pipeline}

    def reads_held(name: str, seen: frozenset[str] = frozenset()) -> bool:
        job = by_name.get(name)
        if job is None or name in seen:
            return False
        return any(
            by_name[a].scene in out or reads_held(a, seen | {name})
            for a in job.after
            if a in by_name
        )

    was_done = {n for n in previous["files"] if n.startswith("runs/queue/")}
    queue = runs / "queue"
    running = [p.stem for p in sorted(queue.glob("*.pid")) if _alive(p)]
    done = [p.stem for p in sorted(queue.glob("*.done"))]
    for name, how in [*((n, "is done since the park held") for n in done), *(
        (n, "is running") for n in running
    )]:  # fmt: skip
        if name not in by_name or by_name[name].scene in out:
            continue
        if how.startswith("is done") and f"runs/queue/{name}.done" in was_done:
            continue
        if reads_held(name):
            raise ValueError(
                f"--hold {','.join(hold)}: {name} {how} and reads the held scenes' work: "
                "park them as they are"
            )
    return out


def _parked_copies(
    previous: dict[str, Any] | None, held: dict[str, str], scene_of: dict[str, str]
) -> tuple[list[str], dict[str, list[str]]]:
    """The parked files of the held scenes (their runs, snapshots and done markers) and
    their snapshot and compacted entries."""
    if not held or previous is None:
        return [], {"snapshots": [], "compacted": []}

    def is_held(name: str) -> bool:  # runs/..., or snapshots/full/<scene>/...
        rel = Path(name)
        return _scene_part(Path(*rel.parts[1:]), scene_of) in held

    names = [n for n in previous["files"] if is_held(n)]
    snaps = [x for x in previous.get("snapshots", []) if is_held(x)]
    compacted = [x for x in previous.get("compacted", []) if is_held(x)]
    return names, {"snapshots": snaps, "compacted": compacted}


def _walk(root: Path, name: str) -> list[Path]:
    """Every file or directory called ``name`` below ``root``. A directory renamed or
    removed during the walk (a save swapping its state in) is passed over, not an error
    (``Path.rglob`` raises there)."""
    return [
        Path(where, name)
        for where, dirs, files in os.walk(root)  # listing errors are ignored
        if name in dirs or name in files
    ]


def _saves(owner: Path) -> dict[Path, tuple[int, int]]:
    """Every complete state file under a run (``state/state.json``, one per distillation
    round in progress) with its inode and mtime: a save swaps a new file in."""
    out = {}
    for p in _walk(owner, "state.json"):
        if p.parent.name == "state":
            with contextlib.suppress(FileNotFoundError):
                st = p.stat()
                out[p] = (st.st_ino, st.st_mtime_ns)
    return out


def _saving(owner: Path) -> bool:
    """Whether a save is under way in ``owner`` (its new state not yet swapped in)."""
    return bool(_walk(owner, "state.tmp") or _walk(owner, "state.old"))


def _lock_pid(lock: Path) -> int | None:
    """The pid that a run wrote into its held lock (``cddm.training.state.exclusive``)."""
    try:
        return int(lock.read_text().split()[0])
    except (FileNotFoundError, IndexError, ValueError):
        return None


def _stopped(pid: int, timeout: float = 5.0) -> bool:
    """Wait until every thread of ``pid`` has stopped (SIGSTOP is delivered
    asynchronously); False if that took longer than ``timeout``. A process that is gone
    counts as stopped."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            states = [
                (t / "stat").read_text().rsplit(")", 1)[1].split()[0]
                for t in Path(f"/proc/{pid}/task").iterdir()
            ]
        except (FileNotFoundError, ProcessLookupError, IndexError):
            return True
        if all(st in ("T", "t") for st in states):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)


_HELD_SIGNALS = {signal.SIGTERM, signal.SIGINT, signal.SIGHUP}


@contextlib.contextmanager
def _paused(pid: int, grace: float = 120.0) -> Iterator[bool]:
    """``pid`` stopped (SIGSTOP) for the body and continued (SIGCONT) after it, whatever
    happens: the signals that would end this process wait until the run goes on again,
    and a detached watchdog continues it after ``grace`` seconds should this process be
    killed outright. Yields whether every thread of the run had stopped."""
    watchdog = subprocess.Popen(
        ["sh", "-c", f"sleep {grace:g}; kill -CONT {pid}"],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_SIGNALS)
    try:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGSTOP)
        yield _stopped(pid)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        watchdog.kill()
        watchdog.wait()


def _copy_tree(src: Path, dest: Path, leave: frozenset[Path] = frozenset()) -> None:
    """``src`` into ``dest`` without what :func:`park` leaves out anyway (locks, saves in
    progress) and without the directories in ``leave``."""
    skip = shutil.ignore_patterns(*_SKIP_FILES, *_SKIP_DIRS, "*.tmp")

    def ignore(where: str, names: list[str]) -> set[str]:
        return set(skip(where, names)) | {n for n in names if Path(where, n) in leave}

    shutil.copytree(src, dest, ignore=ignore, dirs_exist_ok=True)


def stage_live(
    runs: Path,
    stage: Path,
    wait: float = 900.0,
    settle: float = 1.0,
    poll: float = 0.1,
    overtime: float = 60.0,
    skip_scenes: tuple[str, ...] = (),
) -> dict[str, str]:
    """Copy ``runs`` (``full/`` and the queue's done markers) into ``stage`` while the
    runs go on training, for :func:`park` to park from (``--park --live``: the last
    minutes of a session keep computing, and a machine that is kept goes on with no
    restart). A run under ``full/`` that trains (its lock is held) is copied just after
    its next state save: ``settle`` seconds after the new state is swapped in (the log
    is flushed by then; distillation flushes right after its save), the training
    process is stopped (SIGSTOP; every thread, checked) while its files are copied, then
    continued. A run that saves nothing within ``wait`` seconds is copied when no save
    is under way, its log then perhaps ahead of its state (as after a crash), and a
    checkpoint it was writing at that instant perhaps half written (the runs here save
    every few minutes, well within ``wait``); past ``wait + overtime`` it is copied
    whatever it is doing. ``skip_scenes``: directories of ``full/`` left as empty
    directories in ``stage`` (held by :func:`park`: their parked copies stay), their
    runs neither waited for nor stopped. Returns each run that trained with how it was
    copied."""
    full = runs / "full"
    skipped = frozenset(full / s for s in skip_scenes)
    busy = {
        lock.parent: lock
        for lock in sorted(_walk(full, ".lock"))
        if _held(lock) and not any(lock.is_relative_to(d) for d in skipped)
    }
    if full.is_dir():
        _copy_tree(full, stage / "full", frozenset(busy) | skipped)
    for d in skipped:
        if d.is_dir():
            (stage / d.relative_to(runs)).mkdir(parents=True, exist_ok=True)
    (stage / "queue").mkdir(parents=True, exist_ok=True)
    for marker in sorted((runs / "queue").glob("*.done")):
        shutil.copy2(marker, stage / "queue" / marker.name)
    seen = {owner: _saves(owner) for owner in busy}
    saved_at: dict[Path, float] = {}
    how: dict[str, str] = {}
    deadline = time.monotonic() + wait
    while busy:
        for owner, lock in list(busy.items()):
            name, dest = owner.relative_to(runs).as_posix(), stage / owner.relative_to(runs)
            if not _held(lock):  # it ended: nothing to stop
                _copy_tree(owner, dest)
                how[name] = "ended before its copy"
                del busy[owner]
                continue
            now = time.monotonic()
            if owner not in saved_at and _saves(owner) != seen[owner] and not _saving(owner):
                saved_at[owner] = now
            if owner in saved_at:
                if now - saved_at[owner] < settle:
                    continue
                what = "copied after its state save"
            elif now >= deadline:
                what = "copied without a new save"
            else:
                continue
            forced = now >= deadline + overtime
            pid = _lock_pid(lock)
            if pid is None or pid == os.getpid():  # no pid to stop, or this process's own
                if pid is None and not forced:
                    continue
                _copy_tree(owner, dest)
                how[name] = f"{what}, not stopped ({'no pid' if pid is None else 'this process'})"
                del busy[owner]
                continue
            # every directory the process holds, copied in the same pause: a sweep over
            # targets locks one per target and saves its state under the first only
            group = [owner, *(o for o, lk in busy.items() if o != owner and _lock_pid(lk) == pid)]
            if any(_saving(o) for o in group) and not forced:  # caught in a save: wait
                continue
            with _paused(pid) as stopped:
                if (not stopped or any(_saving(o) for o in group)) and not forced:
                    continue
                for o in group:
                    _copy_tree(o, stage / o.relative_to(runs))
            for o in group:
                done = what if o == owner else f"{what} (with {name})"
                how[o.relative_to(runs).as_posix()] = (
                    done if stopped else f"{done}, not seen to stop"
                )
                del busy[o]
        if busy:
            time.sleep(poll)
    return how


def run_json(owner: Path) -> Path:
    """The metadata of the state that ``owner`` would resume from."""
    for name in _STATE_DIRS:
        if (owner / name / "state.json").is_file():
            return owner / name / "state.json"
    raise FileNotFoundError(f"{owner}: no complete training state")


def _in_state(f: Path, owner: Path) -> bool:
    return f.is_relative_to(owner) and f.relative_to(owner).parts[0] in _STATE_DIRS


def _unit(rel: Path) -> Path:
    """The directory restored as a whole: a run (``runs/full/<scene>/<run>``) or the queue."""
    return Path(*rel.parts[:4]) if rel.parts[1] == "full" else Path(*rel.parts[:2])


APPLIED = "unparked.sha256"  # in runs/queue/: the manifest this checkout restored


def unpark(src: Path, root: Path) -> list[Path]:
    """Restore into ``root`` what :func:`park` wrote to ``src``, once per parked version
    (a run deleted on purpose afterwards stays deleted), run by run: each run is built
    beside its place and renamed in, and a run that ``root/runs`` already has (this
    machine went on after the park) is left as it is. The queue's done markers come back
    only into a checkout with no runs at all, where they vouch for what was restored.
    Every file is checked against the manifest first. Returns the runs restored."""
    manifest_path = src / "MANIFEST.json"
    if not manifest_path.is_file():
        return []
    applied = root / "runs" / "queue" / APPLIED
    digest = _sha256(manifest_path)
    if applied.is_file() and applied.read_text().strip() == digest:
        return []
    manifest: dict[str, Any] = json.loads(manifest_path.read_text())
    files: dict[str, dict[str, Any]] = manifest["files"]
    for name, want in files.items():
        got = src / name
        if not got.is_file() or _sha256(got) != want["sha256"]:
            raise ValueError(f"{got} is missing or differs from {manifest_path}")
    fresh = not (root / "runs" / "full").exists()
    restored: list[Path] = []
    for owner in manifest.get("snapshots", []):
        if not (root / owner).exists():
            from cddm.training import snapshot  # torch: only when there is one

            tmp = (root / owner).with_name(Path(owner).name + ".unpark.tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            snapshot.restore_snapshot(src / "snapshots" / Path(owner).relative_to("runs"), tmp)
            tmp.rename(root / owner)
            restored.append(Path(owner))
    units: dict[Path, list[str]] = {}
    for name in files:
        rel = Path(name)
        if rel.parts[0] != "runs" or (rel.parts[1] == "queue" and not fresh):
            continue
        units.setdefault(rel if rel.parts[1] == "queue" else _unit(rel), []).append(name)
    for unit, names in sorted(units.items()):
        if (root / unit).exists():
            continue
        tmp = (root / unit).with_name(unit.name + ".unpark.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        for name in names:
            target = tmp / Path(name).relative_to(unit)  # a unit that is one file: tmp
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / name, target)
        tmp.rename(root / unit)
        restored.append(unit)
    applied.parent.mkdir(parents=True, exist_ok=True)
    applied.write_text(digest + "\n")
    return sorted(restored)


def _group_alive(pgid: int) -> bool:
    """Whether any process of the group ``pgid`` is left."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stop(grace: float = 30.0) -> list[str]:
    """Stop the queue and every running job (SIGTERM to its process group, SIGKILL after
    ``grace`` seconds), as at the end of a session: each job loses only the work since
    its last save (an epoch, or 100 distillation iterations) and goes on from there when
    a queue starts again; the exit statuses of the stop are not recorded as failures (a
    job that had ended before the stop keeps its own). Returns the jobs stopped."""
    lock, queue_pid = QUEUE / "queue.lock", QUEUE / "queue.pid"
    if _held(lock):  # first, so that it starts nothing in the meantime
        try:
            pid = int(queue_pid.read_text().strip())
        except (FileNotFoundError, ValueError):
            raise RuntimeError(f"a queue holds {lock} but left no pid in {queue_pid}") from None
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + grace
        while _held(lock) and time.monotonic() < deadline:
            time.sleep(0.2)
        if _held(lock):
            raise RuntimeError(f"the queue (pid {pid}) did not stop")
    ended_before = {p.stem for p in QUEUE.glob("*.rc")}
    pids = {
        f.stem: int(f.read_text().strip())
        for f in sorted(QUEUE.glob("*.pid"))
        if f.stem != "queue" and f.stem not in ended_before and _alive(f)
    }
    for pid in pids.values():  # a job's wrapper leads its process group (its own session)
        for sig in (signal.SIGTERM, signal.SIGCONT):  # SIGCONT: a paused job gets it too
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, sig)
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and any(map(_group_alive, pids.values())):
        time.sleep(0.5)
    for name, pid in pids.items():
        if _group_alive(pid):  # the whole group: the training process outlives its wrapper
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
        for suffix in (".rc", ".rc.tmp", ".pid"):  # stopped, not finished
            (QUEUE / f"{name}{suffix}").unlink(missing_ok=True)
    return sorted(pids)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--slots", type=int, default=2, help="jobs at once (default 2)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per job (default 1)")
    ap.add_argument("--scenes", default=",".join(SCENES), help="leave-one-out scenes")
    ap.add_argument("--retry", action="store_true", help="run failed jobs again")
    ap.add_argument("--list", action="store_true", help="print the jobs and their state")
    ap.add_argument(
        "--collect", action="store_true", help="copy changed pretraining logs into results/"
    )
    ap.add_argument(
        "--park",
        action="store_true",
        help="copy what a new checkout needs to go on into parked/ (then commit it)",
    )
    ap.add_argument(
        "--live",
        action="store_true",
        help="with --park: park while the runs go on, each copied just after its next save",
    )
    ap.add_argument(
        "--wait",
        type=float,
        default=900.0,
        help="with --live: seconds to wait for a run's save (default 900)",
    )
    ap.add_argument(
        "--max-mb", type=float, default=250.0, help="--park refuses above this (default 250)"
    )
    ap.add_argument(
        "--max-change-mb",
        type=float,
        default=120.0,
        help="--park refuses where it would write, replace and remove more of parked/ than "
        "this (default 120; a session's submitted diffs are capped, removals count too and "
        "a changed file twice; it "
        "measures this park against the parked/ on disk, so parks within one session add up)",
    )
    ap.add_argument(
        "--hold",
        default="",
        help="with --park: scenes of runs/full (comma-separated) whose parked copy is kept "
        "as it is, runs and done markers, their progress left to a later park (to keep "
        "one session's change under the cap)",
    )
    ap.add_argument(
        "--defer",
        default="",
        help="jobs (comma-separated names or glob patterns, e.g. 'sweep-*') this queue does "
        "not start: they wait for a later queue (near a session's end, a chain that would "
        "not finish before the park)",
    )
    ap.add_argument(
        "--first",
        default="",
        help="jobs (comma-separated names or glob patterns) that take a free slot before "
        "any other ready job (a chain that can still finish before the session's park)",
    )
    ap.add_argument("--poll", type=float, default=10.0, help=argparse.SUPPRESS)
    ap.add_argument(
        "--stop", action="store_true", help="stop the queue and its jobs (end of a session)"
    )
    args = ap.parse_args(argv)
    if args.live and not args.park:
        ap.error("--live goes with --park")
    if args.hold and not args.park:
        ap.error("--hold goes with --park")
    hold = [h for h in args.hold.split(",") if h]
    if args.stop:
        print(f"stopped {', '.join(stop()) or 'nothing'}")
        return 0
    all_jobs = jobs(tuple(s for s in args.scenes.split(",") if s))
    for flag, value in (("--defer", args.defer), ("--first", args.first)):
        unknown = [
            d
            for d in value.split(",")
            if d and not any(fnmatch.fnmatchcase(j.name, d) for j in all_jobs)
        ]
        if unknown:  # a typo would defer (or put first) nothing and let the chain start
            ap.error(f"{flag}: no job matches {', '.join(unknown)} (--list shows the jobs)")
    # files under runs/full that no job still to run reads (their jobs are done)
    scenes = tuple(s for s in args.scenes.split(",") if s)
    unread = park_leave_out(scenes, QUEUE) if args.park else []
    park_pipeline = jobs(SCENES, nuscenes=True)  # every job's scene and dependencies
    park_args: dict[str, Any] = {
        "leave_out": unread,
        "max_change_mb": args.max_change_mb,
        "hold": hold,
        "pipeline": park_pipeline,
    }
    if args.park and args.live:
        # SIGTERM ends this through its finally blocks: no run is left paused
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
        # a refused hold is refused before the wait for the runs' saves, and a held
        # scene's runs are neither waited for nor copied (its parked copy stays)
        previous = None
        if (PARKED / "MANIFEST.json").is_file():
            previous = json.loads((PARKED / "MANIFEST.json").read_text())
        _scenes_to_hold(ROOT / "runs", previous, hold, park_pipeline)
        with tempfile.TemporaryDirectory(prefix="cddm-park-") as tmp:
            stage = Path(tmp) / "runs"
            staged = stage_live(ROOT / "runs", stage, args.wait, skip_scenes=tuple(hold))
            for name, how in staged.items():
                print(f"{name}: {how}", flush=True)
            manifest = park(stage, PARKED, args.max_mb, **park_args)
    elif args.park:
        manifest = park(ROOT / "runs", PARKED, args.max_mb, **park_args)
    if args.park:
        total = sum(f["bytes"] for f in manifest["files"].values())
        print(f"parked {len(manifest['files'])} files, {total / 1e6:.1f} MB, in parked/")
        change = manifest["change"]
        print(
            f"changed in parked/: {change['written'] / 1e6:.1f} MB written (replacing "
            f"{change.get('replaced', 0) / 1e6:.1f} MB), {change['removed'] / 1e6:.1f} MB removed"
        )
        for owner, when in manifest.get("held", {}).items():
            print(f"held runs/full/{owner} (its runs and done markers) as parked at {when}")
        if manifest["left_out"]["files"]:
            out = manifest["left_out"]
            mb = out["bytes"] / 1e6
            print(f"left out {out['files']} files ({mb:.1f} MB) that no job still to run reads")
        return 0
    if args.collect:
        for path in collect(RUNS, RESULTS):
            print(f"copied {path.relative_to(ROOT)}")
        return 0
    QUEUE.mkdir(parents=True, exist_ok=True)
    if args.list:
        for j in all_jobs:
            after = f" after {', '.join(j.after)}" if j.after else ""
            print(f"{state(j):8s} {j.name}{after}")
        for line in progress(ROOT / "runs"):
            print(f"  {line}")
        return 0
    if "CDDM_DATA_ROOT" not in os.environ:
        print("set CDDM_DATA_ROOT to the ETH-UCY root", file=sys.stderr)
        return 2
    lock = (QUEUE / "queue.lock").open("w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print("another queue runs on this machine (runs/queue/queue.lock)", file=sys.stderr)
        return 2
    # SIGTERM (--stop) ends the queue through its finally: no stale pid is left behind
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    (QUEUE / "queue.pid").write_text(f"{os.getpid()}\n")
    try:
        for unit in unpark(PARKED, ROOT):  # a new checkout: go on from the parked runs
            print(f"restored {unit} from parked/", flush=True)
        if args.retry:
            for j in all_jobs:
                (QUEUE / f"{j.name}.failed").unlink(missing_ok=True)
        defer = tuple(d for d in args.defer.split(",") if d)
        first = tuple(d for d in args.first.split(",") if d)
        return run(all_jobs, args.slots, args.threads, args.poll, defer, first)
    finally:
        (QUEUE / "queue.pid").unlink(missing_ok=True)


if __name__ == "__main__":
    sys.exit(main())
