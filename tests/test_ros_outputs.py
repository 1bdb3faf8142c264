"""The recordings ``predict`` writes, checked as ROS 2 tools read them: the bag folder's
``metadata.yaml`` against rosbag2's own reader, the MCAP file as rosbag2's MCAP storage and
Foxglove read it, and the overlay's geometry (it lays over the camera image)."""

from __future__ import annotations

import json
from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch
import yaml

from geomprompt.predict.overlay import palette
from geomprompt.predict.result import PipelineResult
from geomprompt.predict.saving import overlay_and_legend
from geomprompt.recordings.writer import TOPICS, RecordingWriter

pytest.importorskip("mcap_ros2")

CLASSES = ["wall", "floor", "chair"]
T0 = 1_700_000_000 * 10**9

# What rosbag2's reader requires of metadata.yaml, by the version a bag declares: the fields
# ``YAML::convert<...>::decode`` reads with ``node[...].as<T>()`` (a missing field or another
# type throws) from the version it reads them. ``None``: read at every version.
_BAG = {  # convert<BagMetadata>::decode
    "version": (None, int), "storage_identifier": (None, str), "duration": (None, "ns"),
    "starting_time": (None, "epoch"), "message_count": (None, int),
    "topics_with_message_count": (None, "topics"), "relative_file_paths": (None, "strings"),
    "compression_format": (3, str), "compression_mode": (3, str), "files": (5, "files"),
    "custom_data": (6, "custom"), "ros_distro": (8, str),
}  # fmt: skip
_TOPIC = {  # convert<TopicMetadata>::decode
    "name": (None, str), "type": (None, str), "serialization_format": (None, str),
    "offered_qos_profiles": (4, "qos"), "type_description_hash": (7, str),
}  # fmt: skip
_FILE = {"path": str, "starting_time": "epoch", "duration": "ns", "message_count": int}
_QOS_TIMES = ("deadline", "lifespan", "liveliness_lease_duration")


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check(value: object, kind: object, where: str, version: int) -> None:
    """``value`` decodes as ``kind`` (a Python type or one of rosbag2's structures)."""
    if kind is int:
        assert _is_int(value), f"{where}: {value!r} is not an integer"
    elif isinstance(kind, type):
        assert isinstance(value, kind), f"{where}: {value!r} is not a {kind.__name__}"
    elif kind == "ns":
        assert set(value) == {"nanoseconds"} and _is_int(value["nanoseconds"]), where
    elif kind == "epoch":
        assert set(value) == {"nanoseconds_since_epoch"}, where
        assert _is_int(value["nanoseconds_since_epoch"]), where
    elif kind == "strings":
        assert isinstance(value, list) and all(isinstance(x, str) for x in value), where
    elif kind == "custom":  # unordered_map<string, string>: a mapping (or null when empty)
        assert value is None or isinstance(value, dict), where
        assert all(isinstance(v, str) for v in (value or {}).values()), where
    elif kind == "files":
        for f in value:
            for key, k in _FILE.items():
                assert key in f, f"{where}: a file lacks {key}"
                _check(f[key], k, f"{where}.{key}", version)
    elif kind == "topics":
        for t in value:
            assert _is_int(t["message_count"]), where
            for key, (since, k) in _TOPIC.items():
                if since is None or version >= since:
                    assert key in t["topic_metadata"], f"{where}: a topic lacks {key}"
                    _check(t["topic_metadata"][key], k, f"{where}.{key}", version)
    elif kind == "qos":
        _check_qos(value, where, version)
    else:
        raise AssertionError(f"unknown kind {kind}")


def _check_qos(value: object, where: str, version: int) -> None:
    """Up to version 8 a YAML string (empty: no profiles) holding a list of profiles whose
    policies are integers (qos.cpp, ``convert<rclcpp::QoS>::decode``); from 9 the list itself
    with the policies by name."""
    if version < 9:
        assert isinstance(value, str), f"{where}: version {version} reads it as a string"
        profiles = yaml.safe_load(value) if value else []
    else:
        profiles = value
    assert isinstance(profiles, list), where
    for p in profiles:
        for key in ("history", "reliability", "durability", "liveliness"):
            assert _is_int(p[key]) if version < 9 else isinstance(p[key], str), f"{where}.{key}"
        assert _is_int(p["depth"]) and isinstance(p["avoid_ros_namespace_conventions"], bool)
        for key in _QOS_TIMES:
            assert set(p[key]) == {"sec", "nsec"} and all(_is_int(v) for v in p[key].values())


def check_rosbag2_metadata(info: dict) -> None:
    """``info`` (the ``rosbag2_bagfile_information`` mapping) holds every field rosbag2's
    reader requires for the version it declares, each of the type it reads.

    Source: ros2/rosbag2 (rolling, as in jazzy), rosbag2_storage/include/rosbag2_storage/
    yaml.hpp (``convert<BagMetadata>``, ``convert<TopicMetadata>``, ``convert<FileInformation>``
    ``::decode``), rosbag2_storage/src/rosbag2_storage/qos.cpp (``to_rclcpp_qos_vector``,
    ``convert<rclcpp::QoS>::decode``) and rosbag2_storage/src/rosbag2_storage/metadata_io.cpp
    (``read_metadata``: the ``rosbag2_bagfile_information`` key); humble's yaml.hpp reads the
    same fields up to its version 5, ``offered_qos_profiles`` as a string that
    rosbag2_transport/src/rosbag2_transport/qos.cpp decodes with the policies as integers."""
    version = info["version"]
    assert _is_int(version) and 1 <= version <= 9, version
    for key, (since, kind) in _BAG.items():
        if since is None or version >= since:
            assert key in info, f"version {version} requires {key}"
            _check(info[key], kind, key, version)


def _write(path, frames: int = 3):
    """A recording of ``frames`` 48x64 frames written by :class:`RecordingWriter`."""
    rng = np.random.default_rng(0)
    with RecordingWriter(path, CLASSES) as w:
        for i in range(frames):
            hdr = NS(stamp=NS(sec=T0 // 10**9, nanosec=i * 10**8), frame_id="cam_optical")
            labels = rng.integers(0, 3, (48, 64), dtype=np.uint8)
            overlay = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
            legend = np.full((76, 380, 3), 255, np.uint8)
            w.write(NS(log_ns=T0 + i * 10**8, header=hdr), labels, overlay, legend, {"i": i})
    return path


def test_bag_folder_metadata_is_what_rosbag2_reads(tmp_path):
    bag = _write(tmp_path / "seg")
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())
    info = doc["rosbag2_bagfile_information"]
    check_rosbag2_metadata(info)
    assert info["version"] == 8 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["seg.mcap"] and (bag / "seg.mcap").is_file()
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}  # fmt: skip
    assert counts == {t: 1 if k == "classes" else 3 for k, t in TOPICS.items()}
    assert info["message_count"] == sum(counts.values()) == info["files"][0]["message_count"]
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0
    assert info["duration"]["nanoseconds"] == 2 * 10**8
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    hashes = {t["topic_metadata"]["type"]: t["topic_metadata"]["type_description_hash"]
              for t in info["topics_with_message_count"]}  # fmt: skip
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    assert hashes == {m: jazzy.hash_rihs01(m) for m in hashes}  # the hashes Jazzy computes
    with AnyReader([bag]) as reader:  # the bag reads back through its metadata.yaml
        got = {c.topic: c.msgcount for c in reader.connections}
        assert got == counts
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert sum(m.__msgtype__ == "sensor_msgs/msg/Image" for m in msgs) == 9


def test_mcap_is_laid_out_as_rosbag2_and_foxglove_read_it(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = _write(tmp_path / "seg")
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in info["topics_with_message_count"]}  # fmt: skip
    for path in (bag / "seg.mcap", _write(tmp_path / "one.mcap")):
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            assert reader.get_header().profile == "ros2"
            summary = reader.get_summary()
            assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
            assert {s.name for s in summary.schemas.values()} == {
                "sensor_msgs/msg/Image", "std_msgs/msg/String"}  # fmt: skip
            for ch in summary.channels.values():
                assert ch.message_encoding == "cdr"
                assert ch.metadata["offered_qos_profiles"] == qos[ch.topic]["offered_qos_profiles"]
                assert ch.metadata["topic_type_hash"] == qos[ch.topic]["type_description_hash"]
            records = {m.name: m.metadata for m in reader.iter_metadata()}
            check_rosbag2_metadata(yaml.safe_load(records["rosbag2"]["serialized_metadata"]))
            by_topic: dict[str, list] = {}
            for _, channel, _, msg in reader.iter_decoded_messages():
                by_topic.setdefault(channel.topic, []).append(msg)
    classes = qos[TOPICS["classes"]]["offered_qos_profiles"]
    assert yaml.safe_load(classes)[0]["durability"] == 1  # transient local: latched
    assert [json.loads(m.data) for m in by_topic[TOPICS["classes"]]] == [CLASSES]
    assert [json.loads(m.data)["i"] for m in by_topic[TOPICS["route"]]] == [0, 1, 2]
    assert {m.header.frame_id for m in by_topic[TOPICS["overlay"]]} == {"cam_optical"}
    assert {m.header.frame_id for m in by_topic[TOPICS["legend"]]} == {""}


def _result(h: int, w: int, route: str | None) -> PipelineResult:
    labels = np.zeros((h, w), np.int64)
    labels[:, w // 2 :] = 1
    labels[h // 2 :, : w // 4] = 2
    health = {"health": {"verdict": "degraded", "kind": "scale_shift", "severity": 0.9}}
    return PipelineResult(labels, torch.zeros(3, h, w), np.zeros((h, w), np.uint8), "geomprompt",
                          CLASSES, route=route, health=health if route else None)  # fmt: skip


@pytest.mark.parametrize("route", [None, "geomprompt"])
def test_overlay_lays_over_the_camera_pixel_for_pixel(route):
    """At a 640x480 camera the overlay is 640x480, each pixel the blend of the camera pixel and
    its own class colour; the legend (and route banner) is an image of its own."""
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    result = _result(480, 640, route)
    overlay, legend = overlay_and_legend(result, rgb)
    assert overlay.shape == (480, 640, 3) and overlay.dtype == np.uint8
    colours = palette(len(CLASSES))[result.labels].astype(np.float32)
    expect = (rgb.astype(np.float32) * 0.5 + colours * 0.5).astype(np.uint8)
    np.testing.assert_array_equal(overlay, expect)
    assert legend.shape == ((508 if route else 480), 380, 3)


def test_writer_refuses_an_overlay_of_another_size(tmp_path):
    with RecordingWriter(tmp_path / "x.mcap", CLASSES) as w:
        hdr = NS(stamp=NS(sec=1, nanosec=0), frame_id="cam")
        with pytest.raises(ValueError, match="overlay is 810x508 but the labels are 640x480"):
            w.write(NS(log_ns=1, header=hdr), np.zeros((480, 640), np.uint8),
                    np.zeros((508, 810, 3), np.uint8), np.zeros((4, 4, 3), np.uint8), {})  # fmt: skip
