"""The web app's logic without a browser: the explorer's routes and cache, the stream player,
each bad input's message, the command's checks (tiny demo folder of tests/test_app_support.py)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from PIL import Image

from geomprompt.app.cli import host_warning
from geomprompt.app.config import AppConfig
from geomprompt.app.explorer import Explorer, Setting
from geomprompt.app.inputs import MAX_SIDE, InputError, dataset_frame, upload_frame
from geomprompt.app.models import demo_sources, load_models
from geomprompt.app.player import StreamPlayer
from geomprompt.app.views import explore_view, stream_view
from geomprompt.cli import main
from geomprompt.routing.policy import miou_of
from test_app_support import tiny_demo


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return tiny_demo(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def explorer(demo):
    return Explorer(load_models(AppConfig(demo=str(demo), device="cpu")), cache=8)


def _frame(explorer, i=0):
    return dataset_frame(explorer.models.dataset, i)


def test_severity_zero_is_the_sensors_own_depth_and_segmentation(explorer):
    frame = _frame(explorer)
    own = explorer.models.pipes["sensor"](frame.rgb, frame.depth).labels
    for corruption in ("noise", "hole"):
        out, _ = explorer.outcome(frame, Setting(corruption, 0.0))
        assert np.array_equal(out.corrupted, frame.depth)
        assert np.array_equal(out.labels["sensor"], own)
        assert out.route in ("sensor", "recovery", "geomprompt")
    broken, _ = explorer.outcome(frame, Setting("hole", 0.9))
    assert not np.array_equal(broken.corrupted, frame.depth)
    assert (broken.labels["sensor"] != own).mean() > 0.05  # the broken depth changes it
    clean, _ = explorer.outcome(frame, Setting("hole", 0.0))
    assert np.array_equal(broken.labels["geomprompt"], clean.labels["geomprompt"])  # reads no depth
    assert (broken.labels["geomprompt"] != own).mean() > 0.05
    assert broken.miou["sensor"] is not None and 0 <= broken.miou["auto"] <= 100


def test_missing_depth_sends_auto_to_geomprompt(explorer):
    out, _ = explorer.outcome(_frame(explorer, 1), Setting("missing", 0.3))
    assert not out.corrupted.any()
    assert out.route == "geomprompt" and out.health["health"]["verdict"] == "missing"
    assert np.array_equal(out.labels["auto"], out.labels["geomprompt"])
    assert not np.array_equal(out.labels["auto"], out.labels["sensor"])


def test_each_control_changes_its_outputs_and_a_setting_is_computed_once(explorer):
    a = explore_view(explorer, "test frame", "0: x", None, None, "noise", 0.8)
    again = explore_view(explorer, "test frame", "0", None, None, "noise", 0.8)
    assert a.summary["cached"] is False and again.summary["cached"] is True
    for k in a.images:
        assert np.array_equal(a.images[k], again.images[k]), k
    other_frame = explore_view(explorer, "test frame", "2", None, None, "noise", 0.8)
    other_kind = explore_view(explorer, "test frame", "0", None, None, "hole", 0.8)
    milder = explore_view(explorer, "test frame", "0", None, None, "noise", 0.3)
    differ = lambda v, k: not np.array_equal(a.images[k], v.images[k])  # noqa: E731
    assert all(differ(other_frame, k) for k in a.images)  # another frame: every panel
    for view in (other_kind, milder):  # the depth: the sensor's own depth and GeomPrompt stay
        assert differ(view, "corrupted depth") and differ(view, "sensor")
        assert not differ(view, "sensor depth") and not differ(view, "geomprompt")
    assert "Route chosen" in a.text["verdict"] and "**total**" in a.text["latency"]
    for i in range(3):  # the cache keeps at most its size
        for s in (0.1, 0.2, 0.4):
            explorer.outcome(_frame(explorer, i), Setting("dropout", s))
    assert len(explorer.outcomes) == explorer.outcomes.size == 8


def test_auto_is_the_auto_pipeline_and_its_route_is_shown_first(explorer):
    frame = _frame(explorer, 3)
    first = explore_view(explorer, "test frame", "3", None, None, "dropout", 0.7, first=True)
    assert first.summary["complete"] is False and "being computed" in first.status
    route = first.summary["route"]
    shown = {k for k, v in first.images.items() if v is not None}
    assert {"auto", route, "sensor depth", "corrupted depth"} <= shown
    assert len(shown & {"sensor", "recovery", "geomprompt"}) == 1
    whole = explore_view(explorer, "test frame", "3", None, None, "dropout", 0.7)
    assert whole.summary["complete"] and all(v is not None for v in whole.images.values())
    ran = first.summary["timings_ms"][f"{route}: segmenter"]
    assert ran > 0 and whole.summary["timings_ms"][f"{route}: segmenter"] == ran  # run once
    assert whole.summary["timings_ms"]["total"] > first.summary["timings_ms"]["total"]
    assert np.array_equal(first.images["auto"], whole.images["auto"])
    out, cached = explorer.outcome(frame, Setting("dropout", 0.7))
    depth = out.corrupted
    direct = explorer.models.pipes["auto"](frame.rgb, depth)
    assert cached and direct.route == out.route
    assert np.array_equal(direct.labels, out.labels["auto"])


def test_stream_player_records_routes_and_running_miou(explorer):
    player = StreamPlayer(explorer, 6, seed=0)
    step = player.step(3)
    assert [r is not None for r in step.routes] == [True] * 4 + [False] * 2
    cms = []
    for i in range(4):
        frame = dataset_frame(explorer.models.dataset, i % 4)
        out, cached = explorer.outcome(frame, player.conditions[i])
        assert cached and out.route == step.routes[i]
        cms.append(out.cms)
    assert step.running_miou["always-sensor"] == round(miou_of(sum(c["sensor"] for c in cms)), 2)
    assert step.running_miou["auto"] == round(miou_of(sum(c["auto"] for c in cms)), 2)
    view = stream_view(player, 99)  # past the end: the last frame
    assert view.summary["index"] == 5 and None not in view.summary["routes"]
    assert view.images["timeline"].shape[1] >= 640 and "auto took" in view.text["miou"]
    missing = [i for i, c in enumerate(player.conditions) if c.kind == "missing"]
    assert all(view.summary["routes"][i] == "geomprompt" for i in missing)


def _png(path, array):
    Image.fromarray(array).save(path)
    return str(path)


def test_bad_uploads_each_give_their_message(explorer, tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not an image")
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)
    colour = _png(tmp_path / "c.png", rgb)
    cases = {
        "not an image": (str(text), None),
        "colour image whose channels differ": (colour, colour),
        "upload a colour image": (None, None),
        "depth upload notes.txt is not an image": (colour, str(text)),
    }
    for message, (c, d) in cases.items():
        view = explore_view(explorer, "upload", None, c, d, "noise", 0.5)
        assert message in view.status and message in view.summary["error"], message
        assert all(image is None for image in view.images.values())
    with pytest.raises(InputError, match="at least 32 px"):
        upload_frame(_png(tmp_path / "small.png", rgb[:20]))
    assert "frames 0..3" in explore_view(explorer, "test frame", "9", None, None, "hole", 0).status
    assert "choose one of" in explore_view(explorer, "test frame", "0", None, None, "x", 0).status


def test_uploads_are_repaired_and_say_so(explorer, tmp_path):
    wide = np.random.default_rng(1).integers(0, 255, (40, MAX_SIDE + 4, 3), np.uint8)
    frame = upload_frame(_png(tmp_path / "wide.png", wide))
    assert frame.rgb.shape == (40, MAX_SIDE, 3) and "resized to 40x4096" in frame.notes[0]
    rgb = np.random.default_rng(2).integers(0, 255, (48, 64, 3), np.uint8)
    depth_mm = np.full((24, 32), 1500, np.uint16)
    depth_mm[:, 16:] = 3000
    cv2.imwrite(str(tmp_path / "d.png"), depth_mm)
    view = explore_view(
        explorer, "upload", None, _png(tmp_path / "c.png", rgb), str(tmp_path / "d.png"),
        "noise", 0.0,
    )  # fmt: skip
    assert "error" not in view.summary
    assert "resized to it" in view.status and "millimetres" in view.status
    # millimetres are encoded per image as the segmenter was trained (near 0, far 255), not /256
    fed = upload_frame(str(tmp_path / "c.png"), str(tmp_path / "d.png")).depth
    assert fed.shape == (48, 64) and (fed[:, :32] == 0).all() and (fed[:, 32:] == 255).all()
    assert view.summary["size"] == [48, 64] and view.summary["miou"]["auto"] is None
    no_depth = explore_view(explorer, "upload", None, str(tmp_path / "c.png"), None, "noise", 0.5)
    assert (
        "treated as missing depth" in no_depth.status and no_depth.summary["route"] == "geomprompt"
    )


def test_unfinished_demo_and_missing_flags_are_one_line_exit_2(demo, tmp_path, capsys):
    (tmp_path / "runs").mkdir()
    assert main(["app", "--demo", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "not a finished demo (no results.json)" in err[0] and len(err) == 2  # + debug hint
    (tmp_path / "results.json").write_text(json.dumps({"segmenters": {"dformer_tiny": {}}}))
    with pytest.raises(ValueError, match="segmenter is missing"):
        demo_sources(tmp_path)
    assert main(["app", "--data", str(demo / "data")]) == 2
    assert "give --demo DIR" in capsys.readouterr().err
    assert main(["app", "--demo", str(demo), "--router", "x"]) == 2
    assert "drop --router" in capsys.readouterr().err
    assert host_warning("127.0.0.1") is None and "reachable" in host_warning("0.0.0.0")
