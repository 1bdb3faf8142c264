"""The web app served on a free local port in a subprocess, driven through its API with
``gradio_client``: the explorer's controls, a bad upload, the stream player, four clients at
once."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from PIL import Image

from geomprompt.routing.stream import draw_conditions
from test_app_support import app_url

pytest.importorskip("gradio_client", reason="the [app] extra: pip install -e '.[app]'")

#: ``/explore`` outputs: 4 depth panels, 4 segmentations, verdict, latency, status, summary.
DEPTHS, SEGS = slice(0, 4), slice(4, 8)


@pytest.fixture(scope="module")
def url(tmp_path_factory):
    return app_url(tmp_path_factory.getbasetemp())


def _client(url):
    from gradio_client import Client

    # a client that waits as a browser does: joining the queue is one POST, which httpx gives 5 s
    # by default, and on a loaded machine (2 cores, four clients' frames) the app answers later
    return Client(url, verbose=False, httpx_kwargs={"timeout": 120})


def _explore(client, corruption, severity, frame="0: 0002", colour=None):
    from gradio_client import handle_file

    colour = None if colour is None else handle_file(str(colour))
    source = "test frame" if colour is None else "upload"
    return client.predict(source, frame, colour, None, corruption, severity, api_name="/explore")


def _pixels(path):
    return np.asarray(Image.open(path).convert("RGB"))


def test_api_controls_change_what_they_should(url):
    client = _client(url)
    clean = _explore(client, "hole", 0.0)
    also_clean = _explore(client, "noise", 0.0)
    broken = _explore(client, "hole", 0.9)
    missing = _explore(client, "missing", 0.5)
    other = _explore(client, "hole", 0.9, frame="1: 0003")
    px = lambda out, i: _pixels(out[i])  # noqa: E731
    # severity 0: the corrupted depth is the sensor's and so is its segmentation
    assert np.array_equal(px(clean, 0), px(clean, 1))
    assert np.array_equal(px(clean, 4), px(also_clean, 4))
    assert not np.array_equal(px(broken, 1), px(clean, 1))
    assert not np.array_equal(px(broken, 4), px(clean, 4))
    assert np.array_equal(px(broken, 6), px(clean, 6))  # GeomPrompt reads no depth
    # missing: auto takes GeomPrompt
    assert missing[-1]["route"] == "geomprompt" and missing[-1]["verdict"] == "missing"
    assert np.array_equal(px(missing, 7), px(missing, 6))
    assert not np.array_equal(px(missing, 4), px(missing, 6))
    assert all(not np.array_equal(px(other, i), px(broken, i)) for i in range(8))
    assert "Route chosen" in broken[8] and "**total**" in broken[9] and broken[10] == ""
    assert broken[-1]["miou"]["sensor"] is not None


def test_api_bad_upload_is_a_message(url, tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    out = _explore(_client(url), "noise", 0.5, colour=text)
    assert all(o is None for o in out[:8])
    assert "is not an image" in out[10] and "is not an image" in out[-1]["error"]


def test_api_stream_frames(url):
    client = _client(url)
    out = client.predict(3, api_name="/stream_frame")
    summary = out[-1]
    assert summary["index"] == 3 and summary["frames"] == 6
    assert [r is not None for r in summary["routes"]] == [True] * 4 + [False] * 2
    assert set(summary["running_miou"]) == {
        "always-sensor", "always-recovery", "always-geomprompt", "auto"
    }  # fmt: skip
    # the stream of --burst 3 (served so by test_app_support.app_url), frame by frame
    c = draw_conditions(6, 0, 3.0)[3]
    said = f"depth {c.kind}" if c.kind in ("clean", "missing") else f"{c.kind} at severity"
    assert "Frame 4 of 6" in out[2] and said in out[2], out[2]
    if c.kind not in ("clean", "missing"):
        assert f"{c.kind} at severity {c.severity:.2f}" in out[2], out[2]
    nxt = client.predict(3, api_name="/stream_tick")  # what the play timer calls
    assert nxt[0] == 4 and nxt[-2]["index"] == 4


def test_four_clients_at_once_are_all_answered(url):
    errors, answered = [], []

    def run(k):
        try:
            client = _client(url)
            for j in range(2):
                out = _explore(client, ("noise", "hole", "dropout", "missing")[(k + j) % 4], 0.6)
                assert out[-1].get("route") in ("sensor", "recovery", "geomprompt"), out[-1]
                answered.append(1)
            answered.append(client.predict(k, api_name="/stream_frame")[-1]["index"] == k)
        except Exception as err:  # noqa: BLE001 - collected, asserted below
            errors.append(repr(err))

    threads = [threading.Thread(target=run, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == [] and sorted(answered) == [1] * 12, errors
