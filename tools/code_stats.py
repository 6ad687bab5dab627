"""``python -m tools.code_stats [DIR ...]``: lines per package and the longest functions.

A maintenance aid for keeping modules small (generated protobuf code is skipped)."""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


def package_lines(roots: list[Path]) -> dict[str, int]:
    """Lines of Python per top-level directory."""
    out: dict[str, int] = {}
    for root in roots:
        out[root.name] = sum(len(p.read_text().splitlines()) for p in _sources(root))
    return out


def longest_functions(roots: list[Path], top: int) -> list[tuple[int, str]]:
    """(lines, "path:line name") of the ``top`` longest functions and methods."""
    found: list[tuple[int, str]] = []
    for root in roots:
        for path in _sources(root):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = (node.end_lineno or node.lineno) - node.lineno + 1
                    found.append((n, f"{path}:{node.lineno} {node.name}"))
    return sorted(found, reverse=True)[:top]


def _sources(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.py") if "_generated" not in p.parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.code_stats", description=__doc__)
    p.add_argument("dirs", nargs="*", default=["cddm", "service", "tools", "scripts"])
    p.add_argument("--top", type=int, default=10)
    args = p.parse_args(argv)
    roots = [Path(d) for d in args.dirs]
    for name, n in package_lines(roots).items():
        print(f"{name:10s} {n:6d} lines")
    for n, where in longest_functions(roots, args.top):
        print(f"{n:4d}  {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
