"""Markdown building blocks shared by the report pages."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any


def table_head(first: Sequence[str], steps: Iterable[int]) -> list[str]:
    """The header and rule of a table with ``first`` columns, then one ``K=k`` column per step."""
    cols = [*first, *(f"K={k}" for k in steps)]
    return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]


def machine_text(machine: dict[str, Any] | None) -> str:
    """A results file's ``machine`` (``cddm.eval.machine.describe``) in words; files from
    before a script recorded it say so."""
    if not machine:
        return "a machine not recorded (a run from before its script recorded it)"
    threads = f", {machine['threads']} torch thread(s)" if "threads" in machine else ""
    return f"{machine['cpu']}, {machine['cores']} cores{threads}"
