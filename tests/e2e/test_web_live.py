"""The operator's page in a real headless Chromium against the live cell.

`cell sim run` (world, device peers, camera frames) + `cell run --sim` (calibrated in the
simulator first), the page opened by Debian's ``chromium`` through ``chromedriver`` (Selenium).
It checks what the technician at the cell sees and does: a camera picture with the detections
drawn on it that changes, Start turning the state to run, an out-of-range force refused with its
line, a valid edit applied; and that /metrics parses with the Prometheus client's own parser.
Screenshots go to ``$CELL_ARTIFACTS`` (default ``test-artifacts/``).
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

from cell.service.client import ApiClient

from live_cell import ROOT, start_sim, write_live_config
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
TOKEN = "web-operator-token-42"

if CHROMIUM is None or DRIVER is None:
    pytest.skip("Debian's chromium and chromium-driver are not installed (.ci/run installs them: "
                "apt-get install chromium chromium-driver)", allow_module_level=True)
webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is in the test extra: pip install '.[test]'")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred: Callable[[], Any], timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        try:
            last = pred()
        except Exception as e:  # noqa: BLE001 - not there yet
            last = e
        else:
            if last:
                return last
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what} (last: {last!r})")


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("web")
    sim, addr = start_sim()
    run = None
    try:
        (tmp / "web.token").write_text(TOKEN + "\n")
        port = _free_port()
        write_live_config(tmp, addr, web_port=port, token_file=tmp / "web.token")
        sock = tmp / "cell.sock"
        run = subprocess.Popen([sys.executable, "-m", "cell.cli.main", "run", "--sim", "--config", str(tmp / "cell.yaml")],
                               stdout=subprocess.DEVNULL, stderr=open(tmp / "run.log", "w"), cwd=tmp)
        client = ApiClient(str(sock), timeout=2.0)

        def up() -> bool:
            st = client.call("status")
            return all(d["health"] == "ok" for k, d in st["devices"].items() if k != "safety")
        _wait(up, 60.0, "the cell's devices and camera")
        yield {"url": f"http://127.0.0.1:{port}/", "client": client, "tmp": tmp, "run": run}
    finally:
        for p in (run, sim):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (run, sim):
            if p is not None:
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1500,1100"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(DRIVER), options=opts)
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()


def _artifacts() -> Path:
    d = Path(os.environ.get("CELL_ARTIFACTS", ROOT / "test-artifacts"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _canvas_png(browser: Any) -> bytes:
    import base64

    data = browser.execute_script("return document.getElementById('camera').toDataURL('image/png')")
    return base64.b64decode(data.split(",", 1)[1])


def test_the_page_shows_the_camera_starts_the_cell_and_edits_recipes(live: dict[str, Any], browser: Any) -> None:
    from selenium.webdriver.common.by import By

    out = _artifacts()
    browser.get(live["url"])
    q = lambda sel: browser.find_element(By.CSS_SELECTOR, sel)  # noqa: E731

    # a camera picture, before anything moves
    _wait(lambda: re.match(r"frame \d+", q("#camera-caption").text), 60.0, "a camera picture")
    assert q("#state").text == "idle"
    browser.save_screenshot(str(out / "web-live-idle.png"))

    # Start is off before the operator logs in, then turns the state to run
    assert not q("#start").is_enabled()
    q("#login-token").send_keys(TOKEN)
    q("#login").click()
    _wait(lambda: q("#start").is_enabled(), 10.0, "the operator's buttons")
    q("#start").click()
    _wait(lambda: q("#state").text == "run", 20.0, "the state to change to run")
    assert live["client"].call("status")["state"] == "run"

    # detections drawn on the picture, the cell's tracked targets marked on them, and it changes
    def caption() -> tuple[int, int, int]:
        m = re.match(r"frame (\d+) · (\d+) detections.* · (\d+) tracked targets in view", q("#camera-caption").text)
        return int(m.group(1)), int(m.group(2)), int(m.group(3))
    seq1 = _wait(lambda: (lambda c: c if c[1] > 0 and c[2] > 0 else None)(caption()), 60.0,
                 "detections and tracked targets on the camera picture")[0]
    png1 = _canvas_png(browser)
    browser.save_screenshot(str(out / "web-live-run.png"))
    _wait(lambda: caption()[0] != seq1, 20.0, "the next camera picture")
    png2 = _canvas_png(browser)
    assert png1 != png2  # the belt moves: a new picture
    import cv2
    import numpy as np

    for png in (png1, png2):
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        # the boxes of what the cell took are drawn in #56b4e9 (sky blue); a belt photo has none of it
        sky = np.all(np.abs(img.astype(int) - (0xE9, 0xB4, 0x56)) <= 12, axis=2)
        assert sky.sum() > 50, "no detection box drawn on the camera picture"
    assert live["client"].call("status")["targets"] > 0

    # a recipe edit with an out-of-range force is refused, its line shown
    q("button[data-tab='recipes']").click()
    _wait(lambda: len(browser.find_elements(By.CSS_SELECTOR, "#recipe-file option")) > 0, 10.0, "the recipes")
    from selenium.webdriver.support.ui import Select

    Select(q("#recipe-file")).select_by_visible_text("fruit.yaml")
    path = live["tmp"] / "recipes" / "fruit.yaml"
    before = path.read_text()
    bad = before.replace("force_n: 8", "force_n: 800")
    line = 1 + bad[: bad.index("force_n: 800")].count("\n")
    browser.execute_script("const t = document.getElementById('recipe-text'); t.value = arguments[0];"
                           "t.dispatchEvent(new Event('input'));", bad)
    q("#recipe-save").click()
    problem = _wait(lambda: q("#recipe-problems li.bad"), 10.0, "the refusal")
    assert f"fruit.yaml line {line}" in problem.text and "force_n" in problem.text, problem.text
    assert q("#recipe-lines .badline").text.strip() == str(line)  # the line is marked beside the text
    assert path.read_text() == before  # nothing saved
    browser.save_screenshot(str(out / "web-recipe-refused.png"))

    # a valid edit is saved and applied
    good = before.replace("force_n: 8", "force_n: 9")
    browser.execute_script("const t = document.getElementById('recipe-text'); t.value = arguments[0];"
                           "t.dispatchEvent(new Event('input'));", good)
    q("#recipe-save").click()
    _wait(lambda: "applied at the next pick boundary" in q("#recipe-status").text, 15.0, "the save")
    assert path.read_text() == good
    st = _wait(lambda: (live["client"].call("status").get("recipes_reload") or {}).get("ok"), 10.0, "the reload")
    assert st is True
    browser.save_screenshot(str(out / "web-recipe-applied.png"))

    # statistics: the charts of the same standard as the report
    q("button[data-tab='statistics']").click()
    _wait(lambda: len(browser.find_elements(By.CSS_SELECTOR, "#charts figure svg")) == 3, 15.0, "three charts")
    browser.save_screenshot(str(out / "web-statistics.png"))
    q("button[data-tab='live']").click()


def test_metrics_parse_with_the_prometheus_parser(live: dict[str, Any]) -> None:
    from prometheus_client.parser import text_string_to_metric_families

    def scrape() -> dict[str, Any]:
        with urllib.request.urlopen(live["url"] + "metrics", timeout=10) as r:
            return {f.name: f for f in text_string_to_metric_families(r.read().decode())}
    fams = _wait(lambda: (lambda f: f if f["cell_scan_lateness_seconds"].samples else None)(scrape()), 20.0,
                 "scan histograms")
    lat = {s.labels.get("le"): s.value for s in fams["cell_scan_lateness_seconds"].samples
           if s.name.endswith("_bucket")}
    assert lat["+Inf"] > 100 and list(lat.values()) == sorted(lat.values())  # cumulative buckets
    assert fams["cell_scan_duration_seconds"].type == "histogram"
    assert any(s.value == 1 for s in fams["cell_state"].samples)
    assert {s.labels["device"] for s in fams["cell_device_up"].samples} >= {"robot", "encoder", "vision"}
    # picks by category and result once the cell has sorted something
    client = live["client"]
    if client.call("status")["state"] != "run":
        client.call("start")
    fams = _wait(lambda: (lambda f: f if sum(s.value for s in f["cell_picks"].samples
                                             if s.name == "cell_picks_total") > 0 else None)(scrape()),
                 90.0, "a pick counted")
    labels = {(s.labels["category"], s.labels["result"]) for s in fams["cell_picks"].samples}
    assert labels
