"""Reading robot recordings without models: metric depth and its encoding, message decoding,
pairing by time, topic discovery, ROS 1 / ROS 2 (MCAP, db3) reading, damaged files, the
sequence export and the kill-safe MCAP writer."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from geomprompt.data.synth.render import depth_to_uint8
from geomprompt.data.synth.writer import render_item
from geomprompt.depth_encoding import encode_depth, hole_fraction, metric_depth, minmax8
from geomprompt.recordings import RecordingError, RecordingOptions, RecordingReader
from geomprompt.recordings.decode import decode_colour, decode_depth_message
from geomprompt.recordings.export import DEPTH_OFFSET_NS, write_sequence_recordings
from geomprompt.recordings.pairing import Pairer, default_max_dt
from test_recordings_fixtures import (
    COLOUR_LAG,
    PERIOD,
    T0,
    frame_mm,
    rgbd_streams,
    write_recording,
    write_sequence_folder,
)


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    root = write_sequence_folder(tmp_path_factory.mktemp("seq"), frames=6, dropped=(2, 3))
    return root, write_sequence_recordings(root)


# ------------------------------------------------------------------ depth and its encoding
def test_minmax8_is_the_dataset_encoding_bit_for_bit():
    for i in range(3):
        depth = render_item(11, "test", i, size=(48, 64)).depth
        assert depth.dtype == np.float32 and np.isfinite(depth).all() and (depth > 0).all()
        np.testing.assert_array_equal(minmax8(depth), depth_to_uint8(depth))


def test_metric_depth_units_and_holes():
    mm = np.array([[0, 500], [1000, 5000]], np.uint16)
    m = metric_depth(mm)
    assert np.isnan(m[0, 0]) and m.dtype == np.float32
    np.testing.assert_allclose(m[[0, 1, 1], [1, 0, 1]], [0.5, 1.0, 5.0], rtol=1e-6)
    f = np.array([[np.nan, 0.5], [np.inf, 2.0]], np.float32)
    assert np.isnan(metric_depth(f)[[0, 1], [0, 0]]).all() and metric_depth(f)[1, 1] == 2.0
    np.testing.assert_allclose(metric_depth(np.array([[10]], np.uint16), 0.01), [[0.1]])
    u8 = encode_depth(m)
    assert (
        u8[0, 0] == 0 and u8[0, 1] == 0 and u8[1, 1] == 255 and u8[1, 0] == round(0.5 / 4.5 * 255)
    )
    with pytest.raises(ValueError, match="holds no metric units"):
        metric_depth(np.zeros((2, 2), np.uint8))


def test_hole_fraction_counts_nan_inf_zero_and_negative():
    m = np.array([[np.nan, 0.0, -1.0, np.inf], [0.5, 1.0, 2.0, 3.0]], np.float32)
    assert hole_fraction(m) == 0.5
    assert hole_fraction(metric_depth(np.array([[0, 0, 0, 1000]], np.uint16))) == 0.75


# ---------------------------------------------------------------------- message decoding
def _msg(arr, encoding, pad=0, big=False):
    a = np.ascontiguousarray(arr)
    h = a.shape[0]
    rows = a.view(np.uint8).reshape(h, -1)
    if big:
        rows = a.byteswap().view(np.uint8).reshape(h, -1)
    data = np.concatenate([rows, np.full((h, pad), 7, np.uint8)], 1).reshape(-1)
    return SimpleNamespace(height=h, width=a.shape[1], encoding=encoding, step=rows.shape[1] + pad,
                           is_bigendian=int(big), data=data)  # fmt: skip


def test_decoding_respects_step_endianness_and_channel_order():
    rgb = np.random.default_rng(0).integers(0, 255, (5, 7, 3), np.uint8)
    np.testing.assert_array_equal(decode_colour(_msg(rgb[..., ::-1], "bgr8", pad=3), "Image"), rgb)
    rgba = np.concatenate([rgb, np.full((5, 7, 1), 9, np.uint8)], 2)
    np.testing.assert_array_equal(decode_colour(_msg(rgba, "rgba8", pad=1), "Image"), rgb)
    np.testing.assert_array_equal(
        decode_colour(_msg(rgba[..., [2, 1, 0, 3]], "bgra8"), "Image"), rgb
    )
    grey = decode_colour(_msg(rgb[..., 0], "mono8"), "Image")
    assert grey.shape == (5, 7, 3) and (grey[..., 2] == rgb[..., 0]).all()
    d = np.arange(35, dtype=np.uint16).reshape(5, 7) * 300
    np.testing.assert_array_equal(
        decode_depth_message(_msg(d, "16UC1", pad=2, big=True), "Image"), d
    )
    np.testing.assert_array_equal(decode_depth_message(_msg(d, "mono16"), "Image"), d)
    f = d.astype(np.float32) / 1000
    np.testing.assert_array_equal(decode_depth_message(_msg(f, "32FC1", pad=4), "Image"), f)


def test_unsupported_encoding_names_the_supported_ones():
    with pytest.raises(
        RecordingError, match=r"'yuv422' is not supported: supported are rgb8, bgr8"
    ):
        decode_colour(_msg(np.zeros((2, 2, 2), np.uint8), "yuv422"), "Image")
    with pytest.raises(RecordingError, match="16UC1, mono16, 32FC1"):
        decode_depth_message(_msg(np.zeros((2, 2), np.uint8), "8UC1"), "Image")


def test_compressed_colour_and_depth():
    rgb = np.zeros((8, 8, 3), np.uint8)
    rgb[..., 0] = 200
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    msg = SimpleNamespace(format="png", data=png.reshape(-1))
    np.testing.assert_array_equal(decode_colour(msg, "sensor_msgs/msg/CompressedImage"), rgb)
    d = np.full((4, 4), 1234, np.uint16)
    ok, dpng = cv2.imencode(".png", d)
    cd = SimpleNamespace(format="16UC1; compressedDepth png",
                         data=np.concatenate([np.zeros(12, np.uint8), dpng.reshape(-1)]))  # fmt: skip
    np.testing.assert_array_equal(decode_depth_message(cd, "sensor_msgs/msg/CompressedImage"), d)


# ------------------------------------------------------------------------------ pairing
def test_pairing_nearest_within_max_dt_and_out_of_order_stamps():
    ms = 1_000_000
    p = Pairer(0.020, window=2)
    # depth arrives late and out of stamp order; 300 ms has none within 20 ms
    out = []
    for kind, stamp in [("c", 0), ("c", 100 * ms), ("d", 103 * ms), ("d", -5 * ms),
                        ("c", 200 * ms), ("d", 190 * ms), ("c", 300 * ms), ("d", 330 * ms)]:  # fmt: skip
        if kind == "d":
            p.push_depth(stamp, stamp)
        else:
            out += list(p.push_colour(stamp, stamp))
    out += list(p.finish())
    assert [o.stamp for o in out] == [0, 100 * ms, 200 * ms, 300 * ms]
    assert [o.depth for o in out] == [-5 * ms, 103 * ms, 190 * ms, None]
    assert out[3].dt_ns == 30 * ms
    assert default_max_dt([0, 100 * ms, 200 * ms, 300 * ms]) == pytest.approx(0.05)


# -------------------------------------------------------------------- reading recordings
def test_bag_and_mcap_of_a_sequence_read_back(seqs):
    root, paths = seqs
    assert [p.name for p in paths] == ["seq000.bag", "seq000.mcap"]
    frames = {p.suffix: list(RecordingReader(p)) for p in paths}
    for fs in frames.values():
        assert [f.depth_paired for f in fs] == [True, True, False, False, True, True]
        assert [f.stamp_ns for f in fs] == [T0 + i * PERIOD for i in range(6)]
        assert fs[0].depth_dt_ms == pytest.approx(DEPTH_OFFSET_NS / 1e6)
        jpg = cv2.imread(str(root / "RGB" / "seq000_00001.jpg"))[..., ::-1]
        np.testing.assert_array_equal(fs[1].rgb, jpg)
        mm = cv2.imread(str(root / "DepthSensor" / "seq000_00004.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(fs[4].depth_m, mm.astype(np.float32) / 1000, rtol=1e-6)
    reader = RecordingReader(paths[1])
    assert (reader.camera["fx"], reader.camera["cx"], reader.camera["cy"]) == (60.0, 32.0, 24.0)
    assert reader.max_dt == pytest.approx(0.05) and len(reader) == 6
    from geomprompt.predict.recording_source import RecordingSource

    source = RecordingSource(paths[1], root / "unused.mcap", None, None, None)
    fed = list(source.frames(raw=False))
    assert [f.depth is None for f in fed] == [False, False, True, True, False, False]
    np.testing.assert_array_equal(fed[4].depth, encode_depth(frames[".mcap"][4].depth_m))


@pytest.mark.parametrize("suffix", [".bag", ".mcap"])
def test_pairing_by_header_stamp_from_the_aligned_depth_topic(tmp_path, suffix):
    # colour is received 80 ms after its stamp, depth 1 ms after; next to the depth aligned to
    # the colour the recording holds the depth camera's own stream (other values)
    path = write_recording(tmp_path / f"rs{suffix}", rgbd_streams(4, drop=(1,)))
    reader = RecordingReader(path)
    assert reader.topics.depth.topic == "/cam/aligned_depth_to_color/image_raw"
    frames = list(reader)
    assert [f.stamp_ns for f in frames] == [T0 + i * PERIOD for i in range(4)]
    assert [f.log_ns - f.stamp_ns for f in frames] == [COLOUR_LAG] * 4
    assert [f.depth_paired for f in frames] == [True, False, True, True]
    assert [f.depth_dt_ms for f in frames] == pytest.approx([3.0, -97.0, 3.0, 3.0])
    for i in (0, 2, 3):
        np.testing.assert_allclose(frames[i].depth_m, frame_mm(i) / 1000, rtol=1e-6)
    half_mm = RecordingReader(path, RecordingOptions(depth_scale=0.0005, max_frames=1))
    np.testing.assert_allclose(next(iter(half_mm)).depth_m, frame_mm(0) * 0.0005, rtol=1e-6)


def test_ros2_db3_folder_and_options(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    streams = rgbd_streams(5, drop=(1,))
    with Writer(tmp_path / "b", version=9) as w:
        conns = {k: w.add_connection(k, "sensor_msgs/msg/Image", typestore=ts) for k in streams}
        items = sorted((x[2], x[0], k, x[1]) for k, v in streams.items() for x in v)
        for receive, stamp, topic, fields in items:
            hdr = ts.types["std_msgs/msg/Header"](
                stamp=ts.types["builtin_interfaces/msg/Time"](
                    sec=stamp // 10**9, nanosec=stamp % 10**9
                ),
                frame_id="cam",
            )
            msg = ts.types["sensor_msgs/msg/Image"](header=hdr, **fields)
            w.write(conns[topic], receive, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    frames = list(RecordingReader(tmp_path / "b", RecordingOptions(every=2, max_frames=2)))
    assert [f.index for f in frames] == [0, 2]
    tight = list(RecordingReader(tmp_path / "b", RecordingOptions(max_dt=0.001)))
    assert not any(f.depth_paired for f in tight)  # depth is 3 ms off


def test_realsense_layout_and_ambiguous_topics(tmp_path):
    rs = rgbd_streams(2, colour="/device_0/sensor_1/Color_0/image/data",
                      depth="/device_0/sensor_0/Depth_0/image/data", unaligned_topic=None)  # fmt: skip
    reader = RecordingReader(write_recording(tmp_path / "rs.bag", rs))
    assert reader.topics.depth.topic.endswith("Depth_0/image/data")
    two = {**rgbd_streams(2), **rgbd_streams(2, colour="/b/color", depth="/b/depth")}
    path = write_recording(tmp_path / "two.mcap", two)
    with pytest.raises(RecordingError) as err:
        RecordingReader(path)
    text = str(err.value)
    assert "2 colour topics: name one with --color-topic" in text
    assert (
        "/b/depth (16UC1, 2 messages)" in text and "/cam/color/image_raw (bgr8, 2 messages)" in text
    )
    reader = RecordingReader(path, RecordingOptions(color_topic="/b/color", depth_topic="/b/depth"))
    assert reader.topics.depth.topic == "/b/depth"


def test_topic_that_does_not_exist(tmp_path):
    path = write_recording(tmp_path / "r.bag", rgbd_streams(2))
    with pytest.raises(
        RecordingError, match=r"--depth-topic /nope: no such topic .*image_raw \(16UC1"
    ):
        RecordingReader(path, RecordingOptions(depth_topic="/nope"))


def test_sizes_resized_with_one_note_or_refused(tmp_path):
    half = write_recording(tmp_path / "h.bag", rgbd_streams(3, depth_hw=(24, 32)))
    reader = RecordingReader(half)
    frames = list(reader)
    assert all(f.depth_m.shape == (48, 64) for f in frames)
    assert sum("depth resized to the colour" in n for n in reader.notes) == 1
    other = write_recording(tmp_path / "o.bag", rgbd_streams(2, depth_hw=(48, 48)))
    with pytest.raises(
        RecordingError, match="different aspect ratios: the depth is not registered"
    ):
        RecordingReader(other)


def test_no_depth_topic_is_said_once(tmp_path):
    streams = rgbd_streams(3)
    del streams["/cam/aligned_depth_to_color/image_raw"], streams["/cam/depth/image_rect_raw"]
    reader = RecordingReader(write_recording(tmp_path / "c.mcap", streams))
    frames = list(reader)
    assert len(frames) == 3 and not any(f.depth_paired for f in frames)
    assert reader.notes == ["the recording has no depth topic: every frame is segmented from RGB"]


@pytest.mark.parametrize("suffix", [".bag", ".mcap"])
def test_truncated_recording_stops_at_the_last_whole_message(tmp_path, suffix):
    full = write_recording(tmp_path / f"full{suffix}", rgbd_streams(6))
    data = full.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    reader = RecordingReader(cut)
    frames = list(reader)
    assert 1 <= len(frames) < 6
    assert [f.index for f in frames] == list(range(len(frames)))
    np.testing.assert_array_equal(frames[0].rgb, list(RecordingReader(full))[0].rgb)
    assert any("ends inside a record" in n for n in reader.notes), reader.notes


def test_not_a_recording(tmp_path):
    bad = tmp_path / "x.bag"
    bad.write_bytes(b"hello, this is not a bag at all")
    with pytest.raises(RecordingError, match="neither a ROS 1 bag nor an MCAP file"):
        RecordingReader(bad)


# -------------------------------------------------------------- writing, killed mid-way
_KILL_SCRIPT = """
import sys, time, numpy as np
from types import SimpleNamespace as NS
from geomprompt.recordings.writer import RecordingWriter
w = RecordingWriter(sys.argv[1], [str(k) for k in range(7)])
for i in range(1000):
    hdr = NS(stamp=NS(sec=1, nanosec=i), frame_id="cam")
    f = NS(log_ns=10**9 + i, header=hdr)
    w.write(f, np.full((48, 64), i % 7, np.uint8), np.full((48, 64, 3), i, np.uint8),
            np.zeros((48, 20, 3), np.uint8), {"n": i})
    print(i, flush=True)
    time.sleep(0.05)
"""


def test_a_killed_writer_leaves_the_frames_done_readable(tmp_path):
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    out = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(out)], stdout=subprocess.PIPE,
                            text=True, env=env)  # fmt: skip
    n = 4
    for _ in range(n):
        proc.stdout.readline()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    labels = []
    try:
        for rec in StreamReader(str(out)).records:
            if isinstance(rec, Message) and rec.channel_id == 1:
                labels.append(rec)
    except Exception:  # the cut end
        pass
    assert len(labels) >= n
    from geomprompt.recordings.bag import open_recording

    topics = ["/geomprompt/labels", "/geomprompt/overlay", "/geomprompt/route"]
    with open_recording(out) as rec:
        msgs = {t: [] for t in topics}
        for m in rec.messages(topics):
            msgs[m.topic].append(m.decode())
        assert any("ends inside" in x or "no readable index" in x for x in rec.notes)
    labels, overlays, routes = (msgs[t][:n] for t in topics)
    assert len(labels) == len(overlays) == len(routes) == n
    assert [m.header.stamp.nanosec for m in labels] == list(range(n))
    for i in range(n):  # each frame's own content, whole
        assert (np.asarray(labels[i].data) == i % 7).all() and labels[i].data.size == 48 * 64
        assert (np.asarray(overlays[i].data) == i).all() and overlays[i].data.size == 48 * 64 * 3
        assert json.loads(routes[i].data) == {"n": i}
