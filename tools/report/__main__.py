"""``python -m tools.report``: regenerate docs/results.md and docs/benchmarks.md from results/."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cddm.eval.manifest import MANIFEST_NAME
from tools.report.bench import write_benchmarks
from tools.report.results import write_results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.report", description=__doc__)
    p.add_argument("--results", default="results", help="results root (default: ./results)")
    p.add_argument("--out", default="docs/results.md", help="the results page to write")
    args = p.parse_args(argv)
    manifest = Path(args.results) / "cpu" / MANIFEST_NAME
    if not manifest.is_file():
        print(
            f"note: no {manifest}, so no evaluation results are shown "
            "(python -m tools.migrate_manifest records results evaluated before it existed)",
            file=sys.stderr,
        )
    path = write_results(Path(args.results), Path(args.out))
    print(f"wrote {path}")
    bench = write_benchmarks(Path(args.results), Path(args.out).parent / "benchmarks.md")
    if bench is not None:
        print(f"wrote {bench}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
