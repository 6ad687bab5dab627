"""The import graph has no cycle: between the packages (cddm <- service <- tools) and
between the subpackages of cddm (diffusion, data, model, eval, store, training)."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _unit(module: str) -> str:
    """The node of the graph a module belongs to: ``cddm.<sub>``, ``service`` or ``tools``."""
    parts = module.split(".")
    if parts[0] == "cddm" and len(parts) > 2:
        return ".".join(parts[:2])
    return parts[0] if parts[0] != "cddm" else module


def import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = defaultdict(set)
    for pkg in ("cddm", "service", "tools"):
        for path in (ROOT / pkg).rglob("*.py"):
            if "_generated" in path.parts:
                continue
            here = _unit(".".join(path.relative_to(ROOT).with_suffix("").parts))
            for node in ast.walk(ast.parse(path.read_text())):
                names = []
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names = [node.module]
                elif isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                for name in names:
                    if name.split(".")[0] in ("cddm", "service", "tools"):
                        there = _unit(name)
                        if there != here:
                            graph[here].add(there)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return [*stack[stack.index(m) :], m]
            if m not in state and (found := visit(m)):
                return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def test_no_import_cycle() -> None:
    graph = import_graph()
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])
    # the library knows nothing of the service or the tools built on it
    assert not any(
        d in ("service", "tools") for n, ds in graph.items() if n.startswith("cddm") for d in ds
    )


def test_the_check_finds_a_cycle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
