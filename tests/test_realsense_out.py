"""Recordings in the RealSense ROS 1 layout, played back by librealsense itself
(``rs.config.enable_device_from_file`` + ``rs.pipeline``, the code path of a camera): a
sequence folder's ``.bag`` (``synth --sequences --bag-layout realsense``) and the
segmentation ``predict --realsense-bag`` writes."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from geomprompt.recordings.export import DEPTH_OFFSET_NS, write_sequence_recordings
from test_recordings_fixtures import PERIOD, T0, write_sequence_folder

rs = pytest.importorskip("pyrealsense2")
DROPPED = (2, 3)


def play(path: Path) -> dict:
    """Every frame librealsense's playback gives through ``rs.pipeline``: ``{"streams":
    {(type, index): profile}, "frames": {(type, index, frame number): (timestamp ms, data,
    depth units)}, "sensors": names}``."""
    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    device = profile.get_device()
    device.as_playback().set_real_time(False)
    got: dict = {"frames": {}, "sensors": [s.get_info(rs.camera_info.name) for s in device.query_sensors()]}  # fmt: skip
    got["streams"] = {}
    for s in profile.get_streams():  # plain values: the profiles end with the pipeline
        v = s.as_video_stream_profile()
        i = v.get_intrinsics()
        got["streams"][(s.stream_type(), s.stream_index())] = {
            "format": s.format(), "size": (v.width(), v.height()), "fps": s.fps(),
            "pinhole": (i.fx, i.fy, i.ppx, i.ppy)}  # fmt: skip
    try:
        playback, deadline = device.as_playback(), time.monotonic() + 30
        while time.monotonic() < deadline:
            ok, frames = pipe.try_wait_for_frames(200)
            if not ok:
                if playback.current_status() == rs.playback_status.stopped:
                    break  # the end of the file
                continue
            for f in frames:
                p = f.get_profile()
                units = f.as_depth_frame().get_units() if f.is_depth_frame() else None
                key = (p.stream_type(), p.stream_index(), f.get_frame_number())
                got["frames"][key] = (f.get_timestamp(), np.asanyarray(f.get_data()).copy(), units)
    finally:
        pipe.stop()
    return got


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = write_sequence_folder(tmp_path_factory.mktemp("rs_seq"), frames=6, dropped=DROPPED)
    bag, _ = write_sequence_recordings(root, root / "rs", layout="realsense")
    return root, bag


def test_librealsense_plays_a_sequence_bag_frame_for_frame(sequence):
    root, bag = sequence
    got = play(bag)
    assert got["sensors"] == ["Stereo Module", "RGB Camera"]
    depth, colour = got["streams"][(rs.stream.depth, 0)], got["streams"][(rs.stream.color, 0)]
    assert (depth["format"], colour["format"]) == (rs.format.z16, rs.format.rgb8)
    for s in (depth, colour):
        assert (s["size"], s["fps"], s["pinhole"]) == ((64, 48), 10, (60.0, 60.0, 32.0, 24.0))
    frames = got["frames"]
    for i in range(6):
        stem = f"seq000_{i:05d}"
        ms, rgb, _ = frames[(rs.stream.color, 0, i)]
        assert ms == pytest.approx((T0 + i * PERIOD) / 1e6, abs=1e-3)
        jpg = cv2.imread(str(root / "RGB" / f"{stem}.jpg"))[..., ::-1]
        np.testing.assert_array_equal(rgb, jpg)
        if i in DROPPED:
            assert (rs.stream.depth, 0, i) not in frames
            continue
        ms, mm, units = frames[(rs.stream.depth, 0, i)]
        assert ms == pytest.approx((T0 + i * PERIOD + DEPTH_OFFSET_NS) / 1e6, abs=1e-3)
        png = cv2.imread(str(root / "DepthSensor" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(mm, png)
        assert units == pytest.approx(0.001)
    assert len(frames) == 6 + 6 - len(DROPPED)


def test_the_package_reads_its_realsense_bag_as_the_ros_one(sequence):
    """The images are standard ``sensor_msgs/Image``: this package's reader (rosbags) and any
    ROS 1 tool read them; the same frames and depth as the ``ros`` layout's bag."""
    from geomprompt.recordings import RecordingReader

    root, bag = sequence
    ros_bag, _ = write_sequence_recordings(root, root / "ros")
    a, b = list(RecordingReader(bag)), list(RecordingReader(ros_bag))
    assert [f.depth_paired for f in a] == [i not in DROPPED for i in range(6)]
    assert [f.stamp_ns for f in a] == [f.stamp_ns for f in b]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.rgb, y.rgb)
        if y.depth_m is not None:
            np.testing.assert_array_equal(x.depth_m, y.depth_m)
