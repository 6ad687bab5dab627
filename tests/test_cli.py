"""The CLI wires every subcommand (argument parsing only; behaviour is tested elsewhere)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cddm.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]


def test_every_subcommand_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("train", "pretrain", "evaluate", "cost", "distill", "registry", "serve"):
        with pytest.raises(SystemExit) as info:
            main([name, "--help"])
        assert info.value.code == 0, name
        assert "usage" in capsys.readouterr().out
    # `serve` comes from the service package's entry point, not an import in cddm.cli
    assert "serve" in build_parser().format_help()


@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_val_every_must_be_a_positive_integer(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "--role", "teacher", "--out", "x", "--val-every", value]
    with pytest.raises(SystemExit) as info:
        main(args)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--val-every" in err and "expected an integer >= 1" in err


@pytest.mark.parametrize("module", ["tools.report", "tools.loadtest"])
def test_tools_run_as_modules_from_the_repository(module: str) -> None:
    res = subprocess.run(
        [sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr
    assert "usage" in res.stdout
