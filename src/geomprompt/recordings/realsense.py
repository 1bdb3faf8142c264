"""The recordings librealsense itself writes (RealSense Viewer, ``rs-record``, pyrealsense2's
``recorder``), both generations of its layout:

* **ROS 1** ``.bag`` (librealsense 2.5x up to 2.56): ``/device_N/sensor_M/<Stream>_K/image/data``
  ``sensor_msgs/Image`` (depth ``mono16``), whose messages carry 4 bytes beyond their declared
  definition (the frame's depth units, a float32 after ``data``); the header stamp is the
  sensor's timestamp; stream profiles in ``.../info`` (``realsense_msgs/StreamInfo``),
  intrinsics in ``.../info/camera_info``, the depth units in
  ``/device_N/sensor_M/option/Depth_Units/value`` (``std_msgs/Float32``), frame metadata as one
  ``diagnostic_msgs/KeyValue`` per field on ``.../image/metadata``.
* **rosbag2** ``.db3`` (librealsense 2.57 on): a bare SQLite file (no ``metadata.yaml``, no type
  definitions: ROS 2 Humble's), colour on ``.../image/data/compressed``
  (``CompressedImage`` PNG), depth on ``.../image/data/compressedDepth``; the header stamp is
  the time since the recording began, the sensor's timestamp (milliseconds) only in the
  ``.../image/metadata`` ``std_msgs/String`` of each frame (``key=value;...``, with
  ``depth_units=``); profiles, intrinsics and options as ``key=value`` strings, plus a
  ``CameraInfo`` per frame on ``.../image/camera_info``.

:func:`layout` tells them apart; :func:`ros1_image` decodes a ROS 1 ``Image`` with the extra
field; :func:`stream_facts` gathers units, profiles and the metadata topics; a stream's
CameraInfo is the one under its prefix (:func:`stream_prefix`).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

from geomprompt.recordings.bag import TopicInfo

__all__ = [
    "IMAGE_TOPIC",
    "StreamFacts",
    "keyvalues",
    "layout",
    "ros1_image",
    "sensor_stamp_ns",
    "stream_facts",
    "stream_prefix",
]

#: A RealSense image topic: ``/device_N/sensor_M/<Stream>_K/image/data[/compressed...]``.
IMAGE_TOPIC = re.compile(
    r"^(/device_\d+/sensor_\d+/)(Color|Depth|Infrared|Fisheye)_\d+/image/data"
    r"(/compressed|/compressedDepth)?$"
)


_STREAM_INFO = re.compile(r"^/device_\d+/sensor_\d+/[A-Za-z]+_\d+/info$")


def stream_prefix(topic: str) -> str | None:
    """``/device_0/sensor_1/Color_0/`` for a RealSense image topic, else ``None``."""
    m = IMAGE_TOPIC.match(topic)
    return None if m is None else topic[: topic.index("/image/data") + 1]


def layout(topics: list[TopicInfo]) -> str | None:
    """``"realsense-ros1"``, ``"realsense-rosbag2"`` or ``None`` (not librealsense's layout)."""
    names = {t.topic for t in topics}
    if "/file_version" not in names or not any(IMAGE_TOPIC.match(n) for n in names):
        return None
    compressed = any(n.endswith(("/image/data/compressed", "/image/data/compressedDepth"))
                     for n in names)  # fmt: skip
    strings = any(t.topic.endswith("/image/metadata") and t.msgtype == "std_msgs/msg/String"
                  for t in topics)  # fmt: skip
    return "realsense-rosbag2" if compressed or strings else "realsense-ros1"


def keyvalues(text: str) -> dict[str, str]:
    """``"a=1;b=x;"`` -> ``{"a": "1", "b": "x"}`` (librealsense's rosbag2 strings)."""
    out = {}
    for part in str(text).split(";"):
        key, eq, value = part.partition("=")
        if eq:
            out[key.strip()] = value.strip()
    return out


def sensor_stamp_ns(msg: Any) -> int | None:
    """The sensor timestamp (ns) of a rosbag2 ``.../image/metadata`` string (``timestamp=`` in
    milliseconds), or ``None``."""
    value = keyvalues(getattr(msg, "data", "")).get("timestamp")
    try:
        return None if value is None else int(round(float(value) * 1e6))
    except ValueError:
        return None


def ros1_image(raw: bytes) -> SimpleNamespace:
    """A ROS 1 ``sensor_msgs/Image`` as librealsense 2.5x writes it (``depth_units`` float32
    after ``data``, tolerated when absent) -> an object with the ROS 2 field names
    (``header.stamp.sec/nanosec``, ``header.frame_id``, ``height``, ``width``, ``encoding``,
    ``is_bigendian``, ``step``, ``data``) and ``depth_units`` (``None`` when absent)."""
    b = memoryview(bytes(raw))
    try:
        _seq, sec, nsec, n = struct.unpack_from("<IIII", b, 0)
        o = 16 + n
        frame_id = bytes(b[16:o]).decode("utf-8", "replace")
        h, w, n = struct.unpack_from("<III", b, o)
        o += 12
        encoding = bytes(b[o : o + n]).decode("ascii", "replace")
        o += n
        big, step, n = struct.unpack_from("<BII", b, o)
        o += 9
        if o + n > len(b):
            raise ValueError("data runs past the message")
        data = bytes(b[o : o + n])
        o += n
    except (struct.error, ValueError) as err:
        raise ValueError(f"not a ROS 1 sensor_msgs/Image ({err})") from None
    units = struct.unpack_from("<f", b, o)[0] if len(b) - o >= 4 else None
    stamp = SimpleNamespace(sec=sec, nanosec=nsec)
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp, frame_id=frame_id), height=h,
                           width=w, encoding=encoding, is_bigendian=big, step=step, data=data,
                           depth_units=units)  # fmt: skip


@dataclass
class StreamFacts:
    """What a librealsense recording says about its streams.

    Attributes:
        layout: :func:`layout`'s answer; depth_units: metres per depth unit from the depth
            sensor's ``Depth_Units`` option (``None``: not recorded); profiles: stream name
            (``Color_0``) -> ``{"encoding", "fps"}``; metadata: image topic -> its metadata
            topic.
    """

    layout: str
    depth_units: float | None = None
    profiles: dict[str, dict[str, Any]] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)


def stream_facts(rec: Any, kind: str, depth_topic: str | None) -> StreamFacts:
    """Units, profiles, metadata and CameraInfo topics of the librealsense recording ``rec``
    (an open :class:`~geomprompt.recordings.bag.Recording` of layout ``kind``)."""
    topics = rec.topics
    facts = StreamFacts(kind)
    names = {t.topic: t for t in topics}
    for t in topics:
        prefix = stream_prefix(t.topic)
        if prefix is not None and prefix + "image/metadata" in names:
            facts.metadata[t.topic] = prefix + "image/metadata"
    wanted = [t.topic for t in topics if _STREAM_INFO.match(t.topic)]
    units_topic = None
    if depth_topic is not None and stream_prefix(depth_topic):
        sensor = depth_topic.split("/")[1:3]
        units_topic = f"/{sensor[0]}/{sensor[1]}/option/Depth_Units/value"
        wanted += [units_topic] if units_topic in names else []
    for m in rec.messages(wanted):
        msg = m.decode()
        if m.topic == units_topic:
            value = getattr(msg, "data", None)
            try:
                facts.depth_units = float(value) if value is not None else None
            except ValueError:
                pass
            continue
        stream = m.topic.split("/")[-2]
        if hasattr(msg, "fps"):
            facts.profiles[stream] = {"encoding": str(msg.encoding), "fps": int(msg.fps)}
        else:
            kv = keyvalues(getattr(msg, "data", ""))
            if "fps" in kv:
                facts.profiles[stream] = {"encoding": kv.get("encoding", "?"),
                                          "fps": int(float(kv["fps"]))}  # fmt: skip
    return facts
