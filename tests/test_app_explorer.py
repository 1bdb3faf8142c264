"""The web app's logic without a browser: the explorer's routes and cache, the stream player,
each bad input's message, the command's checks (tiny demo folder of tests/test_app_support.py)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from geomprompt.app import render
from geomprompt.app.cli import host_warning
from geomprompt.app.config import AppConfig
from geomprompt.app.explorer import Explorer, Setting
from geomprompt.app.inputs import MAX_SIDE, InputError, dataset_frame, upload_frame
from geomprompt.app.models import demo_sources, load_models
from geomprompt.app.player import StreamPlayer
from geomprompt.app.views import explore_view, stream_view
from geomprompt.cli import main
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


def test_a_frame_is_corrupted_as_evaluation_corrupts_that_image(explorer):
    from geomprompt.corruptions import EVAL_SEED, corrupt, eval_rng

    frame = _frame(explorer, 2)
    out, _ = explorer.outcome(frame, Setting("noise", 0.8))
    want = corrupt(frame.depth, "noise", 0.8, eval_rng(2, EVAL_SEED + explorer.models.seed))
    np.testing.assert_array_equal(out.corrupted, want)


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
    corrupted = explorer.outcome(frame, Setting("dropout", 0.7))[0].corrupted
    for panel, fed_by, depth in (("Recovery's repaired depth", "recovery", corrupted),
                                 ("GeomPrompt's prompt", "geomprompt", None)):  # fmt: skip
        prompt = explorer.models.pipes[fed_by](frame.rgb, depth).prompt  # what that route fed
        assert np.array_equal(whole.images[panel], render.depth_image(prompt, (48, 64))), panel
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
    from geomprompt.constants import IGNORE_INDEX
    from geomprompt.corruptions import EVAL_SEED, corrupt, eval_rng
    from geomprompt.routing.stream import draw_conditions

    player = StreamPlayer(explorer, 6, seed=0)
    step = player.step(3)
    assert [r is not None for r in step.routes] == [True] * 4 + [False] * 2
    # the stream rebuilt from the dataset, the evaluation's draws and the pipelines themselves
    pipes, k = explorer.models.pipes, 4
    cms = {r: np.zeros((k, k), np.int64) for r in ("sensor", "recovery", "geomprompt", "auto")}
    routes = []
    for i, c in enumerate(draw_conditions(6, 0, 1.0)[:4]):
        sample = explorer.models.dataset.load(i)
        depth = sample["depth_u8"]
        if c.kind == "missing":
            depth = np.zeros_like(depth)
        elif c.kind != "clean":
            depth = corrupt(depth, c.kind, c.severity, eval_rng(i, EVAL_SEED))
        routes.append(pipes["auto"](sample["rgb"], depth).route)
        labels = {
            r: pipes[r](sample["rgb"], depth).labels for r in {"sensor", "geomprompt", routes[-1]}
        }
        labels["auto"] = labels[routes[-1]]
        truth = np.asarray(sample["label"]).astype(np.int64)
        keep = truth != IGNORE_INDEX
        for r, pred in labels.items():
            pairs = truth[keep] * k + pred[keep].astype(np.int64)
            cms[r] += np.bincount(pairs, minlength=k * k).reshape(k, k)
    assert step.routes[:4] == routes
    for policy, r in (("always-sensor", "sensor"), ("always-geomprompt", "geomprompt"),
                      ("auto", "auto")):  # fmt: skip
        cm = cms[r].astype(float)
        tp = np.diag(cm)
        union = cm.sum(0) + cm.sum(1) - tp
        miou = 100 * np.mean([t / u if u else 0.0 for t, u in zip(tp, union)])
        assert step.running_miou[policy] == pytest.approx(miou, abs=0.006), policy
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
    # the same colour with another depth is another frame, computed anew
    depth_mm[:, :] = 2000
    depth_mm[:12] = 4000
    cv2.imwrite(str(tmp_path / "d2.png"), depth_mm)
    other = explore_view(
        explorer, "upload", None, str(tmp_path / "c.png"), str(tmp_path / "d2.png"), "noise", 0.0
    )
    assert other.summary["cached"] is False
    fed2 = upload_frame(str(tmp_path / "c.png"), str(tmp_path / "d2.png")).depth
    assert (fed2[:24] == 255).all() and (fed2[24:] == 0).all()
    assert np.array_equal(other.images["sensor depth"], render.depth_image(fed2, (48, 64)))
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


def test_an_image_is_served_from_a_file_written_once_and_whole(tmp_path):
    # two sessions showing the same image get the same file, never rewritten in place
    from geomprompt.app.page import _png_file

    rgb = np.random.default_rng(4).integers(0, 255, (40, 56, 3), np.uint8)
    first = _png_file(rgb)
    inode = Path(first).stat().st_ino
    again = _png_file(rgb.copy())
    assert again == first and Path(again).stat().st_ino == inode
    np.testing.assert_array_equal(np.asarray(Image.open(first).convert("RGB")), rgb)
    assert _png_file(rgb[::-1]) != first and _png_file(None) is None
    assert not list(Path(first).parent.glob("*.part"))  # no staging file left behind
