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
"""

from __future__ import annotations

import argparse
import fcntl
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
QUEUE = ROOT / "runs" / "queue"
RUNS, RESULTS = ROOT / "runs" / "full", ROOT / "results" / "full"
SCENES = ("eth", "hotel", "univ", "zara1", "zara2")


@dataclass(frozen=True)
class Job:
    name: str
    command: list[str]
    env: dict[str, str]
    after: tuple[str, ...] = ()


def jobs(scenes: tuple[str, ...] = SCENES, nuscenes: bool | None = None) -> list[Job]:
    """The pipeline in priority order: ETH's whole chain first, then scene by scene;
    ``nuscenes``: the vehicles' chain too (None: where CDDM_NUSCENES_ROOT is set)."""
    out: list[Job] = []
    for scene in (*scenes, "all"):
        out.append(Job(f"pretrain-{scene}", ["scripts/run_full_cpu.sh"], {"SCENE": scene}))
        pd = [
            ".venv/bin/cddm", "distill", "--scene", scene, "--preset", "full", "--no-progress",
            "--teacher", f"runs/full/{scene}/student/best", "--method", "pd", "--lam", "0",
            "--target", "exact", "--out", f"runs/full/{scene}/pd-exact",
        ]  # fmt: skip
        if scene != "all":  # `all` is the serving model: no benchmark baselines, no sweep
            out.append(Job(f"pd-{scene}", pd, {}, (f"pretrain-{scene}",)))
            out.append(
                Job(
                    f"sweep-{scene}",
                    ["scripts/run_val_sweep.sh"],
                    {"SCENES": scene},
                    (f"pretrain-{scene}",),
                )
            )
    # nuScenes vehicles (issue 14; where CDDM_NUSCENES_ROOT is set): its own val sweep,
    # so its chain needs nothing of the pedestrians' and can finish a benchmark sooner
    if nuscenes or (nuscenes is None and os.environ.get("CDDM_NUSCENES_ROOT")):
        ns = ["scripts/run_nuscenes_full.sh"]
        out.append(Job("pretrain-nuscenes", ns, {"STAGE": "pretrain"}))
        out.append(Job("pd-nuscenes", ns, {"STAGE": "pd"}, ("pretrain-nuscenes",)))
        out.append(Job("sweep-nuscenes", ns, {"STAGE": "sweep"}, ("pretrain-nuscenes",)))
        out.append(Job("test-nuscenes", ns, {"STAGE": "test"}, ("pd-nuscenes", "sweep-nuscenes")))
        # the served vehicle model, on train + val with the configuration test used
        out.append(Job("ship-vehicle", ns, {"STAGE": "ship"}, ("test-nuscenes",)))
    # The running teachers first (`all` is the shipped model), then the vehicles' chain
    # (a whole benchmark, about a tenth of the pedestrians' work), then ETH's chain and
    # the other leave-one-out scenes. The five-scene CPD choice needs every scene's
    # sweep, so the order among them does not move the pedestrians' end.
    order = {"pretrain-eth": 0, "pretrain-all": 1}
    order.update({f"{k}-nuscenes": 2 for k in ("pretrain", "pd", "sweep", "test")})
    order["ship-vehicle"] = 2
    order.update({"pd-eth": 3, "sweep-eth": 3})
    out.sort(key=lambda j: order.get(j.name, 4))
    # test once, with the configuration chosen on val over all five scenes
    if tuple(scenes) == SCENES:
        after = tuple(f"{k}-{s}" for s in scenes for k in ("sweep", "pd"))
        out.append(Job("test", ["scripts/run_full_test.sh"], {}, after))
        # and the shipped pedestrian model rebuilt from `all` with that configuration
        sweeps = tuple(f"sweep-{s}" for s in scenes)
        ship = ["scripts/ship_full_registry.sh"]
        out.append(Job("ship-all", ship, {}, ("pretrain-all", *sweeps)))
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


def run(all_jobs: list[Job], slots: int, threads: int, poll: float) -> int:
    """Run every job to the end (or to a failure that blocks the rest); 0 if all are done."""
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
            if states[job.name] == "waiting" and all(states[d] == "done" for d in job.after):
                children[job.name] = start(job, threads)
                states[job.name] = "running"
                busy += 1
                print(f"{time.strftime('%H:%M:%S', time.gmtime())} start {job.name}", flush=True)
        if busy == 0:
            blocked = [n for n, s in states.items() if s != "done"]
            print(f"queue idle; not done: {blocked or 'none'}", flush=True)
            return 1 if blocked else 0
        time.sleep(poll)


def collect(runs: Path, results: Path) -> list[Path]:
    """Copy every pretraining log (``runs/<scene>/<role>/log.jsonl``) that changed to
    ``results/<scene>/<role>_log.jsonl``, where the report's progress table reads it (a
    finished stage copies its own; this is for the ones still running). Returns the
    copies made."""
    copied = []
    for log in sorted(runs.glob("*/*/log.jsonl")):
        role = log.parent.name
        if role not in ("teacher", "student"):
            continue
        dest = results / log.parent.parent.name / f"{role}_log.jsonl"
        text = log.read_bytes()
        if dest.is_file() and dest.read_bytes() == text:
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(text)
        copied.append(dest)
    return copied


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
    ap.add_argument("--poll", type=float, default=10.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.collect:
        for path in collect(RUNS, RESULTS):
            print(f"copied {path.relative_to(ROOT)}")
        return 0
    all_jobs = jobs(tuple(s for s in args.scenes.split(",") if s))
    QUEUE.mkdir(parents=True, exist_ok=True)
    if args.list:
        for j in all_jobs:
            after = f" after {', '.join(j.after)}" if j.after else ""
            print(f"{state(j):8s} {j.name}{after}")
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
    if args.retry:
        for j in all_jobs:
            (QUEUE / f"{j.name}.failed").unlink(missing_ok=True)
    return run(all_jobs, args.slots, args.threads, args.poll)


if __name__ == "__main__":
    sys.exit(main())
