"""The web page /ui (service/ui.py): its files and samples over plain HTTP, that it needs no
API key while /v1/predict still does, and the page itself driven in Debian's headless
chromium (selenium + chromium-driver), which also writes the screenshot docs/ui.png with
CDDM_UI_SCREENSHOT=1."""

from __future__ import annotations

import asyncio
import importlib.util
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from cddm.data.ethucy import FRAME_STEP, SCENES, read_recording, resolve_data_root
from cddm.data.windows import OBS_LEN, PRED_LEN
from service.auth import ApiKeys
from service.main import build_plane
from service.rest import asgi_app
from service.ui import MAX_SAMPLE_AGENTS, SAMPLES_PER_SCENE, build_samples
from tests.service.conftest import settings_for, start_process
from tests.service.test_rest import SCENE

KEY = "ui-test-key-0123456789"
REPO = Path(__file__).resolve().parents[2]
SVG_NS = "http://www.w3.org/2000/svg"


def _real_root() -> Path | None:
    root = resolve_data_root(None)
    return root if (root / "eth" / "test").is_dir() else None


def _app(registry: Path, data_root: Path, monkeypatch: pytest.MonkeyPatch, **kw: Any) -> Any:
    monkeypatch.setenv("CDDM_DATA_ROOT", str(data_root))
    plane = build_plane(settings_for(registry, **kw))
    plane.store.load_all(warmup=False)
    keys = ApiKeys([KEY]) if kw.get("api_keys") else None
    return asgi_app(plane, max_body_bytes=1 << 20, keys=keys)


def _get(app: Any, *calls: tuple[str, str, dict[str, Any]]) -> list[httpx.Response]:
    async def go() -> list[httpx.Response]:
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://t", timeout=30
        ) as c:
            return [await c.request(m, u, **kw) for m, u, kw in calls]

    return asyncio.run(go())


# ---------- plain HTTP ----------


def test_the_page_and_its_files_are_served_with_nothing_external(
    tiny_registry: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    app = _app(tiny_registry, tmp_path / "no-data", monkeypatch)
    root, page, js, css, other = _get(
        app,
        ("GET", "/ui", {}),
        ("GET", "/ui/", {}),
        ("GET", "/ui/app.js", {}),
        ("GET", "/ui/style.css", {}),
        ("GET", "/ui/secrets.txt", {}),
    )
    assert root.status_code == 308 and root.headers["location"] == "ui/"
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert js.status_code == 200 and "javascript" in js.headers["content-type"]
    assert css.status_code == 200 and css.headers["content-type"].startswith("text/css")
    assert other.status_code == 404
    # relative links only (they resolve under /ui/, the API calls to the same origin)
    assert 'src="app.js"' in page.text and 'href="style.css"' in page.text
    assert 'fetch("../v1/predict"' in js.text and 'fetch("../v1/models"' in js.text
    for r in (page, js, css):
        assert "default-src 'none'" in r.headers["content-security-policy"]
        # no CDN, no font or script from anywhere else: the only URL is the SVG namespace
        assert re.findall(r"https?://[^\s\"'`]+", r.text.replace(SVG_NS, "")) == []
        assert "<script>" not in r.text and "@import" not in r.text


def test_the_page_needs_no_key_but_predict_and_models_still_do(
    tiny_registry: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    app = _app(tiny_registry, tmp_path / "no-data", monkeypatch, api_keys=KEY)
    auth = {"headers": {"Authorization": f"Bearer {KEY}"}}
    out = _get(
        app,
        ("GET", "/ui", {}),
        ("GET", "/ui/", {}),
        ("GET", "/ui/app.js", {}),
        ("GET", "/ui/style.css", {}),
        ("GET", "/ui/samples.json", {}),
        ("POST", "/v1/predict", {"json": {"agents": SCENE}}),
        ("GET", "/v1/models", {}),
        ("GET", "/uix", {}),  # not under /ui/: closed like any other path
        ("POST", "/v1/predict", {"json": {"agents": SCENE}, **auth}),
    )
    assert [r.status_code for r in out] == [308, 200, 200, 200, 200, 401, 401, 401, 200]
    assert out[5].json()["error"]["field"] == "Authorization"
    # a path under /ui/ never reaches the API, however it is spelt
    scope_paths = ["/ui/../v1/models", "/ui/%2e%2e/v1/models", "/ui//v1/models"]
    for path in scope_paths:
        status = _raw_get(app, path)
        assert status == 404, (path, status)


def _raw_get(app: Any, path: str) -> int:
    """The status of a GET whose ASGI path is ``path`` exactly (clients normalise dots)."""
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(msg: dict[str, Any]) -> None:
        sent.append(msg)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "GET",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(b"host", b"t")],
        "client": ("127.0.0.1", 1),
        "server": ("t", 80),
    }
    asyncio.run(app(scope, receive, send))
    return int(next(m["status"] for m in sent if m["type"] == "http.response.start"))


def test_the_page_can_be_switched_off(
    tiny_registry: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    app = _app(tiny_registry, tmp_path / "no-data", monkeypatch, ui=False)
    statuses = [
        r.status_code for r in _get(app, *(("GET", u, {}) for u in ("/ui/", "/ui/samples.json")))
    ]
    assert statuses == [404, 404]


def test_without_data_the_samples_are_synthetic_labelled_and_servable(
    tiny_registry: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    app = _app(tiny_registry, tmp_path / "no-data", monkeypatch)
    (r,) = _get(app, ("GET", "/ui/samples.json", {}))
    doc = r.json()
    assert r.status_code == 200 and doc["source"] == "synthetic"
    assert "synthetic" in doc["note"] and "CDDM_DATA_ROOT" in doc["note"]
    assert doc["default_model"] == "ped" and doc["max_samples"] == 256
    assert (doc["dt"], doc["history"], doc["horizon"]) == (0.4, OBS_LEN, PRED_LEN)
    assert len(doc["samples"]) >= 3
    for s in doc["samples"]:
        assert s["synthetic"] is True and s["label"].startswith("synthetic")
        for a in s["agents"]:
            assert 2 <= len(a["history"]) <= OBS_LEN and len(a["future"]) == PRED_LEN
    assert doc["samples"] == build_samples(tmp_path / "no-data")["samples"]  # deterministic
    # each is a request the service takes as it is, with a prediction for every agent
    calls = [
        ("POST", "/v1/predict", {"json": {"agents": _request_agents(s), "num_samples": 3}})
        for s in doc["samples"]
    ]
    for s, res in zip(doc["samples"], _get(app, *calls), strict=True):
        assert res.status_code == 200, res.text
        assert [p["id"] for p in res.json()["predictions"]] == [a["id"] for a in s["agents"]]


def _request_agents(sample: dict[str, Any]) -> list[dict[str, Any]]:
    return [{"id": a["id"], "history": a["history"]} for a in sample["agents"]]


def test_samples_are_test_frames_of_the_data_root_with_every_agent_present(
    synthetic_root: Path,
) -> None:
    """Built from a data root (the synthetic one of tests/conftest.py): each sample is one
    frame of the eth test split, with every agent that is there with a previous step, its
    history and future exactly the file's rows."""
    doc = build_samples(synthetic_root)
    assert doc["source"] == "eth_ucy"
    samples = doc["samples"]
    assert 1 <= len(samples) <= SAMPLES_PER_SCENE
    recs = {
        p.stem: read_recording(p) for p in sorted((synthetic_root / "eth" / "test").glob("*.txt"))
    }
    for s in samples:
        assert (s["scene"], s["split"], s["synthetic"]) == ("eth", "test", False)
        rec = recs[s["recording"]]
        at: dict[tuple[int, str], tuple[float, float]] = {
            (int(f), str(p)): (round(x, 3), round(y, 3))
            for f, p, (x, y) in zip(rec.frames, rec.ped_ids, rec.xy.tolist(), strict=True)
        }
        step = s["frame"] // FRAME_STEP
        expected = sorted(
            (p for f, p in at if f == step and (step - 1, p) in at), key=lambda p: int(p)
        )
        assert [a["id"] for a in s["agents"]] == expected
        assert 2 <= len(s["agents"]) <= MAX_SAMPLE_AGENTS
        full = 0
        for a in s["agents"]:
            hist = [
                at[(step - len(a["history"]) + 1 + k, a["id"])] for k in range(len(a["history"]))
            ]
            assert [tuple(p) for p in a["history"]] == hist
            fut = [at[(step + 1 + k, a["id"])] for k in range(len(a["future"]))]
            assert [tuple(p) for p in a["future"]] == fut
            # the runs are as long as the data allows (up to the window)
            assert len(a["history"]) == OBS_LEN or (step - len(a["history"]), a["id"]) not in at
            assert len(a["future"]) == PRED_LEN or (step + len(a["future"]) + 1, a["id"]) not in at
            full += len(a["history"]) == OBS_LEN and len(a["future"]) == PRED_LEN
        assert full >= 1


@pytest.mark.data
def test_real_samples_cover_the_five_test_scenes() -> None:
    root = _real_root()
    if root is None:
        pytest.skip("ETH-UCY data root not found; set CDDM_DATA_ROOT to run")
    doc = build_samples(root)
    assert doc["source"] == "eth_ucy"
    by_scene: dict[str, int] = {}
    for s in doc["samples"]:
        assert s["split"] == "test" and not s["synthetic"]
        assert 2 <= len(s["agents"]) <= MAX_SAMPLE_AGENTS
        by_scene[s["scene"]] = by_scene.get(s["scene"], 0) + 1
    assert by_scene == dict.fromkeys(SCENES, SAMPLES_PER_SCENE)


# ---------- the page in a browser ----------


def _chromium() -> tuple[str, str]:
    if importlib.util.find_spec("selenium") is None:
        pytest.skip("selenium is not installed (the dev extra has it)")
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if browser is None or driver is None:
        pytest.skip("Debian's chromium and chromium-driver are needed (apt-get install them)")
    return browser, driver


@pytest.fixture
def driver() -> Iterator[Any]:
    browser, chromedriver = _chromium()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for arg in (
        "--headless=new",
        "--no-sandbox",  # root in CI containers
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--window-size=1440,960",
        "--hide-scrollbars",
        "--force-device-scale-factor=1",
    ):
        opts.add_argument(arg)
    drv = webdriver.Chrome(service=Service(executable_path=chromedriver), options=opts)
    drv.set_page_load_timeout(60)
    # a 1440 x 900 viewport whatever the window's decorations (the screenshot's size)
    drv.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": 1440, "height": 900, "deviceScaleFactor": 1, "mobile": False},
    )
    try:
        yield drv
    finally:
        drv.quit()


@pytest.mark.parametrize("source", ["synthetic", pytest.param("eth_ucy", marks=pytest.mark.data)])
def test_the_page_draws_a_prediction_and_shows_errors(
    source: str, driver: Any, tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import Select, WebDriverWait

    real = _real_root()
    if source == "eth_ucy" and real is None:
        pytest.skip("ETH-UCY data root not found; set CDDM_DATA_ROOT to run")
    data_root = real if source == "eth_ucy" else tmp_path / "no-data"
    env = {"CDDM_API_KEYS": KEY, "CDDM_DATA_ROOT": str(data_root), "CDDM_TORCH_THREADS": "1"}
    proc, url = start_process(env)  # the shipped registry/
    try:
        auth = {"Authorization": f"Bearer {KEY}"}
        models = httpx.get(f"{url}/v1/models", headers=auth, timeout=30).json()["models"]
        doc = httpx.get(f"{url}/ui/samples.json", timeout=30).json()
        assert doc["source"] == source
        model = next(m for m in models if m["name"] == doc["default_model"])
        wait = WebDriverWait(driver, 60)
        find = driver.find_element

        driver.get(f"{url}/ui")
        wait.until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-ready"))
        assert driver.current_url == f"{url}/ui/"
        # no key yet: /v1/models is refused and the page says so, naming the field
        assert find(By.ID, "error").is_displayed()
        assert find(By.ID, "error-code").text == "unauthenticated"
        assert find(By.ID, "error-field").text == "Authorization"
        options = Select(find(By.ID, "sample")).options
        assert [o.text for o in options] == [s["label"] for s in doc["samples"]]

        # the key, then the model's servable step counts to choose from
        find(By.ID, "key").send_keys(KEY, Keys.TAB)
        wait.until(lambda d: Select(d.find_element(By.ID, "steps")).options)
        assert not find(By.ID, "error").is_displayed()
        steps_options = [o.get_attribute("value") for o in Select(find(By.ID, "steps")).options]
        assert steps_options == [
            str(s["steps"]) for s in sorted(model["servable"], key=lambda s: s["steps"])
        ]
        steps = min(s["steps"] for s in model["servable"])
        version = next(s["version"] for s in model["servable"] if s["steps"] == steps)

        # the sample with the most agents that have a true future, N = 6, Enter
        index = max(
            range(len(doc["samples"])),
            key=lambda i: (sum(bool(a["future"]) for a in doc["samples"][i]["agents"]), -i),
        )
        sample = doc["samples"][index]
        Select(find(By.ID, "sample")).select_by_value(str(index))
        Select(find(By.ID, "steps")).select_by_value(str(steps))
        n = 6
        field = find(By.ID, "num-samples")
        field.clear()
        field.send_keys(str(n), Keys.ENTER)
        wait.until(
            lambda d: (
                d.find_element(By.ID, "answered-n").text == str(n)
                and d.find_element(By.ID, "answered-steps").text == str(steps)
            )
        )
        agents = sample["agents"]
        plot = find(By.ID, "plot")
        assert plot.get_attribute("data-targets") == str(len(agents))
        assert len(plot.find_elements(By.CSS_SELECTOR, "path.sample")) == len(agents) * n
        assert len(plot.find_elements(By.CSS_SELECTOR, "path.history")) == len(agents)
        truths = sum(bool(a["future"]) for a in agents)
        assert truths > 0
        assert len(plot.find_elements(By.CSS_SELECTOR, "path.truth")) == truths
        assert re.fullmatch(r"\d+\.\d ms", find(By.ID, "latency").text)
        assert find(By.ID, "version").text == version
        assert find(By.ID, "answered-model").text == model["name"]
        assert len(plot.find_elements(By.CSS_SELECTOR, "text.tick")) > 4  # the metric grid
        if source == "synthetic":
            assert "synthetic" in find(By.ID, "source").text
        # the layer switch hides the samples (and only them)
        find(By.ID, "show-samples").click()
        assert plot.find_elements(By.CSS_SELECTOR, "path.sample") == []
        find(By.ID, "show-samples").click()
        assert len(plot.find_elements(By.CSS_SELECTOR, "path.sample")) == len(agents) * n

        driver.execute_script("window.scrollTo(0, 0); document.activeElement.blur();")
        shot = tmp_path / "ui.png"
        assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
        # the README's picture, when asked (CDDM_UI_SCREENSHOT=1): the real-data one where
        # the data is at hand; a plain test run leaves the tree as it was
        if os.environ.get("CDDM_UI_SCREENSHOT") and (source == "eth_ucy" or real is None):
            shutil.copyfile(shot, REPO / "docs" / "ui.png")

        # a bad pasted request: the server's message and its field
        find(By.CSS_SELECTOR, "#paste summary").click()
        box = find(By.ID, "request")
        box.clear()
        box.send_keys('{"agents": [{"id": "a", "history": [[0.5, 1.0]]}], "num_samples": 4}')
        find(By.ID, "send-pasted").click()
        wait.until(lambda d: d.find_element(By.ID, "error").is_displayed())
        assert find(By.ID, "error-code").text == "invalid_argument"
        assert find(By.ID, "error-field").text == "agents[0].history"
        assert "agents[0].history" in find(By.ID, "error-message").text
        assert plot.find_elements(By.CSS_SELECTOR, "path.sample") == []
        assert find(By.ID, "version").text == "–"
        # and a pasted request that is no JSON at all: the server's answer is shown too
        box.clear()
        box.send_keys('{"agents": [', Keys.CONTROL, Keys.ENTER)
        wait.until(lambda d: d.find_element(By.ID, "error-message").text != "")
        wait.until(lambda d: "agents[0]" not in d.find_element(By.ID, "error-message").text)
        assert find(By.ID, "error-code").text == "invalid_argument"
        # a good pasted request draws again (pasted: no true future)
        box.clear()
        good = (
            '{"agents": [{"id": "p", "history": [[0, 0], [0.4, 0], [0.8, 0.1]]}], "num_samples": 3}'
        )
        box.send_keys(good, Keys.CONTROL, Keys.ENTER)
        wait.until(lambda d: d.find_element(By.ID, "answered-n").text == "3")
        assert not find(By.ID, "error").is_displayed()
        assert len(plot.find_elements(By.CSS_SELECTOR, "path.sample")) == 3
        assert plot.find_elements(By.CSS_SELECTOR, "path.truth") == []
        logs = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        # the only console errors are the refused calls the test made on purpose
        assert all("401" in e["message"] or "422" in e["message"] for e in logs), logs
    finally:
        proc.kill()
        proc.wait(10)


def test_samples_survive_a_request_cancelled_while_they_build() -> None:
    import asyncio
    import threading

    from service.ui import _Samples

    release = threading.Event()

    def build() -> dict:
        release.wait(5)
        return {"source": "test", "samples": []}

    samples = _Samples(build, {"default_model": "ped"})

    async def run() -> bytes:
        first = asyncio.create_task(samples.body())
        await asyncio.sleep(0.05)
        first.cancel()  # the first caller goes away while the samples build
        with contextlib.suppress(asyncio.CancelledError):
            await first
        release.set()
        return await asyncio.wait_for(samples.body(), 5)

    import contextlib

    body = asyncio.run(run())
    assert b'"source":"test"' in body and b'"default_model":"ped"' in body
