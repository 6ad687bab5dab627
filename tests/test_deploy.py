"""Deployment files checked against the service itself. The image itself is built and
tried for real by deploy/test_image.sh (podman or Docker; .ci/run calls it after the
tests); these static checks keep the Dockerfile honest where no engine runs."""

from __future__ import annotations

import json
import os
import re
import subprocess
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


def _stages(text: str) -> list[str]:
    """The Dockerfile's stages, each from its FROM line (global ARGs before the first)."""
    return re.split(r"^(?=FROM )", text, flags=re.M)[1:]


def test_dockerfile() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    stages = _stages(text)
    assert len(stages) >= 3  # the wheels context, the builder, the runtime
    build = next(s for s in stages if re.match(r"FROM \S+ AS build\b", s))
    final = stages[-1]
    # the builder installs exactly the runtime lock, every file against its hash, torch's
    # CPU build (its index, or the wheels folder deploy/test_image.sh passes in)
    assert re.search(r"pip install --require-hashes .*-r requirements\.lock", build)
    assert "download.pytorch.org/whl/cpu" in build and "torch==2.13.0" in text
    assert "from=wheels" in build and re.search(r"^FROM scratch AS wheels$", text, re.M)
    assert "python -m service.proto" in build and "fused.available()" in build
    # slimmed: no headers, tests or pip; libtorch stripped
    for gone in ("torch/include", "torch/test", "-name tests", "uninstall -y -q pip"):
        assert gone in build, gone
    assert "strip --strip-unneeded" in build
    # the final stage: the built venv and the registry, nothing installed or compiled there
    assert "COPY --from=build /opt/venv /opt/venv" in final
    for tool in ("apt-get", "pip install", "g++", "gcc", "requirements"):
        assert tool not in final, tool
    assert re.search(r"^USER (?!root)\w+", final, re.M)
    assert f"EXPOSE {DEFAULTS.http_port} {DEFAULTS.grpc_port}" in final
    assert "HEALTHCHECK" in final and "/healthz" in final
    entry = re.search(r"^ENTRYPOINT (\[.*\])$", final, re.M)
    assert entry and json.loads(entry.group(1)) == ["cddm", "serve"]  # exec form
    for var in re.findall(r"\b(CDDM_[A-Z_]+)=", text):
        assert var in SETTINGS, var
    # the drain + 1 s inside docker stop's default 10 s; reachable from outside the container
    drain = re.search(r"CDDM_DRAIN_SECONDS=([0-9.]+)", final)
    assert drain and float(drain.group(1)) + 1 < 10
    assert "CDDM_HOST=0.0.0.0" in final
    assert DEFAULTS.host == "127.0.0.1"  # a bare `cddm serve` stays on loopback
    ignore = (ROOT / ".dockerignore").read_text().split()
    for path in (".venv", "runs", "data", "snapshots", "**/*.so", "tests"):
        assert path in ignore, path
    # what the Dockerfile copies is not ignored
    for src in re.findall(r"^COPY (?!.*--from=)(?:--\S+ )*(\S+) ", text, re.M):
        assert src not in ignore and (ROOT / src).exists(), src


def test_the_image_test_script() -> None:
    script = DEPLOY / "test_image.sh"
    assert os.access(script, os.X_OK) and os.access(DEPLOY / "base_image.sh", os.X_OK)
    for sh in (script, DEPLOY / "base_image.sh"):
        subprocess.run(["bash", "-n", str(sh)], check=True)
    text = script.read_text()
    # .ci/run calls it with --ci: it installs podman or skips, never fails for want of one
    assert "deploy/test_image.sh --ci" in (ROOT / ".ci" / "run").read_text()
    assert "--ci) CI=1" in text and 'echo "SKIP: ' in text
    # every check the issue asks for has its PASS line, and the answers come from the README
    for check in (
        "ready (/readyz 200)",
        "REST: the README's seeded request",
        "gRPC (",
        "the server runs as uid",
        "HEALTHCHECK on /healthz",
        "container healthy",
        "read-only root",
        "SIGTERM: exit code 0",
        "image size",
    ):
        assert f'pass "{check}' in text, check
    assert 'open("README.md")' in text and "--require-hashes" in text
    # nothing of this machine: pip's find-links folder is discovered at run time
    for sh in (script, DEPLOY / "base_image.sh", DEPLOY / "Dockerfile"):
        assert not re.search(r"/opt/(?!venv)|/root/|/work/", sh.read_text()), sh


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


def test_readme_and_operations_report_the_image_built_here() -> None:
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert "has not been built here" not in readme
    assert "deploy/test_image.sh" in readme
    ops = (ROOT / "docs" / "operations.md").read_text()
    section = ops[ops.index("## The image, built and tried") :]
    for line in (
        "PASS: image size",
        "PASS: ready (/readyz 200)",
        "PASS: gRPC",
        "PASS: the server runs as uid 10001",
        "PASS: SIGTERM: exit code 0",
        "wall time of this script",
    ):
        assert line in section, line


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
