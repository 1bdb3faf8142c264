"""The web app in a real browser: Debian's chromium driven by playwright (its own browser
download is not used). Loads the page, picks a frame, moves the severity slider, plays the
stream, and checks the screenshots: the four segmentation panels are not blank and the sensor's
differs from GeomPrompt's under a severe corruption; the stream's timeline fills as it plays.

``GEOMPROMPT_WRITE_SCREENSHOTS=1`` also writes docs/images/app_explorer.png and app_stream.png
(``GEOMPROMPT_APP_DEMO=DIR`` serves that demo folder for them instead of the tiny one).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from test_app_support import app_url, start_app, stop_app

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
DOCS = Path(__file__).parents[1] / "docs" / "images"

pytestmark = [
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="no chromium: apt-get install chromium"),
]


@pytest.fixture(scope="module")
def url(tmp_path_factory):
    demo = os.environ.get("GEOMPROMPT_APP_DEMO")
    if not demo:
        yield app_url(tmp_path_factory.getbasetemp())
        return
    proc, address = start_app(Path(demo), timeout=300)
    yield address
    stop_app(proc)


@pytest.fixture(scope="module")
def browser():
    sync = pytest.importorskip("playwright.sync_api", reason="pip install playwright")
    with sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def _decode(png: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def _write(name: str, png: bytes) -> None:
    if os.environ.get("GEOMPROMPT_WRITE_SCREENSHOTS") == "1":
        DOCS.mkdir(parents=True, exist_ok=True)
        tmp = DOCS / f".{name}.tmp"
        tmp.write_bytes(png)
        tmp.replace(DOCS / name)


def test_explorer_in_a_browser(url, browser):
    page = browser.new_page(viewport={"width": 1500, "height": 1100})
    page.goto(url, timeout=60_000)
    verdict = page.locator("#explorer-verdict")
    verdict.get_by_text("at severity 0.00").wait_for(timeout=60_000)
    page.locator("#frame-choice input").click()
    option = page.get_by_role("option").nth(2)
    chosen = option.inner_text().strip()
    option.click()
    page.locator("#severity input[type=range]").fill("0.9")
    name = re.escape(chosen.split(": ", 1)[1])
    verdict.get_by_text(re.compile(f"Frame {name}, hole at severity 0.90")).wait_for(timeout=60_000)
    sync = pytest.importorskip("playwright.sync_api")
    status = page.locator("#explorer-status")
    sync.expect(status).not_to_contain_text("being computed", timeout=60_000)  # every route
    page.wait_for_timeout(500)  # the images of that update are drawn
    panels = {r: _decode(page.locator(f"#panel-{r} img").screenshot()) for r in
              ("sensor", "recovery", "geomprompt", "auto")}  # fmt: skip
    for route, shot in panels.items():
        assert shot.std() > 10, f"the {route} panel is blank"
    diff = np.abs(panels["sensor"].astype(int) - panels["geomprompt"]).mean()
    assert diff > 1, "the sensor's and GeomPrompt's segmentations should differ"
    broken = _decode(page.locator("#panel-depth1 img").screenshot())
    sensor = _decode(page.locator("#panel-depth0 img").screenshot())
    assert np.abs(broken.astype(int) - sensor).mean() > 1  # the hole shows
    assert "Route chosen" in verdict.inner_text()
    _write("app_explorer.png", page.screenshot(full_page=True))
    page.close()


def test_stream_player_in_a_browser(url, browser):
    page = browser.new_page(viewport={"width": 1500, "height": 1000})
    page.goto(url, timeout=60_000)
    page.get_by_role("tab", name="Stream player").click()
    miou = page.locator("#stream-miou")
    miou.get_by_text("Frame 1 of").wait_for(timeout=60_000)
    page.locator("#stream-play").click()
    miou.get_by_text(re.compile(r"Frame [3-9]\d* of")).wait_for(timeout=60_000)
    page.locator("#stream-pause").click()
    page.wait_for_timeout(1500)  # the last tick lands
    text = miou.inner_text()
    assert "auto (router)" in text and "GeomPrompt (always)" in text
    timeline = _decode(page.locator("#stream-timeline img").screenshot())
    strip = timeline[: timeline.shape[0] // 3]  # the routes (then the conditions, the key)
    played = (np.abs(strip.astype(int) - 210).max(axis=2) > 30).any(axis=0).mean()
    assert played > 0.2, "the timeline shows the routes of the frames played"
    _write("app_stream.png", page.screenshot(full_page=True))
    page.close()
