"""The Open Inference Protocol (KServe V2) on REST: the real tritonclient.http client
against a running server (binary tensor data by default, JSON on request), the
same seeded answer as /v1, and V2-shaped errors naming the tensor."""

from __future__ import annotations

import asyncio
import json
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import tritonclient.http as tc
from tritonclient.utils import InferenceServerException

from service.main import build_plane
from service.rest import asgi_app
from tests.service.conftest import LiveService, settings_for
from tests.service.test_lifecycle import _slow_plane
from tests.service.test_rest import SCENE

IDS = [a["id"] for a in SCENE]


def _history() -> tuple[np.ndarray, np.ndarray]:
    """SCENE as V2 tensors: FP32 [3, 8, 2] (agent c's 3 points left-padded with NaN,
    which the mask says are missing) and the BOOL mask [3, 8]."""
    hist = np.full((3, 8, 2), np.nan, np.float32)
    mask = np.zeros((3, 8), bool)
    for i, agent in enumerate(SCENE):
        h = np.asarray(agent["history"], np.float32)
        hist[i, 8 - len(h) :] = h
        mask[i, 8 - len(h) :] = True
    return hist, mask


def _v1_agents(hist: np.ndarray, mask: np.ndarray) -> list[dict[str, Any]]:
    """The same agents for /v1: the float32 values written exactly as JSON numbers."""
    return [{"id": IDS[i], "history": hist[i][mask[i]].tolist()} for i in range(len(IDS))]


def _inputs(binary: bool = True, ids: bool = True) -> list[tc.InferInput]:
    hist, mask = _history()
    out = [
        tc.InferInput("history", list(hist.shape), "FP32").set_data_from_numpy(hist, binary),
        tc.InferInput("mask", list(mask.shape), "BOOL").set_data_from_numpy(mask, binary),
    ]
    if ids:
        arr = np.array([s.encode() for s in IDS], dtype=np.object_)
        out.append(tc.InferInput("ids", [3], "BYTES").set_data_from_numpy(arr, binary))
    return out


@pytest.fixture(scope="module")
def base(live: LiveService) -> str:
    return f"127.0.0.1:{live.running.http_port}"


@pytest.fixture(scope="module")
def triton(base: str) -> Iterator[tc.InferenceServerClient]:
    client = tc.InferenceServerClient(base, network_timeout=30.0)
    yield client
    client.close()


@pytest.fixture(scope="module")
def http(base: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=f"http://{base}", timeout=30) as c:
        yield c


def test_health_and_server_metadata(triton: tc.InferenceServerClient) -> None:
    assert triton.is_server_live() and triton.is_server_ready()
    meta = triton.get_server_metadata()
    assert meta["name"] == "cddm" and "binary_tensor_data" in meta["extensions"]


def test_model_metadata_and_ready(triton: tc.InferenceServerClient) -> None:
    meta = triton.get_model_metadata("ped")
    assert meta["name"] == "ped"
    assert meta["versions"] == ["r01-student-k4", "r02-student-k2"]  # the teacher is not served
    inputs = {t["name"]: (t["datatype"], t["shape"]) for t in meta["inputs"]}
    assert inputs["history"] == ("FP32", [-1, -1, 2]) and inputs["mask"] == ("BOOL", [-1, -1])
    assert inputs["ids"] == ("BYTES", [-1]) and set(inputs) >= {"steps", "num_samples", "seed"}
    outputs = {t["name"]: (t["datatype"], t["shape"]) for t in meta["outputs"]}
    assert outputs == {"samples": ("FP32", [-1, -1, 12, 2]), "ids": ("BYTES", [-1])}
    assert meta["parameters"]["history"] == 8 and meta["parameters"]["dt"] == pytest.approx(0.4)
    assert triton.get_model_metadata("ped", "r02-student-k2")["name"] == "ped"
    assert triton.is_model_ready("ped") and triton.is_model_ready("ped", "r01-student-k4")
    assert not triton.is_model_ready("cars")
    assert not triton.is_model_ready("ped", "r02-teacher-k2")  # in the registry, not served
    with pytest.raises(InferenceServerException) as exc:
        triton.get_model_metadata("ped", "r09-student-k1")
    assert exc.value.status() == "404" and "r09-student-k1" in exc.value.message()


def test_binary_infer_equals_v1(triton: tc.InferenceServerClient, http: httpx.Client) -> None:
    """tritonclient's defaults (binary inputs and outputs), seeded: bit for bit /v1's
    answer for the same scene, the masked NaN padding ignored like a short history."""
    res = triton.infer(
        "ped",
        _inputs(),
        request_id="req-1",
        parameters={"steps": 2, "num_samples": 5, "seed": 7},
    )
    samples, ids = res.as_numpy("samples"), res.as_numpy("ids")
    assert samples is not None and ids is not None
    assert samples.dtype == np.float32 and samples.shape == (3, 5, 12, 2)
    assert [i.decode() for i in ids] == IDS
    body = res.get_response()
    assert body["id"] == "req-1" and body["model_version"] == "r02-student-k2"
    assert all("binary_data_size" in o["parameters"] for o in body["outputs"])
    v1 = http.post(
        "/v1/predict",
        json={"agents": _v1_agents(*_history()), "steps": 2, "num_samples": 5, "seed": 7},
    )
    assert v1.status_code == 200, v1.text
    expected = np.array([p["samples"] for p in v1.json()["predictions"]], np.float32)
    assert np.array_equal(samples, expected)
    other = triton.infer("ped", _inputs(), parameters={"steps": 2, "num_samples": 5, "seed": 8})
    assert not np.array_equal(other.as_numpy("samples"), samples)


def test_json_infer_with_scalar_tensors_and_targets(
    triton: tc.InferenceServerClient, http: httpx.Client
) -> None:
    """binary_data=False everywhere; steps / num_samples / seed as integer tensors; one target."""
    inputs = _inputs(binary=False)
    for name, dtype, value in (("steps", "INT32", 4), ("num_samples", "INT64", 3)):
        arr = np.array([value], dtype=np.int32 if dtype == "INT32" else np.int64)
        inputs.append(tc.InferInput(name, [1], dtype).set_data_from_numpy(arr, False))
    inputs.append(tc.InferInput("seed", [1], "INT64").set_data_from_numpy(np.array([11]), False))
    targets = np.array([b"b"], dtype=np.object_)
    inputs.append(tc.InferInput("targets", [1], "BYTES").set_data_from_numpy(targets, False))
    outputs = [tc.InferRequestedOutput(n, binary_data=False) for n in ("samples", "ids")]
    res = triton.infer("ped", inputs, outputs=outputs)
    body = res.get_response()
    assert all("data" in o and "parameters" not in o for o in body["outputs"])
    assert body["model_version"] == "r01-student-k4" and body["parameters"]["steps"] == 4
    samples = res.as_numpy("samples")
    assert samples is not None and samples.shape == (1, 3, 12, 2)
    assert list(res.as_numpy("ids")) == ["b"]  # type: ignore[arg-type]
    v1 = http.post(
        "/v1/predict",
        json={
            "agents": _v1_agents(*_history()),
            "steps": 4,
            "num_samples": 3,
            "seed": 11,
            "targets": ["b"],
        },
    ).json()
    assert np.array_equal(samples[0], np.array(v1["predictions"][0]["samples"], np.float32))


def test_outputs_list_and_version_in_the_url(triton: tc.InferenceServerClient) -> None:
    res = triton.infer(
        "ped",
        _inputs(ids=False),
        model_version="r02-student-k2",
        outputs=[tc.InferRequestedOutput("ids")],
        parameters={"seed": 3, "num_samples": 2},
    )
    assert res.as_numpy("samples") is None  # only what was asked for
    assert [i.decode() for i in res.as_numpy("ids")] == ["0", "1", "2"]  # type: ignore[union-attr]
    assert res.get_response()["model_version"] == "r02-student-k2"
    with pytest.raises(InferenceServerException) as exc:
        triton.infer("ped", _inputs(), model_version="r02-student-k2", parameters={"steps": 4})
    assert exc.value.status() == "400" and "steps" in exc.value.message()
    with pytest.raises(InferenceServerException) as exc:
        triton.infer("ped", _inputs(), model_version="r02-teacher-k2")
    assert exc.value.status() == "404" and "not served" in exc.value.message()


def test_unknown_model_and_bad_tensor_through_tritonclient(
    triton: tc.InferenceServerClient,
) -> None:
    with pytest.raises(InferenceServerException) as exc:
        triton.infer("cars", _inputs())
    assert exc.value.status() == "404" and "cars" in exc.value.message()
    bad = tc.InferInput("histories", [1, 2, 2], "FP32")
    bad.set_data_from_numpy(np.zeros((1, 2, 2), np.float32))
    with pytest.raises(InferenceServerException) as exc:
        triton.infer("ped", [bad])
    assert exc.value.status() == "400" and "histories" in exc.value.message()


def _tensor(name: str, datatype: str, shape: list[int], data: Any) -> dict[str, Any]:
    return {"name": name, "datatype": datatype, "shape": shape, "data": data}


def _walk(n: int) -> list[list[float]]:
    return [[0.4 * k, 0.0] for k in range(n)]


HIST = _tensor("history", "FP32", [2, 8, 2], [_walk(8), [[x, y + 1] for x, y in _walk(8)]])

BAD = [
    # (inputs, extra request fields, the name the message must carry)
    ([_tensor("history", "FP64", [2, 8, 2], HIST["data"])], {}, "history"),
    ([_tensor("history", "FP32", [2, 4, 4], HIST["data"])], {}, "history"),
    ([_tensor("history", "FP32", [2, 8, 2], HIST["data"][:1])], {}, "history"),
    ([_tensor("history", "FP32", [1, 9, 2], [_walk(9)])], {}, "history[0]"),
    ([_tensor("history", "FP32", [1, 2, 2], [[0, 0], ["1", 0]])], {}, "history"),
    ([HIST, _tensor("mask", "BOOL", [2, 7], [True] * 14)], {}, "mask"),
    (
        [HIST, _tensor("mask", "BOOL", [2, 8], [[True] * 8, [True] * 4 + [False] + [True] * 3])],
        {},
        "mask",
    ),
    ([HIST, _tensor("ids", "BYTES", [2], ["a", "a"])], {}, "ids[1]"),
    ([HIST, _tensor("ids", "BYTES", [3], ["a", "b", "c"])], {}, "ids"),
    ([HIST, _tensor("targets", "BYTES", [1], ["zz"])], {}, "targets"),
    ([HIST, _tensor("steps", "INT64", [1], [3])], {}, "steps"),
    ([HIST, _tensor("steps", "FP32", [1], [2.0])], {}, "steps"),
    ([HIST], {"parameters": {"num_samples": 0}}, "num_samples"),
    ([HIST], {"parameters": {"num_samples": 2.5}}, "num_samples"),
    ([HIST], {"parameters": {"seed": -1}}, "seed"),
    ([HIST, _tensor("seed", "INT64", [1], [1])], {"parameters": {"seed": 1}}, "seed"),
    ([HIST], {"outputs": [{"name": "futures"}]}, "futures"),
    ([HIST, HIST], {}, "history"),
    ([_tensor("mask", "BOOL", [1, 2], [True, True])], {}, "history"),
    # zero-size tensors that declare huge dimensions (no data to check them against)
    ([_tensor("history", "FP32", [10**9, 0, 2], [])], {}, "history"),
    ([_tensor("history", "FP32", [0, 2**62, 2], [])], {}, "history"),
    ([_tensor("history", "FP32", [3, 0, 2], [])], {}, "history"),
    ([HIST], {"parameters": {"dt": 10**400}}, "dt"),
    ([HIST], {"parameters": {"dt": "0.4"}}, "dt"),
    ([HIST], {"parameters": {"dt": 0.5}}, "dt"),  # the pedestrian model's is 0.4 s
    ([HIST], {"parameters": {"timeout": 10**400}}, "timeout"),
]


@pytest.mark.parametrize(("inputs", "extra", "name"), BAD)
def test_bad_input_is_400_naming_the_tensor(
    http: httpx.Client, inputs: list[dict[str, Any]], extra: dict[str, Any], name: str
) -> None:
    r = http.post("/v2/models/ped/infer", json={"inputs": inputs, **extra})
    assert r.status_code == 400, r.text
    message = r.json()["error"]
    assert isinstance(message, str) and name in message, message


def test_json_request_without_binary_gives_json_answer(http: httpx.Client) -> None:
    r = http.post(
        "/v2/models/ped/infer",
        json={"id": "j", "inputs": [HIST], "parameters": {"num_samples": 2, "seed": 1}},
    )
    assert r.status_code == 200, r.text
    assert "inference-header-content-length" not in r.headers
    body = r.json()
    assert body["id"] == "j" and [o["name"] for o in body["outputs"]] == ["samples", "ids"]
    samples = body["outputs"][0]
    assert samples["shape"] == [2, 2, 12, 2] and len(samples["data"]) == 2 * 2 * 12 * 2


def _binary_body() -> tuple[bytes, bytes]:
    """A one-agent request in the binary extension: its JSON header and its binary data."""
    hist = np.zeros((1, 2, 2), np.float32)
    hist[0, 1] = [0.4, 0.0]
    raw = hist.tobytes()
    doc = {
        "inputs": [
            {
                "name": "history",
                "datatype": "FP32",
                "shape": [1, 2, 2],
                "parameters": {"binary_data_size": len(raw)},
            }
        ]
    }
    return json.dumps(doc).encode(), raw


def _post_binary(http: httpx.Client, header: str | None, body: bytes) -> httpx.Response:
    headers = {} if header is None else {"Inference-Header-Content-Length": header}
    return http.post("/v2/models/ped/infer", content=body, headers=headers)


@pytest.mark.parametrize(
    ("header", "extra", "said"),
    [
        ("abc", b"", "Inference-Header-Content-Length"),
        ("-5", b"", "Inference-Header-Content-Length"),
        ("99999", b"", "Inference-Header-Content-Length"),
        ("0", b"", "Inference-Header-Content-Length"),
        ("10", b"", "not valid JSON"),  # cuts the JSON header short
        (None, b"", "not valid JSON"),  # binary data without the header
        ("{n}", b"\x00" * 3, "3 bytes of binary data"),  # more data than binary_data_size
    ],
)
def test_malformed_binary_header(
    http: httpx.Client, header: str | None, extra: bytes, said: str
) -> None:
    head, raw = _binary_body()
    r = _post_binary(
        http, header.replace("{n}", str(len(head))) if header else None, head + raw + extra
    )
    assert r.status_code == 400, r.text
    assert said in r.json()["error"]


def test_raw_binary_request_works_and_short_binary_is_refused(http: httpx.Client) -> None:
    head, raw = _binary_body()
    ok = _post_binary(http, str(len(head)), head + raw)
    assert ok.status_code == 200, ok.text
    # no outputs asked for and no binary_data_output: JSON data (the spec's default)
    assert "inference-header-content-length" not in ok.headers
    assert all("data" in o for o in ok.json()["outputs"])
    r = _post_binary(http, str(len(head)), head + raw[:-4])  # 4 bytes short
    assert r.status_code == 400 and "history" in r.json()["error"]
    head2 = json.dumps({**json.loads(head), "parameters": {"binary_data_output": True}}).encode()
    ok = _post_binary(http, str(len(head2)), head2 + raw)
    assert ok.status_code == 200 and ok.headers["content-type"] == "application/octet-stream"
    n = int(ok.headers["inference-header-content-length"])
    answer = json.loads(ok.content[:n])
    sizes = [o["parameters"]["binary_data_size"] for o in answer["outputs"]]
    assert sizes == [1 * 20 * 12 * 2 * 4, 4 + 1]  # samples FP32, ids: one length-prefixed "0"
    assert len(ok.content) == n + sum(sizes)
    assert ok.content[n + sizes[0] :] == struct.pack("<I", 1) + b"0"


def test_unknown_endpoints_and_metrics_label(http: httpx.Client) -> None:
    r = http.get("/v2/models/ped/config")
    assert r.status_code == 404 and "error" in r.json()
    r = http.get("/v2/models/cars")
    assert r.status_code == 404 and "cars" in r.json()["error"]
    text = http.get("/metrics").text
    assert 'cddm_requests_total{code="ok",model="ped",protocol="v2"' in text
    assert 'code="invalid_argument",model="ped",protocol="v2"' in text


def test_not_ready_is_503_and_overload_is_429(tiny_registry: Path) -> None:
    """Through ASGI: before the models load, /v2/health/ready and infer say 503 (with
    Retry-After); a full queue sheds a V2 infer with 429 + Retry-After."""
    loading = asgi_app(build_plane(settings_for(tiny_registry)), max_body_bytes=1 << 20)
    slow = _slow_plane(tiny_registry, 0.3, queue_bound=1, batch_window_ms=0.0)
    busy = asgi_app(slow, max_body_bytes=1 << 20)
    body = {"inputs": [HIST]}

    async def go() -> tuple[httpx.Response, ...]:
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=loading), base_url="http://t"
        ) as c:
            ready, early = (
                await c.get("/v2/health/ready"),
                await c.post("/v2/models/ped/infer", json=body),
            )
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=busy), base_url="http://t", timeout=30
        ) as c:
            first = asyncio.create_task(c.post("/v2/models/ped/infer", json=body))
            await asyncio.sleep(0.05)
            second = asyncio.create_task(c.post("/v2/models/ped/infer", json=body))
            await asyncio.sleep(0.05)
            third = await c.post("/v2/models/ped/infer", json=body)
            return ready, early, await first, await second, third

    ready, early, first, second, third = asyncio.run(go())
    assert ready.status_code == 503 and ready.json() == {"ready": False}
    assert early.status_code == 503 and "Retry-After" in early.headers
    assert isinstance(early.json()["error"], str)
    assert first.status_code == 200 and second.status_code == 200
    assert third.status_code == 429 and third.headers["Retry-After"] == "1"
    assert "queue full" in third.json()["error"]
