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
