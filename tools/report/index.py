"""Where the report finds each evaluation result: ``results/cpu/manifest.jsonl``.

Every ``cddm evaluate`` result that the page shows is located through its
manifest entry (run, role, scene, split, K, N), never by decoding a file name.
A results tree without a manifest has no evaluation results yet.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from cddm.eval.manifest import MANIFEST_NAME, ManifestEntry, ManifestError, read_manifest

N = 20
"""Best-of-N of every table but the best-of-N one."""

Summary = dict[str, Any]  # {"mean", "std", "per_seed"} of one metric over seeds


class ResultIndex:
    """The evaluation results under one results directory (``results/cpu``), by what they are."""

    def __init__(self, cpu: Path, entries: list[ManifestEntry]) -> None:
        self.cpu = cpu
        self.entries = entries
        self._by_key = {e.key: e for e in entries}
        self._loaded: dict[str, dict[str, Any]] = {}

    @classmethod
    def open(cls, cpu: Path) -> ResultIndex:
        """Read ``cpu/manifest.jsonl`` (none: no results); every entry's file must exist."""
        path = cpu / MANIFEST_NAME
        entries = read_manifest(path) if path.is_file() else []
        kept = []
        for e in entries:
            if not (cpu / e.file).is_file():
                # a writer finishing meanwhile renames the result in, then drops .partial/:
                # look at .partial first and at the result again after it
                partial = (cpu / f"{e.file}.partial").is_dir()
                if (cpu / e.file).is_file():
                    kept.append(e)
                    continue
                if partial:
                    # `cddm evaluate --out` records its entries, then writes the result:
                    # killed in between, the rerun that continues its progress writes it
                    print(
                        f"warning: {path}: {e.file} is not written yet (its progress is in "
                        f"{e.file}.partial/: rerun that evaluation); its entry is left out",
                        file=sys.stderr,
                    )
                    continue
                raise ManifestError(
                    f"{path}: the entry for {e.key} names {e.file}, which is missing"
                )
            kept.append(e)
        return cls(cpu, kept)

    def entry(
        self,
        run: str,
        scene: str,
        steps: int,
        *,
        role: str = "student",
        split: str = "test",
        num_samples: int = N,
    ) -> ManifestEntry | None:
        return self._by_key.get((run, role, scene, split, steps, num_samples))

    def result(self, run: str, scene: str, steps: int, **kw: Any) -> dict[str, Any] | None:
        """The whole result JSON holding (run, scene, K, role, split, N), or None."""
        e = self.entry(run, scene, steps, **kw)
        if e is None:
            return None
        if e.file not in self._loaded:
            self._loaded[e.file] = json.loads((self.cpu / e.file).read_text())
        res = self._loaded[e.file]
        if str(steps) not in res["results"]:
            raise ManifestError(
                f"{self.cpu / e.file} has no K={steps}, though the manifest says so"
            )
        return res

    def metric(self, run: str, scene: str, steps: int, **kw: Any) -> tuple[Summary, Summary] | None:
        """(minADE, minFDE) summaries of one result at K = ``steps``, or None."""
        res = self.result(run, scene, steps, **kw)
        if res is None:
            return None
        r = res["results"][str(steps)]
        return r["min_ade"], r["min_fde"]

    def runs(self, scene: str) -> list[str]:
        """The runs with results on ``scene``, in the manifest's order."""
        return list(dict.fromkeys(e.run for e in self.entries if e.scene == scene))
