"""``cddm serve``: added to the ``cddm`` command line through the ``cddm.commands``
entry point (pyproject.toml), so that ``cddm`` never imports ``service``."""

from __future__ import annotations

import argparse
from typing import Any


def cmd_serve(args: argparse.Namespace) -> int:
    from service.main import run

    run()
    return 0


def register(sub: Any) -> None:
    """Add the ``serve`` subcommand to ``cddm``'s subparsers."""
    p = sub.add_parser("serve", help="REST + gRPC prediction service (settings: CDDM_* env)")
    p.set_defaults(func=cmd_serve)
