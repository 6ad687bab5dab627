"""Optional API-key authentication on both protocols, and the switches for the docs
and gRPC reflection."""

from __future__ import annotations

import ssl
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service.auth import ApiKeys, presented_key
from service.proto import load
from service.settings import Settings
from tests.service.conftest import LiveService, settings_for
from tests.service.test_grpc import agents
from tests.service.test_rest import SCENE

pb2, pb2_grpc = load()
KEY, OTHER = "k" * 24, "second-key-0123456789"


@pytest.fixture(scope="module")
def locked(tiny_registry: Path) -> Iterator[LiveService]:
    svc = LiveService(
        settings_for(tiny_registry, api_keys=f"{KEY}, {OTHER}", docs=False, grpc_reflection=False)
    )
    svc.wait_ready()
    yield svc
    svc.stop()


def test_rest_needs_a_key_for_predict_and_models(locked: LiveService) -> None:
    url = f"http://127.0.0.1:{locked.running.http_port}"
    with httpx.Client(base_url=url, timeout=30) as c:
        body = {"agents": SCENE, "num_samples": 2}
        for headers in ({}, {"Authorization": "Bearer nope"}, {"X-API-Key": KEY[:-1]}):
            r = c.post("/v1/predict", json=body, headers=headers)
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
            assert r.json()["error"]["code"] == "unauthenticated"
        assert c.get("/v1/models").status_code == 401
        ok = c.post("/v1/predict", json=body, headers={"Authorization": f"Bearer {KEY}"})
        assert ok.status_code == 200 and ok.json()["predictions"]
        assert c.post("/v1/predict", json=body, headers={"X-API-Key": OTHER}).status_code == 200
        assert c.get("/v1/models", headers={"X-API-Key": KEY}).status_code == 200
        # probes and metrics stay open; the docs are switched off
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        metrics = c.get("/metrics")
        assert metrics.status_code == 200
        assert 'code="unauthenticated"' in metrics.text
        assert c.get("/docs").status_code == 404 and c.get("/openapi.json").status_code == 404


def test_grpc_needs_a_key_and_reflection_can_be_off(locked: LiveService) -> None:
    with grpc.insecure_channel(f"127.0.0.1:{locked.running.grpc_port}") as ch:
        stub = pb2_grpc.TrajectoryPredictorStub(ch)
        req = pb2.PredictRequest(agents=agents(), num_samples=2)
        for md in ((), (("authorization", "Bearer nope"),)):
            with pytest.raises(grpc.RpcError) as info:
                stub.Predict(req, timeout=30, metadata=md)
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError):
            stub.ListModels(pb2.ListModelsRequest(), timeout=30)
        got = stub.Predict(req, timeout=30, metadata=(("authorization", f"Bearer {KEY}"),))
        assert got.predictions
        assert stub.Predict(req, timeout=30, metadata=(("x-api-key", OTHER),)).predictions
        health = health_pb2_grpc.HealthStub(ch)
        assert health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10).status == (
            health_pb2.HealthCheckResponse.SERVING
        )
        refl = reflection_pb2_grpc.ServerReflectionStub(ch)
        with pytest.raises(grpc.RpcError) as info:
            list(
                refl.ServerReflectionInfo(
                    iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=10
                )
            )
        assert info.value.code() == grpc.StatusCode.UNIMPLEMENTED


def test_keys_from_a_file_and_bad_configurations(tmp_path: Path) -> None:
    f = tmp_path / "keys"
    f.write_text(f"# operators\n{KEY}\n\n  {OTHER}  \n")
    keys = ApiKeys.from_settings(Settings(registry="x", api_keys_file=str(f)))
    assert keys is not None and keys.accepts(KEY) and keys.accepts(OTHER.encode())
    assert not keys.accepts(None) and not keys.accepts("") and not keys.accepts(KEY + "x")
    assert ApiKeys.from_settings(Settings(registry="x")) is None  # off by default
    with pytest.raises(ValueError, match="No such file"):
        ApiKeys.from_settings(Settings(registry="x", api_keys_file=str(tmp_path / "none")))
    (tmp_path / "empty").write_text("# nothing yet\n")
    with pytest.raises(ValueError, match="holds no key"):
        ApiKeys.from_settings(Settings(registry="x", api_keys_file=str(tmp_path / "empty")))
    with pytest.raises(ValueError, match="at least 16"):
        ApiKeys(["short"])
    assert presented_key([(b"authorization", b"Bearer  abc ")]) == b"abc"
    assert presented_key([(b"authorization", b"Basic abc")]) is None
    assert presented_key([("x-api-key", "abc")]) == b"abc"


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )  # fmt: skip
    return cert, key


def test_https_and_grpc_tls_from_certificate_files(tiny_registry: Path, tmp_path: Path) -> None:
    cert, key = _self_signed(tmp_path)
    svc = LiveService(settings_for(tiny_registry, tls_cert_file=str(cert), tls_key_file=str(key)))
    try:
        svc.wait_ready()
        url = f"https://127.0.0.1:{svc.running.http_port}"
        trust = ssl.create_default_context(cafile=str(cert))
        with httpx.Client(base_url=url, verify=trust, timeout=30) as c:
            r = c.post("/v1/predict", json={"agents": SCENE, "num_samples": 2})
            assert r.status_code == 200 and r.json()["predictions"]
        with pytest.raises(httpx.HTTPError):  # plain HTTP is not answered
            httpx.get(f"http://127.0.0.1:{svc.running.http_port}/healthz", timeout=5)
        creds = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        with grpc.secure_channel(f"127.0.0.1:{svc.running.grpc_port}", creds) as ch:
            got = pb2_grpc.TrajectoryPredictorStub(ch).Predict(
                pb2.PredictRequest(agents=agents(), num_samples=2), timeout=30
            )
            assert got.predictions
    finally:
        svc.stop()
    with pytest.raises(ValueError, match="go together"):
        Settings(registry="x", tls_cert_file=str(cert))
    with pytest.raises(ValueError, match="is not a file"):
        Settings(registry="x", tls_cert_file=str(cert), tls_key_file=str(tmp_path / "nope"))
