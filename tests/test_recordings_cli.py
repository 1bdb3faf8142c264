"""``geomprompt predict RECORDING`` with tiny random models: a ROS 1 bag and a ROS 2 MCAP of a
sequence (bgr8 colour, 16UC1 millimetre depth, depth dropped on two frames) in, labels /
overlay / routes out as MCAP (read back by the independent ``mcap`` + ``mcap_ros2`` reader)
and as a Rerun file (read back by Rerun's reader); the bad inputs, each one line and exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from geomprompt.cli import main
from helpers import write_tiny_checkpoints
from test_recordings_fixtures import (
    PERIOD,
    T0,
    frame_mm,
    image_fields,
    rgbd_streams,
    sequence_streams,
    write_recording,
    write_sequence_folder,
)

DROPPED = (4, 5)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec_cli")
    ckpt = write_tiny_checkpoints(root / "ckpt")
    seq = write_sequence_folder(root / "seq", frames=6, dropped=DROPPED)
    streams = sequence_streams(seq)  # receive times after the stamps, two depth topics
    bag, mcap = (
        write_recording(root / f"seq000.{x}", streams, "camera_color_optical_frame")
        for x in ("bag", "mcap")
    )
    return {"root": root, "ckpt": ckpt, "seq": seq, "bag": bag, "mcap": mcap}


def _flags(ckpt: Path) -> list[str]:
    return ["--segmenter", "dformer_tiny", "--segmenter-checkpoint", str(ckpt / "seg"),
            "--prompt-checkpoint", str(ckpt / "prompt"), "--recovery-checkpoint",
            str(ckpt / "rec"), "--device", "cpu"]  # fmt: skip


def _read_out(path: Path) -> dict[str, list]:
    """Every message of an output MCAP by topic, decoded by mcap_ros2 (not rosbags)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None  # a finished file, with its index
        for _, channel, _, msg in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append(msg)
    return out


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _image(msg, channels: int = 1) -> np.ndarray:
    return np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, channels)


def _rrd(path: Path) -> dict[str, dict[str, list]]:
    """Every entity of a Rerun file, read back by Rerun's reader: ``{path: {column: rows}}``
    (the rows of its temporal chunks in frame order; static chunks under ``"static:" + path``)."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        key = ("static:" if chunk.is_static else "") + str(chunk.entity_path)
        cols = out.setdefault(key, {})
        for name in batch.schema.names:
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    for cols in out.values():
        if "frame" in cols:
            order = np.argsort(cols["frame"], kind="stable")
            for name in cols:
                cols[name] = [cols[name][i] for i in order]
    return out


def _blend(rgb: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """The overlay's image part as a viewer blends it: half colour, half the class's colour."""
    from geomprompt.predict.overlay import palette

    return (rgb.astype(np.float32) * 0.5 + palette(k)[labels].astype(np.float32) * 0.5).astype(
        np.uint8
    )


@pytest.fixture(scope="module")
def outputs(world):
    got = {}
    for key in ("bag", "mcap"):
        out = world["root"] / f"out_{key}.mcap"
        argv = ["predict", str(world[key]), *_flags(world["ckpt"]), "--route", "auto",
                "--out", str(out)]  # fmt: skip
        if key == "mcap":
            argv += ["--rerun", str(world["root"] / "out.rrd"),
                     "--realsense-bag", str(world["root"] / "out_rs.bag")]  # fmt: skip
        assert main(argv) == 0
        got[key] = _read_out(out)
    return got


def test_recordings_in_labels_and_routes_out(world, outputs):
    stamps = [T0 + i * PERIOD for i in range(6)]
    for key, topics in outputs.items():
        labels, routes = topics["/geomprompt/labels"], topics["/geomprompt/route"]
        assert [_stamp(m) for m in labels] == stamps, key  # one per colour frame, its stamp
        assert {m.header.frame_id for m in labels} == {"camera_color_optical_frame"}
        assert all(m.encoding == "mono8" and (m.height, m.width) == (48, 64) for m in labels)
        assert [m.encoding for m in topics["/geomprompt/overlay"]] == ["rgb8"] * 6
        assert [_stamp(m) for m in topics["/geomprompt/overlay"]] == stamps
        for i, (over, lab) in enumerate(zip(topics["/geomprompt/overlay"], labels)):
            rgb = cv2.imread(str(world["seq"] / "RGB" / f"seq000_{i:05d}.jpg"))[..., ::-1]
            want = _blend(rgb, _image(lab)[..., 0], 4)
            shown = _image(over, 3)[-48:, :64]  # the image part, below a banner, left of a legend
            close = np.abs(shown.astype(int) - want.astype(int)).max(axis=2) <= 1
            assert close.mean() >= 0.95, (key, i, close.mean())
        assert [json.loads(m.data) for m in topics["/geomprompt/classes"]] == [["a", "b", "c", "d"]]
        records = [json.loads(m.data) for m in routes]
        assert [r["depth_paired"] for r in records] == [i not in DROPPED for i in range(6)]
        assert [r["route"] for r in records if not r["depth_paired"]] == ["geomprompt"] * 2
        assert records[DROPPED[0]]["health"]["verdict"] == "missing"
        assert [r["health"]["score"] for r in records if not r["depth_paired"]] == [1.0, 1.0]
        assert all(0.0 <= r["health"]["score"] <= 1.0 for r in records)
        assert {"read", "encode", "health", "prompt", "segmenter"} <= set(records[0]["latency_ms"])
        assert records[0]["depth_dt_ms"] == pytest.approx(3.0)
    a = [np.frombuffer(m.data, np.uint8) for m in outputs["bag"]["/geomprompt/labels"]]
    b = [np.frombuffer(m.data, np.uint8) for m in outputs["mcap"]["/geomprompt/labels"]]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))  # the two formats, the same frames


def test_overlay_lays_over_the_camera_it_was_made_from(world, outputs):
    """The overlay has the colour image's size and frame_id, each pixel the blend of that
    camera pixel and its label's colour; the legend is an image of its own (empty frame_id)."""
    from geomprompt.predict.overlay import palette
    from geomprompt.recordings import RecordingReader

    rgbs = [f.rgb for f in RecordingReader(world["mcap"])]
    topics = outputs["mcap"]
    colours = palette(4).astype(np.float32)
    for rgb, lab, ov, leg in zip(rgbs, topics["/geomprompt/labels"], topics["/geomprompt/overlay"],
                                 topics["/geomprompt/legend"], strict=True):  # fmt: skip
        assert (ov.height, ov.width, ov.step) == (*rgb.shape[:2], 3 * rgb.shape[1])
        assert ov.header.frame_id == lab.header.frame_id == "camera_color_optical_frame"
        labels = np.frombuffer(lab.data, np.uint8).reshape(lab.height, lab.width)
        expect = (rgb.astype(np.float32) * 0.5 + colours[labels] * 0.5).astype(np.uint8)
        np.testing.assert_array_equal(np.frombuffer(ov.data, np.uint8).reshape(rgb.shape), expect)
        assert leg.header.frame_id == "" and _stamp(leg) == _stamp(ov) and leg.encoding == "rgb8"


def test_realsense_bag_of_the_results_played_by_librealsense(world, outputs):
    """``--realsense-bag``: librealsense's playback gives the recording's colour, its paired
    depth (1 mm units; none where it was dropped) and the overlay, frame for frame, stamped as
    the input."""
    pytest.importorskip("pyrealsense2")
    import pyrealsense2 as rs

    from geomprompt.recordings import RecordingReader
    from realsense_playback import play

    got = play(world["root"] / "out_rs.bag", [("color", 0), ("color", 1)])
    got["frames"].update(play(world["root"] / "out_rs.bag", [("depth", 0)])["frames"])
    assert got["sensors"] == ["Stereo Module", "RGB Camera", "Segmentation"]
    assert got["streams"][(rs.stream.color, 1)]["size"] == (64, 48)
    assert got["streams"][(rs.stream.color, 0)]["pinhole"] == (60.0, 60.0, 32.0, 24.0)
    assert got["streams"][(rs.stream.color, 0)]["fps"] == 10
    frames, overlays = got["frames"], outputs["mcap"]["/geomprompt/overlay"]
    for i, (f, ov) in enumerate(zip(RecordingReader(world["mcap"]), overlays, strict=True)):
        ms, rgb, _ = frames[(rs.stream.color, 0, i)]
        assert ms == pytest.approx(f.stamp_ns / 1e6, abs=1e-3)
        np.testing.assert_array_equal(rgb, f.rgb)
        _, overlay, _ = frames[(rs.stream.color, 1, i)]
        np.testing.assert_array_equal(overlay.reshape(-1), np.frombuffer(ov.data, np.uint8))
        if i in DROPPED:
            assert (rs.stream.depth, 0, i) not in frames
            continue
        ms, mm, units = frames[(rs.stream.depth, 0, i)]
        assert ms == pytest.approx(f.stamp_ns / 1e6 + f.depth_dt_ms, abs=1e-3)
        np.testing.assert_array_equal(mm, np.round(np.nan_to_num(f.depth_m) * 1000))
        assert units == pytest.approx(0.001)


def test_millimetre_bag_agrees_with_the_8_bit_dataset_depth(world, outputs):
    """The same frames through the pipeline as a stream (the same routing hysteresis), with
    the dataset's 8-bit depth PNGs read by ``read_depth`` and no depth where it was dropped."""
    from geomprompt.predict import Pipeline
    from geomprompt.predict.io import read_depth, read_image

    ckpt, seq = world["ckpt"], world["seq"]
    pipe = Pipeline.from_checkpoints(
        segmenter="dformer_tiny", segmenter_checkpoint=ckpt / "seg",
        prompt_checkpoint=ckpt / "prompt", recovery_checkpoint=ckpt / "rec", device="cpu",
        route="auto",
    )  # fmt: skip
    # the depth fed to the segmenter (the prompt image on the sensor route), through the API
    fed = {
        f.index: r.prompt
        for f, r, rec in pipe.run_recording(world["bag"])
        if rec["route"] == "sensor"
    }
    pipe.reset_sequence()
    records = [json.loads(m.data) for m in outputs["bag"]["/geomprompt/route"]]
    agree = []
    for i, (msg, record) in enumerate(zip(outputs["bag"]["/geomprompt/labels"], records)):
        stem = f"seq000_{i:05d}"
        depth = None if i in DROPPED else read_depth(seq / "Depth" / f"{stem}.png")
        result = pipe(read_image(seq / "RGB" / f"{stem}.jpg"), depth, sequence=True)
        assert result.route == record["route"], i
        mine = np.frombuffer(msg.data, np.uint8).reshape(48, 64)
        agree.append(float((mine == result.labels).mean()))
        if i in fed:  # millimetres encoded = the dataset's 8-bit map, up to rounding
            diff = np.abs(fed[i].astype(int) - result.prompt.astype(int))
            assert diff.max() <= 1 and (diff == 0).mean() >= 0.9, (
                i,
                diff.max(),
                (diff == 0).mean(),
            )
    print("label agreement per frame:", agree, "sensor-route frames compared:", sorted(fed))
    assert len(agree) == 6 and min(agree) >= 0.99, agree
    assert len(fed) >= 2 and {r["route"] for r in records} >= {"sensor", "geomprompt"}


def test_rerun_file_read_back_by_rerun(world, outputs):
    rrd = _rrd(world["root"] / "out.rrd")
    frames = list(range(6))
    assert rrd["/camera/rgb"]["frame"] == rrd["/camera/segmentation"]["frame"] == frames
    assert rrd["/camera/prompt"]["frame"] == frames
    labels = [_image(m)[..., 0] for m in outputs["mcap"]["/geomprompt/labels"]]
    for i, buf in enumerate(rrd["/camera/segmentation"]["SegmentationImage:buffer"]):
        np.testing.assert_array_equal(np.asarray(buf[0], np.uint8).reshape(48, 64), labels[i])
    depth = rrd["/camera/depth"]
    paired = [i for i in frames if i not in DROPPED]
    assert depth["frame"] == paired  # the frames with paired depth
    for i, buf, meter in zip(paired, depth["DepthImage:buffer"], depth["DepthImage:meter"]):
        mm = cv2.imread(str(world["seq"] / "DepthSensor" / f"seq000_{i:05d}.png"), -1)
        shown = np.frombuffer(bytes(buf[0]), np.float32).reshape(48, 64) / meter[0]  # metres
        np.testing.assert_allclose(shown, mm / 1000.0, rtol=1e-6, atol=1e-7)
    pinhole = rrd["static:/camera"]
    k = np.asarray(pinhole["Pinhole:image_from_camera"][0][0]).reshape(3, 3).T  # column-major
    np.testing.assert_allclose(k, [[60, 0, 32], [0, 60, 24], [0, 0, 1]])
    assert pinhole["Pinhole:resolution"][0][0] == [64.0, 48.0]
    names = [c["class_description"]["info"]["label"]
             for c in pinhole["AnnotationContext:context"][0][0]]  # fmt: skip
    assert names == ["a", "b", "c", "d"]
    records = [json.loads(m.data) for m in outputs["mcap"]["/geomprompt/route"]]
    scores = [v[0] for v in rrd["/route/health_score"]["Scalars:scalars"]]
    assert scores == pytest.approx([r["health"]["score"] for r in records])
    paired_rows = [v[0] for v in rrd["/route/depth_paired"]["Scalars:scalars"]]
    assert paired_rows == [float(i not in DROPPED) for i in frames]
    texts = rrd["/route/route"]["TextLog:text"]
    assert [t[0].split(" ")[0] for t in texts] == [r["route"] for r in records]


def test_depth_units_and_pairing_window_flags(world, tmp_path):
    # a sensor storing quarter millimetres (e.g. an L515: 0.25 mm per unit)
    streams = rgbd_streams(2, unaligned_topic=None)
    for _, fields, _ in streams["/cam/aligned_depth_to_color/image_raw"]:
        fields["data"] = (fields["data"].view("<u2") * 4).view(np.uint8)
    rec = write_recording(tmp_path / "l515.mcap", streams)
    out, rrd = tmp_path / "o.mcap", tmp_path / "o.rrd"
    argv = ["predict", str(rec), *_flags(world["ckpt"]), "--route", "sensor", "--out", str(out),
            "--rerun", str(rrd), "--depth-scale", "0.00025", "--max-dt", "0.004"]  # fmt: skip
    assert main(argv) == 0
    records = [json.loads(m.data) for m in _read_out(out)["/geomprompt/route"]]
    assert [r["depth_paired"] for r in records] == [True, True]  # depth 3 ms after the colour
    depth = _rrd(rrd)["/camera/depth"]
    for i, buf in enumerate(depth["DepthImage:buffer"]):
        metres = np.frombuffer(bytes(buf[0]), np.float32).reshape(48, 64)
        np.testing.assert_allclose(metres, frame_mm(i) / 1000.0, rtol=1e-6, atol=1e-7)


# ------------------------------------------------------------------------------ bad input
def _bad(capsys, argv: list[str], fragment: str) -> str:
    code = main(argv)
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("geomprompt predict: error: ")]
    assert code == 2 and "Traceback" not in err, err
    assert len(lines) == 1 and fragment in lines[0], err
    return lines[0]


def test_bad_topic_encoding_aspect_and_flags_refused_before_work(world, tmp_path, capsys):
    flags = _flags(world["ckpt"])
    out = tmp_path / "o.mcap"
    _bad(capsys, ["predict", str(world["bag"]), *flags, "--depth-topic", "/nope", "--out", str(out)],
         "--depth-topic /nope: no such topic in the recording; its image topics: "
         "/camera/aligned_depth_to_color/image_raw (16UC1, 4 messages); "
         "/camera/color/image_raw (bgr8, 6 messages); "
         "/camera/depth/image_rect_raw (16UC1, 6 messages)")  # fmt: skip
    yuv = {"/c/color": [(T0, image_fields(np.zeros((48, 64, 2), np.uint8), "yuv422"))]}
    bad_enc = write_recording(tmp_path / "yuv.bag", yuv)
    _bad(capsys, ["predict", str(bad_enc), *flags, "--color-topic", "/c/color", "--out", str(out)],
         "colour encoding 'yuv422' is not supported: supported are rgb8, bgr8, rgba8, bgra8, mono8")  # fmt: skip
    square = write_recording(tmp_path / "sq.bag", rgbd_streams(2, depth_hw=(48, 48)))
    _bad(capsys, ["predict", str(square), *flags, "--out", str(out)],
         "depth 48x48 and colour 48x64 (HxW) have different aspect ratios")  # fmt: skip
    _bad(capsys, ["predict", str(world["bag"]), *flags[:4], "--out", str(out)],
         "frames without paired depth")  # fmt: skip
    assert not out.exists()


def test_output_exists_refused_without_force(world, tmp_path, capsys):
    out = tmp_path / "o.mcap"
    out.write_bytes(b"mine")
    argv = ["predict", str(world["mcap"]), *_flags(world["ckpt"]), "--max-frames", "1",
            "--route", "auto", "--out", str(out)]  # fmt: skip
    _bad(capsys, argv, f"{out} exists and would be replaced: pass --force")
    assert out.read_bytes() == b"mine"
    assert main([*argv, "--force"]) == 0
    assert len(_read_out(out)["/geomprompt/labels"]) == 1


def test_truncated_recording_keeps_a_valid_output_of_the_frames_done(world, tmp_path, capsys):
    full = write_recording(tmp_path / "full.bag", rgbd_streams(5))
    data = full.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    out = tmp_path / "o.mcap"
    line = _bad(capsys, ["predict", str(cut), *_flags(world["ckpt"]), "--route", "auto",
                         "--out", str(out)], "ends inside a record")  # fmt: skip
    n = int(line.split(" holds the ")[1].split()[0])
    assert 1 <= n < 5 and f"{out} holds the {n} frames" in line
    assert len(_read_out(out)["/geomprompt/labels"]) == n  # finished: index and summary


def test_no_depth_topic_and_resized_depth_said_once(world, tmp_path, capsys):
    streams = rgbd_streams(3)
    del streams["/cam/aligned_depth_to_color/image_raw"], streams["/cam/depth/image_rect_raw"]
    colour_only = write_recording(tmp_path / "c.mcap", streams)
    out = tmp_path / "o.mcap"
    assert main(["predict", str(colour_only), *_flags(world["ckpt"]), "--route", "auto",
                 "--out", str(out)]) == 0  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("no depth topic: every frame is segmented from RGB") == 1, err
    routes = [json.loads(m.data)["route"] for m in _read_out(out)["/geomprompt/route"]]
    assert routes == ["geomprompt"] * 3
    half = write_recording(tmp_path / "h.bag", rgbd_streams(2, depth_hw=(24, 32)))
    folder = tmp_path / "bagout"
    assert main(["predict", str(half), *_flags(world["ckpt"]), "--route", "auto",
                 "--out", str(folder)]) == 0  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("depth resized to the colour (nearest)") == 1, err
    summary = json.loads((folder / "h.json").read_text())
    assert [f["depth_paired"] for f in summary["frames"]] == [True, True]
    assert (folder / "h" / "metadata.yaml").is_file()  # a ROS 2 bag folder
    from geomprompt.recordings.bag import open_recording

    with open_recording(folder / "h") as rec:  # read back through its metadata.yaml
        assert {t.topic: t.count for t in rec.topics}["/geomprompt/labels"] == 2


def test_colour_video_as_depth_and_every_depth_file_checked(world, tmp_path, capsys):
    flags = _flags(world["ckpt"])
    rng = np.random.default_rng(0)
    for name in ("v.avi", "colour.avi"):
        vw = cv2.VideoWriter(str(tmp_path / name), cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 48))
        for _ in range(2):
            vw.write(rng.integers(0, 255, (48, 64, 3), np.uint8))
        vw.release()
    out = tmp_path / "o"
    _bad(capsys, ["predict", str(tmp_path / "v.avi"), "--depth", str(tmp_path / "colour.avi"),
                  *flags, "--out", str(out)], "is a colour video")  # fmt: skip
    imgs, depths = tmp_path / "imgs", tmp_path / "depths"
    imgs.mkdir()
    depths.mkdir()
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), np.uint8)).save(imgs / f"{i}.png")
        grey = np.full((48, 64), 40 * i + 10, np.uint8)
        d = rng.integers(0, 255, (48, 64, 3), np.uint8) if i == 2 else grey
        Image.fromarray(d).save(depths / f"{i}.png")
    _bad(capsys, ["predict", str(imgs), "--depth", str(depths), *flags, "--out", str(out)],
         "2.png is a colour image")  # fmt: skip
    assert not out.exists()  # refused before any frame


def test_route_sensor_on_a_recording_feeds_zeros_where_depth_was_dropped(world, tmp_path):
    # a recording carries its own depth: --route sensor needs no --depth, and a frame whose depth
    # message was dropped is fed the missing-depth input (said in its record), not an error
    out = tmp_path / "sensor.mcap"
    argv = ["predict", str(world["mcap"]), *_flags(world["ckpt"]), "--route", "sensor",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    records = [json.loads(m.data) for m in _read_out(out)["/geomprompt/route"]]
    assert [r["route"] for r in records] == ["sensor"] * 6
    unpaired = [r for r in records if not r["depth_paired"]]
    assert len(unpaired) == len(DROPPED)
    assert all("all-zero depth" in r["health"]["reason"] for r in unpaired)
    assert not any("all-zero depth" in r["health"]["reason"] for r in records if r["depth_paired"])
