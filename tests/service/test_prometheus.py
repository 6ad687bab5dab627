"""A real Prometheus scraping a live service on loopback, and promtool checks of
the shipped config, rules and the service's /metrics. Skipped where Debian's
`prometheus` package is not installed (``.ci/run`` installs it)."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import httpx
import pytest
import yaml

from tests.service.conftest import LiveService, free_port
from tests.service.test_rest import SCENE

ROOT = Path(__file__).resolve().parents[2]
needs = pytest.mark.skipif(
    shutil.which("prometheus") is None or shutil.which("promtool") is None,
    reason="Debian package 'prometheus' not installed",
)


def _promtool(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["promtool", *args], input=stdin, capture_output=True, text=True, timeout=60
    )


@needs
def test_promtool_accepts_config_rules_and_metrics(live: LiveService) -> None:
    cfg = _promtool("check", "config", str(ROOT / "deploy" / "prometheus.yml"))
    assert cfg.returncode == 0, cfg.stdout + cfg.stderr
    rules = _promtool("check", "rules", str(ROOT / "deploy" / "alerts.yml"))
    assert rules.returncode == 0, rules.stdout + rules.stderr
    base = f"http://127.0.0.1:{live.running.http_port}"
    httpx.post(f"{base}/v1/predict", json={"agents": SCENE}, timeout=30)
    text = httpx.get(f"{base}/metrics", timeout=10).text
    out = _promtool("check", "metrics", stdin=text)
    assert out.returncode == 0, out.stdout + out.stderr


@needs
def test_prometheus_scrapes_the_service(live: LiveService, tmp_path: Path) -> None:
    cfg = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    cfg["global"]["scrape_interval"] = "1s"
    cfg["rule_files"] = [str(ROOT / "deploy" / "alerts.yml")]
    cfg["scrape_configs"][0]["static_configs"][0]["targets"] = [
        f"127.0.0.1:{live.running.http_port}"
    ]
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(cfg))
    port = free_port()
    proc = subprocess.Popen(
        [
            "prometheus",
            f"--config.file={tmp_path / 'prometheus.yml'}",
            f"--storage.tsdb.path={tmp_path / 'data'}",
            f"--web.listen-address=127.0.0.1:{port}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    api = f"http://127.0.0.1:{port}/api/v1/query"
    try:
        base = f"http://127.0.0.1:{live.running.http_port}"
        for _ in range(3):
            assert httpx.post(f"{base}/v1/predict", json={"agents": SCENE}, timeout=30).is_success
        found: dict[str, float] = {}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 45 and len(found) < 2:
            time.sleep(1)
            for name, query in (
                ("requests", 'sum(cddm_requests_total{protocol="rest",code="ok"})'),
                ("latency", 'sum(cddm_request_duration_seconds_count{protocol="rest"})'),
            ):
                try:
                    res = httpx.get(api, params={"query": query}, timeout=5).json()
                except (httpx.TransportError, ValueError):
                    continue
                if res.get("status") == "success" and res["data"]["result"]:
                    found[name] = float(res["data"]["result"][0]["value"][1])
        assert found.get("requests", 0) >= 3, found
        assert found.get("latency", 0) >= 3, found
    finally:
        proc.terminate()
        proc.wait(10)
