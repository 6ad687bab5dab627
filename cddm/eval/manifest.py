"""The results manifest: where every ``cddm evaluate`` result lives, and what it is.

A manifest is a JSON-lines file, one :class:`ManifestEntry` per line and per
step count K: one ``cddm evaluate`` call that evaluates several K writes one
entry per K, all naming the same result file. Readers find a result by what it
is (run, role, scene, split, K, N), never by decoding a file or directory name;
K comes from the ``--steps`` of the evaluation (which may be the checkpoint
card's own ``steps``), never from a path.

Lines are only ever appended (whole lines in one ``write``, flushed and
fsync'ed), so that several evaluations may record into one manifest at once.
A later line with the same :attr:`ManifestEntry.key` replaces an earlier one
(a re-run evaluation); :func:`read_manifest` returns the latest of each.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields
from pathlib import Path, PurePosixPath
from typing import Any

MANIFEST_NAME = "manifest.jsonl"
"""The manifest's file name inside a results directory (``results/cpu/manifest.jsonl``)."""

EntryKey = tuple[str, str, str, str, int, int]


class ManifestError(ValueError):
    """A manifest line, or an entry about to be written, is not a valid entry."""


@dataclass(frozen=True)
class ManifestEntry:
    """One evaluation result at one step count K.

    ``run``: the experiment's name, chosen by whoever evaluates (``"pretrain"``,
    ``"ddim"``, ``"cpd-exact"``, ``"pd-exact-it480"``, ``"abl-no-init"``, ...).
    ``method``: how the evaluated checkpoint was made, from its card: ``"pretrain"``,
    ``"cpd"``, ``"pd"``, or the ablation's name for an ablation run (DDIM is a
    pretrained model sampled at fewer steps: method ``"pretrain"``, its run tells).
    ``role``: ``"student"`` or ``"teacher"``. ``steps``: the K evaluated.
    ``seeds`` / ``num_samples`` / ``windows_evaluated``: as evaluated (N of
    best-of-N, the windows scored). ``file``: the result JSON, a POSIX path
    relative to the manifest's directory.
    """

    run: str
    method: str
    role: str
    scene: str
    split: str
    steps: int
    seeds: tuple[int, ...]
    num_samples: int
    windows_evaluated: int
    file: str

    def __post_init__(self) -> None:
        for name in ("run", "method", "role", "scene", "split", "file"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ManifestError(f"{name} must be a non-empty string, got {value!r}")
        for name in ("steps", "num_samples", "windows_evaluated"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ManifestError(f"{name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.seeds, tuple) or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in self.seeds
        ):
            raise ManifestError(f"seeds must be a tuple of integers, got {self.seeds!r}")
        path = PurePosixPath(self.file)
        if path.is_absolute() or ".." in path.parts or "\\" in self.file:
            raise ManifestError(
                f"file must be a relative POSIX path inside the manifest's directory, "
                f"got {self.file!r}"
            )

    @property
    def key(self) -> EntryKey:
        """What one entry stands for; a later entry with the same key replaces it."""
        return (self.run, self.role, self.scene, self.split, self.steps, self.num_samples)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "seeds": list(self.seeds)}

    @classmethod
    def from_json(cls, obj: Any) -> ManifestEntry:
        if not isinstance(obj, dict):
            raise ManifestError(f"expected a JSON object, got {type(obj).__name__}")
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in obj]
        unknown = sorted(set(obj) - set(names))
        if missing or unknown:
            raise ManifestError(
                ", ".join(
                    ([f"missing {', '.join(missing)}"] if missing else [])
                    + ([f"unknown {', '.join(unknown)}"] if unknown else [])
                )
            )
        seeds = obj["seeds"]
        if not isinstance(seeds, list):
            raise ManifestError(f"seeds must be a list of integers, got {seeds!r}")
        return cls(**{**obj, "seeds": tuple(seeds)})


def entry_method(method: str, ablation: str | None) -> str:
    """An entry's method from the evaluated checkpoint's card: its ablation when it
    has one (not ``"none"``), else its method (``"pretrain"``, ``"cpd"``, ``"pd"``)."""
    return ablation if ablation not in (None, "", "none") else method


def entries_for_result(
    result: dict[str, Any], *, run: str, method: str, role: str, file: str
) -> list[ManifestEntry]:
    """The entries of one ``evaluate_checkpoint`` result: one per K it evaluated.

    ``method`` and ``role`` come from the evaluated checkpoint's card (see
    :func:`entry_method`); ``file`` is the result file's path relative to the
    manifest's directory. K, scene, split, seeds, N and the window count are
    read from the result itself.
    """
    return [
        ManifestEntry(
            run=run,
            method=method,
            role=role,
            scene=result["scene"],
            split=result["split"],
            steps=int(k),
            seeds=tuple(result["seeds"]),
            num_samples=int(result["num_samples"]),
            windows_evaluated=int(result["windows_evaluated"]),
            file=file,
        )
        for k in result["results"]
    ]


def manifest_relative(manifest: Path, result_file: Path) -> str:
    """``result_file`` as an entry's ``file``: relative to the manifest's directory."""
    base = manifest.resolve().parent
    target = result_file.resolve()
    try:
        return target.relative_to(base).as_posix()
    except ValueError:
        raise ManifestError(
            f"{result_file} is not inside {manifest.parent}, the directory of the manifest "
            f"{manifest}; write the result under it"
        ) from None


def append_entries(path: Path, entries: Iterable[ManifestEntry]) -> None:
    """Append ``entries`` to the manifest at ``path`` (created with its directory).

    All lines go out in one ``write`` on a file opened for appending, then
    flush and fsync, under an exclusive ``flock`` of the manifest held from the read
    that finds what is new to the end of the write: concurrent writers neither
    interleave nor both append the same entry, and a reader (:func:`read_manifest`,
    a shared lock) never sees half a line (an append that crosses a page is not
    visible whole at once without it).
    An entry equal to the latest one with its key is not written again.
    """
    entries = list(entries)
    if not entries:  # nothing to append: no manifest is created
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a+b", buffering=0) as fh:  # O_APPEND; unbuffered: one write(2)
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        fh.seek(0)
        latest = {e.key: e for e in _parse(path, fh.read().decode("utf-8").split("\n"))}
        new = [e for e in entries if latest.get(e.key) != e]
        if not new:
            return
        data = "".join(json.dumps(e.to_json(), sort_keys=True) + "\n" for e in new).encode()
        written = fh.write(data)
        if written != len(data):
            raise OSError(f"{path}: short write ({written} of {len(data)} bytes)")
        fh.flush()
        os.fsync(fh.fileno())


def append_entry(path: Path, entry: ManifestEntry) -> None:
    """Append one entry (see :func:`append_entries`)."""
    append_entries(path, [entry])


def read_manifest(path: Path) -> list[ManifestEntry]:
    """The manifest's entries, the latest of each key, in order of first appearance.

    Blank lines are skipped; any other line that is not a valid entry raises
    :class:`ManifestError` naming the file and the line number.
    """
    with path.open(encoding="utf-8") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_SH)  # no writer is midway through an append
        return _parse(path, fh.read().split("\n"))


def _parse(path: Path, lines: list[str]) -> list[ManifestEntry]:
    latest: dict[EntryKey, ManifestEntry] = {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            entry = ManifestEntry.from_json(json.loads(line))
        except (json.JSONDecodeError, ManifestError, TypeError) as exc:
            raise ManifestError(f"{path}:{number}: not a manifest entry ({exc})") from None
        latest[entry.key] = entry
    return list(latest.values())
