"""Importing a file of ``scripts/`` (not a package) as a module, for tests of its functions;
running its shell drivers as a job would."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def load_script(name: str, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    """``scripts/<name>.py`` as the module ``name``; ``sys.modules`` is restored after the
    test (the scripts import their neighbours, so ``scripts/`` joins the path meanwhile)."""
    path = SCRIPTS / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    monkeypatch.syspath_prepend(str(SCRIPTS))
    monkeypatch.setitem(sys.modules, name, module)
    spec.loader.exec_module(module)  # the scripts run only under __main__
    return module


def driver_env(**settings: str) -> dict[str, str]:
    """The environment of a shell driver run from a test: this interpreter's ``cddm`` and
    Python (not ``.venv``'s), and ``settings`` (the driver's own variables)."""
    exe = Path(sys.executable)
    return {**os.environ, "CDDM": str(exe.parent / "cddm"), "PY": str(exe), **settings}


def run_driver(name: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """``bash scripts/<name>.sh`` from the repository root, its output captured."""
    return subprocess.run(
        ["bash", str(SCRIPTS / f"{name}.sh")],
        cwd=SCRIPTS.parent,
        env=env,
        capture_output=True,
        text=True,
    )
