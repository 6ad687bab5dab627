"""Settings: environment prefix, validation, and the README table kept in step."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import SHIPPED_REGISTRY, Settings


def test_env_prefix_and_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CDDM_HTTP_PORT", "8123")
    s = Settings()
    assert s.http_port == 8123 and s.grpc_port == 50051 and s.max_samples == 256
    assert Path(s.registry) == SHIPPED_REGISTRY


def test_bad_values_name_the_field(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CDDM_MAX_SAMPLES", "0")
    with pytest.raises(ValidationError, match="max_samples"):
        Settings()


def test_readme_lists_every_setting() -> None:
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    listed = set(re.findall(r"^\| `CDDM_([A-Z_]+)` \|", readme, flags=re.M))
    assert listed == {n.upper() for n in Settings.model_fields}


def test_serve_flags_override_the_environment(monkeypatch, capsys) -> None:
    import service.main
    from cddm.cli import main

    got = []
    monkeypatch.setattr(service.main, "run", lambda settings=None: got.append(settings))
    monkeypatch.setenv("CDDM_HTTP_PORT", "9000")
    monkeypatch.setenv("CDDM_DEFAULT_MODEL", "from-env")
    argv = ["serve", "--http-port", "8001", "--grpc-port", "50052", "--host", "0.0.0.0"]
    assert main([*argv, "--registry", "some/where"]) == 0
    (s,) = got
    assert (s.http_port, s.grpc_port, s.host, s.registry) == (8001, 50052, "0.0.0.0", "some/where")
    assert s.default_model == "from-env"  # no flag: the environment still counts
    assert main(["serve", "--http-port", "70000"]) == 2
    assert "--http-port" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    help_text = capsys.readouterr().out
    for flag in ("--host", "--http-port", "--grpc-port", "--registry", "--default-model"):
        assert flag in help_text
