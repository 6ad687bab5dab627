"""Markdown building blocks shared by the report pages."""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def table_head(first: Sequence[str], steps: Iterable[int]) -> list[str]:
    """The header and rule of a table with ``first`` columns, then one ``K=k`` column per step."""
    cols = [*first, *(f"K={k}" for k in steps)]
    return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
