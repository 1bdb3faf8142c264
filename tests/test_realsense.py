"""Recordings librealsense itself writes, read back: a ROS 1 ``.bag`` (pyrealsense2 2.56, which a
separate install provides: ``pip install --target DIR pyrealsense2==2.56.5.9235`` and
``GEOMPROMPT_PYREALSENSE_ROS1=DIR``) and a rosbag2 ``.db3`` (the current pyrealsense2, the
``realsense`` extra), written by ``tests/realsense_record.py`` with ``software_device`` and
``recorder``: z16 depth, rgb8 colour, depth left out of frames 3 and 6, 0.1 mm depth units in
the ``.db3``."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from geomprompt.cli import main
from geomprompt.recordings import RecordingOptions, RecordingReader
from helpers import tiny_prompt

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
import realsense_record as rr  # noqa: E402

FRAMES, DROPPED = 8, (3, 6)
#: Where pyrealsense2 2.56 (the last to write ROS 1 bags) is installed, apart from the current one.
ROS1_PATH = os.environ.get("GEOMPROMPT_PYREALSENSE_ROS1", "/work/rs256")
UNITS = {"bag": 0.001, "db3": 0.0001}


def _record(out: Path, units: float, pythonpath: str | None) -> Path:
    env = {**os.environ, "PYTHONPATH": pythonpath} if pythonpath else dict(os.environ)
    drop = ",".join(map(str, DROPPED))
    run = subprocess.run([sys.executable, str(HERE / "realsense_record.py"), str(out),
                          str(FRAMES), str(units), drop], env=env, capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert run.returncode == 0 and out.exists(), run.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """``{"bag": ROS 1 bag (2.56), "db3": bare rosbag2 (current)}``, those that can be written."""
    root = tmp_path_factory.mktemp("librealsense")
    found = {}
    if subprocess.run([sys.executable, "-c", "import pyrealsense2"]).returncode == 0:
        found["db3"] = _record(root / "rs.db3", UNITS["db3"], None)
    if (Path(ROS1_PATH) / "pyrealsense2").is_dir():
        found["bag"] = _record(root / "rs.bag", UNITS["bag"], ROS1_PATH)
    return found


def _checkpoints(root: Path) -> Path:
    """A tiny DFormer and GeomPrompt (no Recovery: depth is fed as recorded)."""
    from geomprompt.models import create_model
    from geomprompt.models.io import save_pretrained

    meta = {"segmenter": "dformer_tiny", "class_names": ["a", "b", "c", "d"]}
    save_pretrained(tiny_prompt(), root / "prompt", method="geomprompt", **meta)
    save_pretrained(create_model("dformer_tiny", num_classes=4), root / "seg")
    return root


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return _checkpoints(tmp_path_factory.mktemp("rs_ckpt"))


def _get(recordings, key):
    if key not in recordings:
        pytest.skip(f"pyrealsense2 for the {key} generation is not installed")
    return recordings[key]


@pytest.mark.parametrize("key", ["bag", "db3"])
def test_librealsense_recording_read_end_to_end(recordings, key):
    path = _get(recordings, key)
    reader = RecordingReader(path)
    frames = list(reader)
    assert len(frames) == reader.total == FRAMES
    # the sensor's timestamps (the .db3's header stamps are the time since the recording began)
    assert reader.stamps == "sensor"
    want = [round((rr.T0_MS + i * rr.PERIOD_MS) * 1e6) for i in range(FRAMES)]
    assert [f.stamp_ns for f in frames] == want
    assert [f.index for f in frames if not f.depth_paired] == list(DROPPED)
    for f in frames:
        i = f.index
        np.testing.assert_array_equal(f.rgb, rr.colour(i))  # RGB order kept, PNG or raw
        if f.depth_paired:
            d = rr.depth_m(i)
            assert np.isnan(f.depth_m[:4, :4]).all()  # the zeros are holes
            err = np.abs(f.depth_m - d)[d > 0]
            assert err.max() <= UNITS[key] / 2 + 1e-6  # metres in the recording's own units
    cam = reader.camera
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"]) == (50.0, 50.0, 31.5, 23.5)
    facts = reader.realsense
    assert facts.layout == ("realsense-ros1" if key == "bag" else "realsense-rosbag2")
    assert facts.depth_units == pytest.approx(UNITS[key])
    assert {k: v["fps"] for k, v in facts.profiles.items()} == {"Color_0": 30, "Depth_0": 30}


def test_db3_with_metadata_without_type_definitions_and_other_stamps(recordings, tmp_path):
    src = _get(recordings, "db3")
    folder = tmp_path / "bag"
    folder.mkdir()
    shutil.copy(src, folder / "rs.db3")
    db = sqlite3.connect(folder / "rs.db3")
    topics = db.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
    counts = dict(db.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id"))
    lo, hi, n = db.execute(
        "SELECT MIN(timestamp), MAX(timestamp), COUNT(*) FROM messages"
    ).fetchone()
    db.close()
    info = {"version": 5, "storage_identifier": "sqlite3", "relative_file_paths": ["rs.db3"],
            "duration": {"nanoseconds": hi - lo}, "starting_time": {"nanoseconds_since_epoch": lo},
            "message_count": n, "compression_format": "", "compression_mode": "",
            "topics_with_message_count": [
                {"topic_metadata": {"name": name, "type": kind, "serialization_format": fmt,
                                    "offered_qos_profiles": ""}, "message_count": counts.get(i, 0)}
                for i, name, kind, fmt in topics]}  # fmt: skip
    (folder / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}))
    bare = [(f.stamp_ns, f.depth_paired) for f in RecordingReader(src)]
    for path in (folder, folder / "rs.db3"):  # the folder, or its .db3 next to metadata.yaml
        assert [(f.stamp_ns, f.depth_paired) for f in RecordingReader(path)] == bare
    header = RecordingReader(src, RecordingOptions(stamps="header"))
    stamps = [f.stamp_ns for f in header]
    assert stamps[0] < 100_000_000 and stamps == sorted(stamps)  # since the recording began
    receive = RecordingReader(src, RecordingOptions(stamps="receive"))
    assert [f.stamp_ns for f in receive] == [f.log_ns for f in receive]


def test_predict_reads_librealsense_recordings(ckpt, recordings, tmp_path):
    """Labels per colour frame at the sensor's stamps, dropped depth to GeomPrompt, the stamps
    and units in the summary, intrinsics in the .rrd."""
    from rerun.chunk import RrdReader

    from geomprompt.recordings.bag import open_recording

    if not recordings:
        pytest.skip("pyrealsense2 is not installed")
    flags = ["--segmenter", "dformer_tiny", "--segmenter-checkpoint", str(ckpt / "seg"),
             "--prompt-checkpoint", str(ckpt / "prompt"), "--trust-depth", "--device", "cpu"]  # fmt: skip
    inputs = {key: shutil.copy(path, tmp_path / f"rs_{key}{path.suffix}")
              for key, path in recordings.items()}  # fmt: skip
    out = tmp_path / "out"
    assert main(["predict", *map(str, inputs.values()), *flags, "--out", str(out)]) == 0
    want = [round((rr.T0_MS + i * rr.PERIOD_MS) * 1e6) for i in range(FRAMES)]
    for key in inputs:
        summary = json.loads((out / f"rs_{key}.json").read_text())
        assert summary["stamps"] == "sensor" and summary["depth_scale_m"] in (None, UNITS[key])
        assert summary["realsense"]["depth_units_m"] == pytest.approx(UNITS[key])
        frames = summary["frames"]
        assert [f["stamp_ns"] for f in frames] == want
        assert [f["depth_paired"] for f in frames] == [i not in DROPPED for i in range(FRAMES)]
        assert [f["route"] for f in frames if not f["depth_paired"]] == ["geomprompt"] * 2
        assert {f["stamps"] for f in frames} == {"sensor"}
        with open_recording(out / f"rs_{key}") as rec:
            labels = [m.decode() for m in rec.messages(["/geomprompt/labels"])]
        assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in labels] == want
    key = next(iter(inputs))
    rrd = tmp_path / "run.rrd"
    argv = ["predict", str(inputs[key]), *flags, "--max-frames", "2", "--out",
            str(tmp_path / "one.mcap"), "--rerun", str(rrd)]  # fmt: skip
    assert main(argv) == 0
    static = " ".join(str(c) for c in RrdReader(rrd).store().stream()
                      if c.is_static and str(c.entity_path) == "/camera")  # fmt: skip
    assert "Pinhole" in static and "31.5" in static and "50" in static


# ------------------------------------------------------------------------------ live cameras
def _played(frames: list[dict], total: int) -> None:
    """The frames librealsense's playback gave: recorded frames in order with their sensor
    stamps, none skipped after the first (playback may skip the first ones at start)."""
    index = [f["frame"] for f in frames]
    assert index == list(range(index[0], index[0] + len(index))) and index[0] <= 2, index
    assert index[-1] == total - 1 or len(index) < total - 2
    for f in frames:
        assert f["stamp_ns"] == round((rr.T0_MS + f["frame"] * rr.PERIOD_MS) * 1e6)
        assert f["depth_paired"] == (f["frame"] not in DROPPED)
        assert f["route"] == ("geomprompt" if f["frame"] in DROPPED else "depth")
        assert f["stamps"] == "sensor"


def _realsense_argv(device: Path, ckpt: Path, out: Path) -> list[str]:
    """``predict realsense`` on the playback ``device`` with the tiny checkpoints."""
    return ["predict", "realsense", "--realsense-device", str(device), "--segmenter",
            "dformer_tiny", "--segmenter-checkpoint", str(ckpt / "seg"), "--prompt-checkpoint",
            str(ckpt / "prompt"), "--trust-depth", "--device", "cpu", "--out", str(out)]  # fmt: skip


def test_predict_realsense_through_librealsense_playback(ckpt, recordings, tmp_path):
    """The same ``rs.pipeline`` code path as a camera: librealsense plays a recording it wrote."""
    from geomprompt.recordings.bag import open_recording

    path = _get(recordings, "db3")
    out = tmp_path / "out"
    argv = _realsense_argv(path, ckpt, out)
    assert main(argv) == 0
    summary = json.loads((out / "realsense.json").read_text())
    _played(summary["frames"], FRAMES)
    assert summary["depth_scale_m"] == pytest.approx(UNITS["db3"])
    with open_recording(out / "realsense") as rec:
        labels = [m.decode() for m in rec.messages(["/geomprompt/labels"])]
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in labels] == [
        f["stamp_ns"] for f in summary["frames"]
    ]
    assert main([*argv[:2], *argv[4:], "--out", str(tmp_path / "x"), "--realsense-device",
                 str(tmp_path / "none.bag")]) == 2  # fmt: skip


def test_predict_realsense_stops_cleanly_on_ctrl_c(ckpt, recordings, tmp_path, monkeypatch):
    """A real SIGINT to this process while frames stream (sent after the third frame is read):
    exit 0, the outputs finished with the frames done."""
    import threading

    from geomprompt.predict.live import RealSenseReader
    from geomprompt.recordings.bag import open_recording

    path = _get(recordings, "db3")
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")
    frames_of = RealSenseReader._frames

    def interrupted(self):
        for n, item in enumerate(frames_of(self)):
            yield item
            if n == 2:
                os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C

    monkeypatch.setattr(RealSenseReader, "_frames", interrupted)
    out = tmp_path / "out"
    argv = _realsense_argv(path, ckpt, out)
    assert main(argv) == 0
    summary = json.loads((out / "realsense.json").read_text())
    frames = summary["frames"]
    assert len(frames) == 3 and any("stopped by Ctrl-C" in n for n in summary["notes"])
    _played(frames, FRAMES)
    with open_recording(out / "realsense") as rec:  # finished: its index and metadata.yaml
        assert sum(1 for _ in rec.messages(["/geomprompt/labels"])) == 3
    assert json.loads((out / "predictions.json").read_text())["outputs"][0]["frames"] == 3


def test_predict_camera_colour_only(ckpt, tmp_path, monkeypatch, capsys):
    """``--camera N``: OpenCV frames, no depth: GeomPrompt on every frame; a missing camera
    is one line."""
    import cv2

    frames = [np.full((48, 64, 3), (10 * i, 100, 200), np.uint8) for i in range(3)]

    class FakeCapture:
        def __init__(self, index):
            self.index, self.left = index, list(frames)

        def isOpened(self):  # noqa: N802 (OpenCV's name)
            return self.index == 0

        def read(self):
            return (True, self.left.pop(0)[..., ::-1].copy()) if self.left else (False, None)

        def release(self):
            pass

    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture)
    flags = ["--segmenter", "dformer_tiny", "--segmenter-checkpoint", str(ckpt / "seg"),
             "--prompt-checkpoint", str(ckpt / "prompt"), "--device", "cpu"]  # fmt: skip
    assert main(["predict", "--camera", "0", *flags, "--out", str(tmp_path / "o")]) == 0
    summary = json.loads((tmp_path / "o" / "camera0.json").read_text())
    assert [(f["frame"], f["depth_paired"], f["route"]) for f in summary["frames"]] == [
        (i, False, "geomprompt") for i in range(3)
    ]
    assert summary["stamps"] == "receive"
    argv = ["predict", "--camera", "0", *flags, "--max-frames", "2", "--out", str(tmp_path / "m")]
    assert main(argv) == 0
    assert len(json.loads((tmp_path / "m" / "camera0.json").read_text())["frames"]) == 2
    assert main(["predict", "--camera", "3", *flags, "--out", str(tmp_path / "p")]) == 2
    assert "OpenCV cannot open camera 3" in capsys.readouterr().err


def test_ros1_image_with_librealsense_depth_units_after_data():
    """The ROS 1 ``Image`` librealsense 2.5x writes: the declared fields, then a float32."""
    import struct

    from geomprompt.recordings.realsense import ros1_image

    data = np.arange(6, dtype="<u2").tobytes()
    head = struct.pack("<IIII", 7, 12, 345, 1) + b"1" + struct.pack("<III", 1, 3, 6) + b"mono16"
    body = head + struct.pack("<BII", 0, 6, len(data)) + data
    msg = ros1_image(body + struct.pack("<f", 0.0001))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (12, 345, "1")
    assert (msg.height, msg.width, msg.encoding, msg.step, msg.data) == (1, 3, "mono16", 6, data)
    assert msg.depth_units == pytest.approx(0.0001)
    assert ros1_image(body).depth_units is None  # an Image as declared
    with pytest.raises(ValueError, match="not a ROS 1 sensor_msgs/Image"):
        ros1_image(body[:30])
