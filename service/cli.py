"""``cddm serve``: added to the ``cddm`` command line through the ``cddm.commands``
entry point (pyproject.toml), so that ``cddm`` never imports ``service``.

The settings people pass by hand are flags too; a flag overrides its ``CDDM_*``
environment variable, which overrides the default. Every other setting is read from
the environment only (the README's table)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

# flag -> Settings field (and its CDDM_ variable)
FLAGS = {
    "--host": "host",
    "--http-port": "http_port",
    "--grpc-port": "grpc_port",
    "--registry": "registry",
    "--default-model": "default_model",
}


def cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from service.main import run
    from service.settings import Settings

    given = {
        field: getattr(args, field)
        for field in FLAGS.values()
        if getattr(args, field, None) is not None
    }
    try:
        settings = Settings(**given)
    except ValidationError as exc:
        first = exc.errors()[0]
        name = str(first["loc"][0]) if first.get("loc") else "settings"
        flag = next((f for f, field in FLAGS.items() if field == name), None)
        where = flag or f"CDDM_{name.upper()}"
        print(f"cddm serve: error: {where}: {first['msg']}", file=sys.stderr)
        return 2
    run(settings)
    return 0


def register(sub: Any) -> None:
    """Add the ``serve`` subcommand to ``cddm``'s subparsers."""
    p = sub.add_parser(
        "serve",
        help="REST + gRPC prediction service",
        description="REST + gRPC prediction service. Flags override their CDDM_* "
        "environment variables; every other setting is an environment variable (README).",
    )
    p.add_argument("--host", default=None, help="address both front ends bind (CDDM_HOST)")
    p.add_argument("--http-port", type=int, default=None, help="REST port (CDDM_HTTP_PORT)")
    p.add_argument("--grpc-port", type=int, default=None, help="gRPC port (CDDM_GRPC_PORT)")
    p.add_argument("--registry", default=None, help="registry path or file:// URI (CDDM_REGISTRY)")
    p.add_argument(
        "--default-model", default=None, help="model used when none is named (CDDM_DEFAULT_MODEL)"
    )
    p.set_defaults(func=cmd_serve)
