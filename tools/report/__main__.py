"""``python -m tools.report``: regenerate docs/results.md and docs/benchmarks.md from results/,
and the container check's last recorded run in docs/operations.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cddm.eval.manifest import MANIFEST_NAME
from tools.report.bench import write_benchmarks
from tools.report.image_check import write_image_check
from tools.report.results import write_results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.report", description=__doc__)
    p.add_argument("--results", default="results", help="results root (default: ./results)")
    p.add_argument("--out", default="docs/results.md", help="the results page to write")
    p.add_argument(
        "--operations",
        default="docs/operations.md",
        help="the page whose image-check block is rewritten from results/image_check.txt",
    )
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
    root = Path(__file__).resolve().parents[2]
    ops = write_image_check(Path(args.results), Path(args.operations), root)
    if ops is not None:
        print(f"wrote {ops} (its image check)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
