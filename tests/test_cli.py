"""The CLI wires every subcommand (argument parsing only; behaviour is tested elsewhere)."""

from __future__ import annotations

import pytest

from cddm.cli import build_parser, main


def test_every_subcommand_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    for name in (
        "train",
        "pretrain",
        "evaluate",
        "cost",
        "distill",
        "registry",
        "serve",
        "report",
        "loadtest",
    ):
        with pytest.raises(SystemExit) as info:
            main([name, "--help"])
        assert info.value.code == 0, name
        assert "usage" in capsys.readouterr().out
    assert "loadtest" in build_parser().format_help()
