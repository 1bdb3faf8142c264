"""Recordings that read without a word today but pair wrongly, and the errors that pointed
at the wrong thing: each is one clear error (or a note where the input is legitimate but
suspicious), said when the reader is built, before any model loads."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from geomprompt.cli import main
from geomprompt.recordings import RecordingOptions, RecordingReader
from test_recordings_fixtures import PERIOD, T0, image_fields, rgbd_streams, write_recording

COLOUR, DEPTH = "/cam/color/image_raw", "/cam/aligned_depth_to_color/image_raw"


def _refused(path, fragment: str, **options) -> str:
    with pytest.raises(ValueError) as err:
        RecordingReader(path, RecordingOptions(**options))
    assert fragment in str(err.value), err.value
    return str(err.value)


def test_depth_topic_equal_to_the_colour_topic_is_refused(tmp_path):
    rec = write_recording(tmp_path / "r.bag", rgbd_streams(2))
    text = _refused(rec, f"--depth-topic {COLOUR} is also the colour topic", depth_topic=COLOUR)
    assert f"{DEPTH} (16UC1, 2 messages)" in text  # the listing names the depth topic to use


def test_float_depth_of_only_negative_values_is_refused(tmp_path):
    streams = rgbd_streams(2)
    negated = np.full((48, 64), -1.5, np.float32)
    negated[0, :4] = np.nan  # holes stay holes
    streams[DEPTH] = [(t, image_fields(negated, "32FC1")) for t, *_ in streams[DEPTH]]
    rec = write_recording(tmp_path / "neg.bag", streams)
    _refused(rec, f"depth topic {DEPTH}: depth holds only negative values (-1.5..-1.5)")


def test_one_stamp_on_every_colour_frame_is_refused_and_repeats_are_said(tmp_path):
    streams = rgbd_streams(4)
    same = {**streams, COLOUR: [(T0, f) for _, f, *_ in streams[COLOUR]]}
    rec = write_recording(tmp_path / "same.bag", same)
    _refused(rec, f"the first 4 colour frames of {COLOUR} all have the stamp {T0} ns")
    # one repeated stamp: legitimate but suspicious, said once (when built and while read)
    repeat = dict(streams)
    repeat[COLOUR] = [(T0 + min(i, 2) * PERIOD, f) for i, (_, f, *_) in enumerate(streams[COLOUR])]
    reader = RecordingReader(write_recording(tmp_path / "rep.bag", repeat))
    assert any("1 of the first 4 colour frames" in n for n in reader.notes), reader.notes
    frames = list(reader)
    assert frames[2].depth_paired and frames[3].depth_paired  # the same depth message, said
    assert any("repeat the previous frame's stamp" in n for n in reader.notes), reader.notes


def test_depth_stamped_an_hour_off_is_refused_with_the_offset(tmp_path):
    streams = rgbd_streams(4)
    streams[DEPTH] = [(t + 3600 * 10**9, f) for t, f, *_ in streams[DEPTH]]
    rec = write_recording(tmp_path / "hour.bag", streams)
    text = _refused(rec, f"none of the first 4 colour frames of {COLOUR} has a depth message")
    assert "the closest depth stamp lies +3599.703 s from a colour stamp" in text
    # depth that starts later than the colour (a sensor warming up) still pairs
    late = rgbd_streams(6, drop=(0, 1, 2))
    assert [f.depth_paired for f in RecordingReader(write_recording(tmp_path / "l.bag", late))] == [
        False, False, False, True, True, True
    ]  # fmt: skip


def test_max_dt_beyond_a_second_refused_and_wider_than_the_period_said(tmp_path):
    rec = write_recording(tmp_path / "r.bag", rgbd_streams(3))
    _refused(rec, "--max-dt 1e+09: expected seconds in (0, 1]", max_dt=1e9)
    reader = RecordingReader(rec, RecordingOptions(max_dt=0.5))  # 10 fps: a 0.1 s period
    assert any("--max-dt 0.5 s is wider than the colour period (0.1 s)" in n for n in reader.notes)
    assert not RecordingReader(rec, RecordingOptions(max_dt=0.04)).notes


@pytest.mark.parametrize("suffix", [".db3", ".rrd", ".bag"])
def test_predict_out_named_like_a_file_it_does_not_write(tmp_path, capsys, suffix):
    rec = write_recording(tmp_path / "r.bag", rgbd_streams(2))
    out = tmp_path / f"out{suffix}"
    argv = ["predict", str(rec), "--segmenter", "dformer_tiny", "--segmenter-checkpoint",
            str(tmp_path / "seg"), "--prompt-checkpoint", str(tmp_path / "p"), "--out", str(out)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"geomprompt predict: error: --out {out}: predict does not write {suffix} files" in err
    assert not out.exists()


# ------------------------------------------------------------------------------ the texts
def test_cut_bag_is_called_cut_not_missing_its_colour_topic(tmp_path):
    data = write_recording(tmp_path / "full.bag", rgbd_streams(5)).read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 10])
    text = _refused(cut, f"{cut} is cut short or damaged (cut.bag has no readable index")
    assert "no whole image message lies before the damage" in text
    assert "--color-topic" not in text


def test_bayer_colour_is_demosaiced_and_other_encodings_named(tmp_path):
    yy, xx = np.mgrid[0:48, 0:64]
    rgb = np.stack([xx * 4, yy * 5, 255 - xx * 3], axis=2).astype(np.uint8)  # smooth ramps
    mosaic = np.empty((48, 64), np.uint8)  # R G / G B
    mosaic[0::2, 0::2], mosaic[0::2, 1::2] = rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1]
    mosaic[1::2, 0::2], mosaic[1::2, 1::2] = rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]
    topic = "/camera/image_raw"  # a name that does not say colour
    rec = write_recording(tmp_path / "b.bag", {topic: [(T0, image_fields(mosaic, "bayer_rggb8"))]})
    (frame,) = list(RecordingReader(rec))
    err = np.abs(frame.rgb.astype(int) - rgb)[2:-2, 2:-2].mean()
    swapped = np.abs(frame.rgb[..., ::-1].astype(int) - rgb)[2:-2, 2:-2].mean()
    assert err < 3 and swapped > 50, (err, swapped)
    yuv = {topic: [(T0, image_fields(np.zeros((48, 64, 2), np.uint8), "yuv422"))]}
    text = _refused(write_recording(tmp_path / "y.bag", yuv), f"{topic} (yuv422) is in an encoding")
    assert "bayer_rggb8" in text and "name it with --color-topic" not in text


def test_bag_folder_without_metadata_is_named_as_such(tmp_path, capsys):
    folder = tmp_path / "bag"
    folder.mkdir()
    shutil.copy(write_recording(tmp_path / "r.mcap", rgbd_streams(2)), folder / "bag_0.mcap")
    argv = ["predict", str(folder), "--segmenter", "dformer_tiny", "--segmenter-checkpoint",
            str(tmp_path / "seg"), "--prompt-checkpoint", str(tmp_path / "p"), "--out", str(tmp_path / "o.mcap")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{folder} holds bag_0.mcap but no metadata.yaml" in err, err
    assert "--out" not in err.splitlines()[0]


def test_camera_info_topic_not_found_lists_camera_info_topics(tmp_path):
    rec = write_recording(tmp_path / "r.bag", rgbd_streams(2))
    text = _refused(rec, "--camera-info-topic /nope: no such topic", camera_info_topic="/nope")
    assert "it has no sensor_msgs/CameraInfo topic" in text and COLOUR not in text
