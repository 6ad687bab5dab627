"""Deployment files checked against the service itself (Docker cannot run here:
the image is not built in CI; these checks are what can be tested for real)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
SETTINGS = {f"CDDM_{n.upper()}" for n in Settings.model_fields}
DEFAULTS = Settings(registry="unused")


def _k8s(name: str) -> list[dict]:
    return [d for d in yaml.safe_load_all((DEPLOY / "k8s" / name).read_text()) if d]


def _routes() -> set[str]:
    from service.main import build_plane
    from service.rest import create_app

    app = create_app(build_plane(Settings(registry=str(ROOT / "nope"))), max_body_bytes=1 << 20)
    return {getattr(r, "path", "") for r in app.routes}


def test_dockerfile() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    assert text.count("FROM ") >= 2  # multi-stage
    assert "download.pytorch.org/whl/cpu" in text and "torch==2.13.0" in text
    assert re.search(r"^USER (?!root)\w+", text, re.M)
    assert f"EXPOSE {DEFAULTS.http_port} {DEFAULTS.grpc_port}" in text
    assert "HEALTHCHECK" in text and "/healthz" in text
    entry = re.search(r"^ENTRYPOINT (\[.*\])$", text, re.M)
    assert entry and json.loads(entry.group(1)) == ["cddm", "serve"]  # exec form
    for var in re.findall(r"\b(CDDM_[A-Z_]+)=", text):
        assert var in SETTINGS, var
    # the drain + 1 s inside docker stop's default 10 s; reachable from outside the container
    drain = re.search(r"CDDM_DRAIN_SECONDS=([0-9.]+)", text)
    assert drain and float(drain.group(1)) + 1 < 10
    assert "CDDM_HOST=0.0.0.0" in text
    assert DEFAULTS.host == "127.0.0.1"  # a bare `cddm serve` stays on loopback
    ignore = (ROOT / ".dockerignore").read_text().split()
    assert ".venv" in ignore and "runs" in ignore and "data" in ignore


def test_compose_matches_settings() -> None:
    compose = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())
    svc = compose["services"]["cddm"]
    assert f"127.0.0.1:{DEFAULTS.http_port}:{DEFAULTS.http_port}" in svc["ports"]
    assert f"127.0.0.1:{DEFAULTS.grpc_port}:{DEFAULTS.grpc_port}" in svc["ports"]
    for name in ("prometheus", "grafana"):  # nothing published beyond loopback
        assert all(str(p).startswith("127.0.0.1:") for p in compose["services"][name]["ports"])
    graf = compose["services"]["grafana"]["environment"]
    assert graf.get("GF_AUTH_ANONYMOUS_ORG_ROLE", "Viewer") == "Viewer"
    assert graf["GF_SECURITY_ADMIN_PASSWORD"] != "admin"
    assert set(svc["environment"]) <= SETTINGS
    # docker stop's SIGKILL must come after the server's own bounded drain
    grace = float(str(svc["stop_grace_period"]).rstrip("s"))
    assert grace > float(svc["environment"].get("CDDM_DRAIN_SECONDS", DEFAULTS.drain_seconds))
    for mount in compose["services"]["prometheus"]["volumes"]:
        assert (DEPLOY / mount.split(":")[0]).is_file(), mount
    for mount in compose["services"]["grafana"]["volumes"]:
        assert (DEPLOY / mount.split(":")[0]).is_dir(), mount
    prom = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    target = prom["scrape_configs"][0]["static_configs"][0]["targets"][0]
    assert (
        target == f"cddm:{DEFAULTS.http_port}"
        and prom["scrape_configs"][0]["metrics_path"] == "/metrics"
    )


def test_kubernetes_manifests() -> None:
    (dep,) = _k8s("deployment.yaml")
    (cm,) = _k8s("configmap.yaml")
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {
        "http": int(cm["data"]["CDDM_HTTP_PORT"]),
        "grpc": int(cm["data"]["CDDM_GRPC_PORT"]),
    }
    assert set(cm["data"]) <= SETTINGS
    routes = _routes()
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz" in routes
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz" in routes
    # SIGKILL only after the preStop pause, the drain and its last second of sending
    pause = float(c["lifecycle"]["preStop"]["exec"]["command"][-1])
    drain = float(cm["data"]["CDDM_DRAIN_SECONDS"])
    assert pod["terminationGracePeriodSeconds"] > pause + drain + 1
    assert cm["data"]["CDDM_HOST"] == "0.0.0.0"
    assert c["resources"]["requests"] and c["resources"]["limits"]
    services = {s["metadata"]["name"]: s for s in _k8s("service.yaml")}
    assert {p["targetPort"] for p in services["cddm"]["spec"]["ports"]} == {"http", "grpc"}
    assert services["cddm-grpc"]["spec"]["clusterIP"] == "None"  # per-request gRPC balancing
    (hpa,) = _k8s("hpa.yaml")
    assert hpa["spec"]["scaleTargetRef"]["name"] == dep["metadata"]["name"]
    (pdb,) = _k8s("pdb.yaml")
    assert pdb["spec"]["selector"]["matchLabels"] == dep["spec"]["selector"]["matchLabels"]


def test_dashboard_and_alerts_use_exported_metrics() -> None:
    from prometheus_client import CollectorRegistry

    from service.metrics import Metrics

    reg = CollectorRegistry()
    Metrics(reg)
    names = set()
    for m in reg.collect():
        names |= {m.name, f"{m.name}_total", f"{m.name}_bucket", f"{m.name}_sum", f"{m.name}_count"}
    dash = json.loads((DEPLOY / "grafana" / "dashboards" / "cddm.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    alerts = yaml.safe_load((DEPLOY / "alerts.yml").read_text())
    exprs += [r["expr"] for g in alerts["groups"] for r in g["rules"]]
    used = {m for e in exprs for m in re.findall(r"\bcddm_[a-z_]+", e)}
    assert used and used <= names, used - names


def test_readme_says_the_image_was_not_built_here() -> None:
    text = " ".join((ROOT / "README.md").read_text().split())
    assert "the image itself has not been built here" in text


def test_the_locks_pin_every_dependency_with_hashes() -> None:
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def names(reqs: list[str]) -> set[str]:
        return {re.split(r"[<>=\[; ]", r, maxsplit=1)[0].lower().replace("_", "-") for r in reqs}

    for lock, wanted in (
        ("requirements.lock", names(project["dependencies"])),
        (
            "requirements-dev.lock",
            # every extra but the project itself (dev includes cddm[client])
            names(project["dependencies"])
            | {n for extra in project["optional-dependencies"].values() for n in names(extra)}
            - {"cddm"},
        ),
    ):
        text = (ROOT / lock).read_text()
        pinned = {m.group(1).lower() for m in re.finditer(r"^([A-Za-z0-9_.-]+)==", text, re.M)}
        assert wanted <= pinned, (lock, wanted - pinned)
        blocks = re.split(r"\n(?=[A-Za-z0-9_.-]+==)", text.split("\n", 2)[-1])
        assert all("--hash=sha256:" in b for b in blocks if "==" in b), lock
        assert re.search(r"^torch==2\.13\.0", text, re.M), lock
        assert "/opt/" not in text and "--find-links" not in text  # nothing of this machine
    assert "requirements.lock" in (DEPLOY / "Dockerfile").read_text()
