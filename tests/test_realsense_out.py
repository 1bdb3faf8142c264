"""Recordings in the RealSense ROS 1 layout, played back by librealsense itself
(``rs.config.enable_device_from_file`` + ``rs.pipeline``, the code path of a camera): a
sequence folder's ``.bag`` (``synth --sequences --bag-layout realsense``) and the
segmentation ``predict --realsense-bag`` writes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from geomprompt.recordings.export import DEPTH_OFFSET_NS, write_sequence_recordings
from realsense_playback import play
from test_recordings_fixtures import PERIOD, T0, write_sequence_folder

DROPPED = (2, 3)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = write_sequence_folder(tmp_path_factory.mktemp("rs_seq"), frames=6, dropped=DROPPED)
    bag, _ = write_sequence_recordings(root, root / "rs", layout="realsense")
    return root, bag


def test_librealsense_plays_a_sequence_bag_frame_for_frame(sequence):
    rs = pytest.importorskip("pyrealsense2")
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


def test_realsense_bag_flag_is_checked_before_work():
    from geomprompt.predict.config import PredictConfig

    cfg = PredictConfig(inputs=["run.bag"], segmenter="dformer_tiny", segmenter_checkpoint="s",
                        out="o", realsense_bag="seg.mcap")  # fmt: skip
    with pytest.raises(
        ValueError, match="--realsense-bag seg.mcap: give a file name ending in .bag"
    ):
        cfg.check()
    with pytest.raises(ValueError, match="layout 'rs': expected 'ros' or 'realsense'"):
        write_sequence_recordings(Path("unused"), layout="rs")
