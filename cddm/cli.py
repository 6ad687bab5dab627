"""Command line: ``cddm train | pretrain | evaluate | cost | distill | registry`` (+ ``serve``)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from dataclasses import replace
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from cddm.data.ethucy import ALL_SCENES, SCENES, DataError, resolve_data_root
from cddm.eval import machine
from cddm.eval.evaluate import EVAL_SAMPLERS, PRECISIONS
from cddm.store.card import Role
from cddm.training.config import get_preset

if TYPE_CHECKING:
    from cddm.training.data import TrainingData

COMMAND_PLUGINS = "cddm.commands"
PROGRESS_SUFFIX = ".partial"  # `cddm evaluate --out X` saves its progress in X.partial/
"""Entry-point group of subcommands other packages add (``service`` adds ``serve``), so
that this library never imports the service built on it."""


NUSCENES_SCENES = ("train", "trainval")  # cddm.training.data's (kept light here)


def _common_data(p: argparse.ArgumentParser, *, dataset: bool = True) -> None:
    if dataset:
        p.add_argument(
            "--dataset",
            default="eth_ucy",
            choices=("eth_ucy", "nuscenes"),
            help="eth_ucy (pedestrians, default) or nuscenes (vehicles)",
        )
    p.add_argument(
        "--data-root",
        default=None,
        help="the dataset's root (ETH-UCY: $CDDM_DATA_ROOT, else ./data/eth_ucy; "
        "nuScenes: $CDDM_NUSCENES_ROOT)",
    )
    p.add_argument(
        "--scene",
        default=None,
        choices=(*SCENES, ALL_SCENES, *NUSCENES_SCENES),
        help="ETH-UCY: a leave-one-out scene, or 'all' (train/val of every scene; serving); "
        "nuScenes: train (the benchmark, default) or trainval (serving)",
    )


def _data_root(dataset: str, cli_value: str | None) -> Path:
    if dataset == "nuscenes":
        from cddm.data import nuscenes

        return nuscenes.resolve_data_root(cli_value)
    return resolve_data_root(cli_value)


def _scene(dataset: str, scene: str | None) -> str:
    """``--scene`` checked against the dataset (nuScenes' defaults to train)."""
    if dataset == "nuscenes":
        scene = scene or "train"
        if scene not in NUSCENES_SCENES:
            raise ValueError(f"--scene for nuscenes is one of {NUSCENES_SCENES}, got {scene!r}")
        return scene
    if scene is None or scene not in (*SCENES, ALL_SCENES):
        raise ValueError(
            f"--scene for eth_ucy is one of {(*SCENES, ALL_SCENES)}"
            + (f", got {scene!r}" if scene else " (required)")
        )
    return scene


def _load_data(args: argparse.Namespace) -> TrainingData:
    from cddm.training.data import load_training_data

    args.scene = _scene(args.dataset, args.scene)
    return load_training_data(_data_root(args.dataset, args.data_root), args.scene, args.dataset)


def _train_one(args: argparse.Namespace, role: Role, out: Path, encoder_from: Path | None) -> Any:
    from cddm.training.pretrain import pretrain

    cfg = get_preset(args.preset).for_role(role)
    cfg = cfg.override(
        epochs=args.epochs,
        hidden=getattr(args, "hidden", None),  # `cddm train` only
        seed=args.seed,
        val_windows=args.val_windows,
        val_every=args.val_every,
        precision=args.precision,
    )
    data = _load_data(args)
    info = pretrain(
        cfg,
        role=role,
        train_set=data.train,
        val_set=data.val,
        out=out,
        data=data.info,
        model_data=data.model_data,
        preset=args.preset,
        encoder_from=encoder_from,
        progress=not args.no_progress,
        device=args.device,
    )
    summary = {
        "role": role,
        "scene": args.scene,
        "preset": args.preset,
        "best": str(info.best_dir),
        "best_epoch": info.best_epoch,
        "best_val": info.best_val,
        "seconds": round(info.seconds, 1),
        "seconds_per_epoch": round(info.seconds_per_epoch, 1),
        "epochs": info.epochs,
        "epochs_run": info.epochs_run,
        "stopped_early": info.stopped_early,
        # what the wall time was measured under: torch threads, and the machine's
        # 1-minute load average at the end (above the thread count: it was shared)
        "threads": torch.get_num_threads(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "machine": machine.describe(),
    }
    prior = out / "summary.json"
    if info.epochs_trained == 0 and prior.is_file():
        # this call trained nothing (found finished): the machine record stays that of
        # the call that trained the last epochs, not this one's
        had = json.loads(prior.read_text())
        summary.update({k: had[k] for k in ("threads", "load_avg_1m") if k in had})
        if "machine" in had:
            summary["machine"] = had["machine"]
        else:  # trained before summaries named their machine: not this one
            del summary["machine"]
    tmp = out / "summary.json.tmp"  # whole or not at all: a later call reads it back
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(out / "summary.json")
    print(json.dumps(summary))
    return info


def cmd_train(args: argparse.Namespace) -> int:
    enc = Path(args.encoder_from) if args.encoder_from else None
    role: Role = "teacher" if args.role == "teacher" else "student"
    _train_one(args, role, Path(args.out), enc)
    return 0


def cmd_pretrain(args: argparse.Namespace) -> int:
    out = Path(args.out)
    teacher = _train_one(args, "teacher", out / "teacher", None)
    _train_one(args, "student", out / "student", teacher.best_dir)
    return 0


def _positive_int(s: str) -> int:
    try:
        value = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {s!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {s!r}")
    return value


def _target_list(s: str) -> list[str]:
    from cddm.diffusion.target import TARGETS

    values = [x.strip() for x in s.split(",") if x.strip()]
    bad = [x for x in values if x not in TARGETS]
    if bad or not values or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(
            f"expected distinct targets among {', '.join(TARGETS)}, got {s!r}"
        )
    return values


def _int_list(s: str, minimum: int = 1) -> list[int]:
    try:
        values = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None
    if not values or min(values) < minimum:
        raise argparse.ArgumentTypeError(f"expected integers >= {minimum}, got {s!r}")
    return values


def _seed_list(s: str) -> list[int]:
    return _int_list(s, minimum=0)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from cddm.eval.evaluate import evaluate_checkpoint
    from cddm.eval.manifest import (
        append_entries,
        entries_for_result,
        entry_method,
        manifest_relative,
    )
    from cddm.eval.paired import windows_path
    from cddm.store.checkpoint import read_card
    from cddm.store.durable import write_text_atomic

    if (args.manifest is None) != (args.run is None):
        raise ValueError("--manifest and --run go together (the entry needs the run's name)")
    if args.manifest is not None and args.out is None:
        raise ValueError("--manifest needs --out (the manifest points at the result file)")
    ckpt = Path(args.checkpoint)
    card = read_card(ckpt)  # K for --steps card, method and role for the manifest
    steps = [card.steps] if args.steps == "card" else args.steps
    manifest = None if args.manifest is None else Path(args.manifest)
    # checked before the evaluation, which can take hours
    file = None if manifest is None else manifest_relative(manifest, Path(args.out))
    torch.set_num_threads(args.threads) if args.threads else None
    dataset = str((card.data or {}).get("dataset", "eth_ucy"))  # what the model was made for
    # a long evaluation into --out saves its progress beside it, and a rerun continues
    progress = None if args.out is None else Path(args.out + PROGRESS_SUFFIX)
    # nuScenes has one benchmark: the official samples of --split
    scene = "nuscenes" if dataset == "nuscenes" else _scene(dataset, args.scene)
    res = evaluate_checkpoint(
        ckpt,
        data_root=_data_root(dataset, args.data_root),
        scene=scene,
        split=args.split,
        steps=steps,
        seeds=args.seeds,
        num_samples=args.num_samples,
        max_windows=args.max_windows,
        precision=args.precision,
        device=args.device,
        sampler=args.sampler,
        progress_dir=progress,
        windows_out=None if args.out is None else windows_path(Path(args.out)),
    )
    text = json.dumps(res, indent=2) + "\n"
    # In this order, so that a kill at any point leaves a state a rerun completes: the
    # manifest entries first (a rerun's equal entries are not written again), then the
    # result whole or not at all (scripts take an existing --out as done), and only then
    # the progress that the result supersedes.
    if manifest is not None and file is not None:
        method = entry_method(card.method, card.ablation)
        entries = entries_for_result(res, run=args.run, method=method, role=card.role, file=file)
        append_entries(manifest, entries)
    if args.out:
        write_text_atomic(Path(args.out), text)
    if progress is not None:
        shutil.rmtree(progress, ignore_errors=True)  # the result is written
    print(text)
    return 0


def cmd_cost(args: argparse.Namespace) -> int:
    from cddm.model.cost import cost_report

    print(json.dumps(cost_report(hiddens=args.hidden), indent=2))
    return 0


def cmd_distill(args: argparse.Namespace) -> int:
    from cddm.store import checkpoint
    from cddm.store.registry import Registry
    from cddm.training.distill import PRESETS, Provenance, apply_ablation, distill

    if args.preset not in PRESETS:
        raise ValueError(f"unknown distill preset {args.preset!r}; choose one of {sorted(PRESETS)}")
    teacher, t_card = checkpoint.load_checkpoint(Path(args.teacher))
    student, s_card = None, None
    if args.student:
        student, s_card = checkpoint.load_checkpoint(Path(args.student))
    if args.targets and (not args.lams or args.target):
        raise ValueError("--targets is a sweep over targets: give it with --lams, not --target")
    if args.targets and "{target}" not in args.out:
        raise ValueError(
            "--targets writes each target's students to a directory of its own: give --out "
            "with {target} in it (for example runs/eth/sweep-{target})"
        )
    cfg = PRESETS[args.preset]
    overrides = {
        "method": args.method,
        "target": args.target,
        "lam": args.lam,
        "iterations": args.iterations,
        "final_steps": args.final_steps,
        "seed": args.seed,
        "round_patience": args.round_patience,
        "round_min_delta": args.round_min_delta,
        "teacher_precision": args.teacher_precision,
        "precision": args.precision,
    }
    cfg = replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    cfg = apply_ablation(cfg, args.ablation, t_card.steps)
    if cfg.method == "pd" and args.student:
        raise ValueError(
            "--method pd distils the --teacher model into itself; --student is "
            "not used (pass the small model as --teacher)"
        )
    if cfg.method == "pd" and args.teacher_precision not in (None, "fp32"):
        raise ValueError(
            "--teacher-precision sets CPD's large model; --method pd has none (its "
            "teacher is the small model itself, fp32)"
        )
    made_for = str((t_card.data or {}).get("dataset", "eth_ucy"))
    if made_for != args.dataset:
        raise ValueError(
            f"the teacher was trained on {made_for}, not {args.dataset}: pass --dataset {made_for}"
        )
    data = _load_data(args)
    provenance = Provenance(
        data=data.info,
        preset=args.preset,
        ablation=args.ablation,
        student_parent=s_card.weights_sha256 if s_card else None,
        teacher_source=t_card.weights_sha256,
    )
    if args.lams:
        return _distill_lambdas(args, cfg, t_card, student, data, provenance)
    if args.registry and not args.model_name:
        raise ValueError("--registry needs --model-name (the registry model to publish under)")
    registry = Registry(args.registry) if args.registry else None
    reports = distill(
        cfg,
        teacher=teacher,
        teacher_card=t_card,
        student=student,
        train_set=data.train,
        val_set=data.val,
        out=Path(args.out),
        provenance=provenance,
        registry=registry,
        model_name=args.model_name,
        progress=not args.no_progress,
        device=args.device,
        teachers_from=Path(args.teachers_from) if args.teachers_from else None,
        keep_stop_rule=_keeps_stop_rule(args),
    )
    ran = _ran_with(Path(args.out))  # a resumed run's kept stop rule, not this command's
    summary = {"config": ran, "rounds": reports, "teachers_from": args.teachers_from}
    (Path(args.out) / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        json.dumps(
            {"rounds": [{"steps": r["steps"], "student_val": r["student_val"]} for r in reports]}
        )
    )
    return 0


def _ran_with(out: Path) -> dict[str, Any]:
    """The distillation configuration a run directory's record holds (what it ran with)."""
    return dict(json.loads((out / "config.json").read_text())["distill_config"])


def _keeps_stop_rule(args: argparse.Namespace) -> bool:
    """A resumed run keeps its recorded stop rule unless this command sets one."""
    return args.round_patience is None and args.round_min_delta is None


def _distill_lambdas(
    args: argparse.Namespace, cfg: Any, t_card: Any, student: Any, data: Any, provenance: Any
) -> int:
    """``cddm distill --lams``: one student per lambda on one teacher chain (a val sweep);
    with ``--targets``, one per target and lambda on the same teacher passes."""
    from cddm.training.sweep import distill_lambdas

    if not args.teachers_from or student is None or args.registry:
        raise ValueError(
            "--lams trains one student per lambda on the accelerated teachers of an earlier "
            "CPD run: give --teachers-from and --student (and no --registry)"
        )
    targets = args.targets or [cfg.target]
    outs = {t: Path(args.out.replace("{target}", t) if args.targets else args.out) for t in targets}
    reports = distill_lambdas(
        cfg,
        lams=args.lams,
        teacher_card=t_card,
        student=student,
        teachers_from=Path(args.teachers_from),
        train_set=data.train,
        val_set=data.val,
        **({"outs": outs} if args.targets else {"out": outs[targets[0]]}),
        provenance=provenance,
        device=args.device,
        keep_stop_rule=_keeps_stop_rule(args),
    )
    by_unit = reports if args.targets else {(targets[0], lam): r for lam, r in reports.items()}
    brief: dict[str, dict[str, list[float]]] = {}
    for (target, lam), reps in by_unit.items():
        ran = _ran_with(outs[target])
        summary = {"config": {**ran, "lam": lam}, "rounds": reps}
        path = outs[target] / f"lam{lam:g}" / "summary.json"
        path.write_text(json.dumps(summary, indent=2) + "\n")
        brief.setdefault(target, {})[f"{lam:g}"] = [r["student_val"]["min_fde"] for r in reps]
    print(json.dumps({"val_min_fde_by_round": brief if args.targets else brief[targets[0]]}))
    return 0


def _publish_checkpoints(reg: Any, model: str, checkpoints: list[Path]) -> int:
    """``cddm registry publish``: each checkpoint as its card's version of ``model``."""
    from cddm.store import checkpoint
    from cddm.store.registry import RegistryError

    for ck in checkpoints:
        try:
            net, card = checkpoint.load_checkpoint(ck)
        except (OSError, ValueError, checkpoint.CheckpointError) as exc:
            print(f"cddm: error: {ck}: {exc}", file=sys.stderr)
            return 2
        version = card.version_name()
        if model in reg.models() and version in reg.versions(model):
            if reg.card(model, version).weights_sha256 == card.weights_sha256:
                print(f"{model}/{version}: already there")
                continue
            print(f"cddm: error: {model}/{version} exists with other weights", file=sys.stderr)
            return 2
        try:
            print(reg.publish(model, version, net, card))
        except RegistryError as exc:
            print(f"cddm: error: {exc}", file=sys.stderr)
            return 2
    return 0


def cmd_registry(args: argparse.Namespace) -> int:
    from cddm.store.registry import Registry, RegistryError

    reg = Registry(args.root)
    if args.action == "publish":
        if args.model is None or not args.checkpoint:
            print("cddm: error: registry publish needs --model and --checkpoint", file=sys.stderr)
            return 2
        return _publish_checkpoints(reg, args.model, [Path(c) for c in args.checkpoint])
    if args.action in ("show", "export"):
        missing = [f"--{n}" for n in ("model", "version") if getattr(args, n) is None]
        if args.action == "export" and args.dest is None:
            missing.append("--dest")
        if missing:
            print(f"cddm: error: registry {args.action} needs {' '.join(missing)}", file=sys.stderr)
            return 2
    try:
        if args.action == "list":
            for m in reg.models():
                serves = reg.servable(m)
                print(f"{m}  (serves K = {', '.join(map(str, serves)) or 'none'})")
                for v in reg.versions(m):
                    c = reg.card(m, v)
                    print(
                        f"  {v:28s} {c.role:8s} {c.method:9s} H={c.hidden or '?':<4} "
                        f"K={c.steps:<4} round={'?' if c.round is None else c.round}"
                    )
        elif args.action == "show":
            print(reg.card(args.model, args.version).to_json(), end="")
        elif args.action == "seal":  # every version it can; a refused one is named
            refused = 0
            for m in [args.model] if args.model else reg.models():
                for v in reg.versions(m):
                    try:
                        if reg.seal(m, v):
                            print(f"{m}/{v}: sealed")
                    except RegistryError as exc:
                        print(f"cddm: error: {exc}", file=sys.stderr)
                        refused += 1
            return 2 if refused else 0
        elif args.action == "verify":
            problems = reg.verify()
            for p in problems:
                print(f"{p.model}/{p.version}: {p.message}")
            n = sum(len(reg.versions(m)) for m in reg.models())
            print(f"{n} versions checked, {len(problems)} problems")
            return 1 if problems else 0
        elif args.action == "export":
            print(reg.export(args.model, args.version, args.dest))
    except RegistryError as exc:
        print(f"cddm: error: {exc}", file=sys.stderr)
        return 2
    return 0


def _training_args(p: argparse.ArgumentParser) -> None:
    _common_data(p)
    p.add_argument("--preset", default="cpu", help="smoke | cpu | full | gpu | paper")
    p.add_argument("--out", required=True, help="run directory (resumes if it has state/)")
    p.add_argument("--epochs", type=int, default=None, help="override the preset's epochs")
    p.add_argument(
        "--val-windows",
        type=int,
        default=None,
        help="override the preset's val subset for selection (a larger one is less noisy)",
    )
    p.add_argument(
        "--val-every",
        type=_positive_int,
        default=None,
        help="score val every N epochs (and after the last; every model the command trains); "
        "a resumed run may change it",
    )
    p.add_argument("--seed", type=int, default=None)
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=None,
        help="override the preset's training precision (fp32, bf16 autocast, or auto: bf16 "
        "where the device has it natively); a resumed run may change it, each epoch logs its own",
    )
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar (logs still written)")
    p.add_argument("--device", default="cpu", help="where to train: cpu (default) or cuda")


def _add_training(sub: Any) -> None:
    """cddm train | pretrain"""
    p = sub.add_parser("train", help="pretrain one model (teacher or student)")
    _training_args(p)
    p.add_argument("--role", choices=("teacher", "student"), required=True)
    p.add_argument(
        "--hidden",
        type=_positive_int,
        default=None,
        help="override the preset's denoiser width H for this role (the paper's Table IV "
        "distils students of H = 256, 64 and 16); the card records it",
    )
    p.add_argument(
        "--encoder-from",
        default=None,
        help="student only: teacher checkpoint dir whose encoder is copied and frozen",
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("pretrain", help="teacher (H=256) then student (H=16, frozen encoder)")
    _training_args(p)
    p.set_defaults(func=cmd_pretrain)


def _add_evaluate(sub: Any) -> None:
    """cddm evaluate | cost"""
    p = sub.add_parser("evaluate", help="best-of-N minADE/minFDE of a checkpoint")
    _common_data(p, dataset=False)  # the checkpoint's card says which
    p.add_argument("--checkpoint", required=True, help="checkpoint dir (card.json + weights)")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument(
        "--steps",
        type=lambda s: "card" if s == "card" else _int_list(s),
        default=[128, 32, 8, 4, 2],
        help="comma-separated K, or 'card': the K on the checkpoint's card (a round's own K)",
    )
    p.add_argument("--seeds", type=_seed_list, default=[0, 1, 2])
    p.add_argument("--num-samples", type=int, default=20)
    p.add_argument(
        "--max-windows",
        type=int,
        default=None,
        help="evaluate a fixed seeded subset of this many windows (reported)",
    )
    p.add_argument(
        "--precision", choices=PRECISIONS, default="fp32", help="auto: bf16 where native"
    )
    p.add_argument("--device", default="cpu", help="where to sample: cpu (default) or cuda")
    p.add_argument(
        "--sampler",
        choices=EVAL_SAMPLERS,
        default="auto",
        help="auto: the fused native sampler where it runs (CPU, fp32), else torch's; the "
        "same samples either way, to ~1e-6 m",
    )
    p.add_argument("--threads", type=int, default=None)
    p.add_argument(
        "--out",
        default=None,
        help=f"write the JSON here too, and the per-window errors beside it (X.json: "
        f"X.windows.safetensors, for paired comparisons); progress is saved batch by batch in "
        f"OUT{PROGRESS_SUFFIX}/ and a rerun with the same settings continues from it (removed "
        "once OUT is written)",
    )
    p.add_argument(
        "--manifest",
        default=None,
        help="also record the result here, one entry per K (a JSON-lines results "
        "manifest, e.g. results/cpu/manifest.jsonl; --out must lie under its directory)",
    )
    p.add_argument(
        "--run",
        default=None,
        help="with --manifest: the experiment's name (pretrain, ddim, cpd-exact, ...)",
    )
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("cost", help="parameters and FLOPs per sampling step")
    p.add_argument("--hidden", type=_int_list, default=[256, 16])
    p.set_defaults(func=cmd_cost)


def _add_distill(sub: Any) -> None:
    """cddm distill"""
    p = sub.add_parser("distill", help="CPD / PD rounds from a teacher checkpoint (and ablations)")
    _common_data(p)
    p.add_argument(
        "--teacher",
        required=True,
        help="large teacher checkpoint dir (its card's "
        "steps start the rounds); for --method pd the small model to distil",
    )
    p.add_argument("--student", default=None, help="cpd: the pretrained small model")
    p.add_argument("--method", choices=("cpd", "pd"), default=None)
    p.add_argument("--target", choices=("exact", "paper"), default=None)
    p.add_argument("--lam", type=float, default=None, help="data regularisation weight lambda")
    p.add_argument(
        "--lams",
        type=lambda v: [float(x) for x in v.split(",") if x.strip()],
        default=None,
        help="a lambda sweep: one student per value (comma-separated), trained together on "
        "the teachers of --teachers-from; written to OUT/lam<value>/",
    )
    p.add_argument(
        "--targets",
        type=_target_list,
        default=None,
        help="with --lams: a sweep over targets too (comma-separated, e.g. exact,paper), every "
        "student on the same teacher passes; each target's to --out with {target} replaced",
    )
    p.add_argument("--iterations", type=int, default=None, help="iterations per round")
    p.add_argument("--final-steps", type=int, default=None)
    p.add_argument(
        "--round-patience",
        type=int,
        default=None,
        help="end a round after this many val scores without a gain (the preset's by default; "
        "a resumed run keeps the rule it started with unless this or --round-min-delta is given)",
    )
    p.add_argument(
        "--round-min-delta",
        type=float,
        default=None,
        help="the relative val gain that counts as one (the preset's by default)",
    )
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=None,
        help="the student's training: fp32, bf16 autocast or auto (bf16 where native); the "
        "preset's by default (fp32: at H=16 bf16 is slower). A student as wide as the "
        "teacher trains as the teachers do with auto",
    )
    p.add_argument(
        "--teacher-precision",
        choices=PRECISIONS,
        default=None,
        help="the large model's passes (the frozen teacher's half-steps, the accelerated "
        "teacher's step): fp32, bf16 or auto (bf16 where native); the preset's by default. "
        "The targets' arithmetic stays fp32; a resumed run takes the value given",
    )
    p.add_argument(
        "--ablation",
        default="none",
        choices=("none", "no-collab-accel", "no-collab-compress", "no-data-reg", "no-init"),
    )
    p.add_argument("--preset", default="cpu", help="smoke | cpu | full | gpu | paper")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument(
        "--teachers-from",
        default=None,
        help="reuse the accelerated teachers of this earlier CPD run directory",
    )
    p.add_argument("--out", required=True, help="run directory (finished rounds are skipped)")
    p.add_argument("--registry", default=None, help="publish every round here")
    p.add_argument("--model-name", default=None, help="registry model name")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--device", default="cpu", help="where to train: cpu (default) or cuda")
    p.set_defaults(func=cmd_distill)


def _add_registry(sub: Any) -> None:
    """cddm registry"""
    p = sub.add_parser(
        "registry", help="list | show | verify | export | publish | seal registry versions"
    )
    p.add_argument("action", choices=("list", "show", "verify", "export", "publish", "seal"))
    p.add_argument("--root", default="registry", help="registry directory (default: ./registry)")
    p.add_argument("--model", default=None)
    p.add_argument("--version", default=None)
    p.add_argument("--dest", default=None, help="export: destination registry root")
    p.add_argument(
        "--checkpoint",
        nargs="+",
        default=None,
        help="publish: checkpoint directories (weights + card) added to --model, each "
        "as its card's version name; a version already there with the same weights is skipped",
    )
    p.set_defaults(func=cmd_registry)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cddm", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_training, _add_evaluate, _add_distill, _add_registry):
        add(sub)
    for plugin in entry_points(group=COMMAND_PLUGINS):
        plugin.load()(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (DataError, ValueError, FileNotFoundError) as exc:
        print(f"cddm: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
