"""The service fixtures the load generator's tests run against (a tiny registry
and a live service on ephemeral ports), shared with tests/service.

This directory has no ``__init__.py`` on purpose: under pytest's default
(prepend) import mode it would become a package named ``tools`` and shadow the
repository's ``tools`` package that these tests import.
"""

from __future__ import annotations

from tests.service.conftest import live, tiny_registry

__all__ = ["live", "tiny_registry"]
