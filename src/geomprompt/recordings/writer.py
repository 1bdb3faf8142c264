"""Writing the segmentation back as a ROS 2 recording (MCAP storage, CDR messages).

Per colour frame, with the colour frame's stamp and receive time:

* ``/geomprompt/labels``: ``sensor_msgs/Image`` ``mono8``, the class index per pixel;
* ``/geomprompt/overlay``: ``sensor_msgs/Image`` ``rgb8``, the colour overlay, of the colour
  image's size, so that a viewer lays both over the camera (both carry its ``frame_id``);
* ``/geomprompt/legend``: ``sensor_msgs/Image`` ``rgb8``, the classes present (and the route
  banner when routed), an image of its own: its ``frame_id`` is empty;
* ``/geomprompt/route``: ``std_msgs/String``, JSON with the route, the health verdict, kind and
  score, whether depth was paired (and its dt) and the latency per stage in ms;

and once, with the first frame, ``/geomprompt/classes``: ``std_msgs/String``, the JSON list of
class names (offered transient local, latched). ``OUT.mcap`` is one file; an ``OUT`` folder is
a ROS 2 bag (``OUT/OUT.mcap`` and ``metadata.yaml``, written when the recording is closed). The
file is laid out as rosbag2's MCAP storage writes it (profile ``ros2``, ``ros2msg`` schemas,
``cdr`` channels with their QoS and type hash, a ``rosbag2`` metadata record:
:mod:`.rosbag2_info`). Every frame is flushed as its own MCAP chunk, so a killed run leaves a
file whose frames up to the last flushed one are readable (by this package's reader, or after
``mcap recover``; a bag folder without ``metadata.yaml`` by ``ros2 bag reindex``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.recordings.rosbag2_info import TopicRecord, bag_information, offered_qos

__all__ = ["TOPICS", "RecordingWriter"]

TOPICS = {
    "labels": "/geomprompt/labels",
    "overlay": "/geomprompt/overlay",
    "legend": "/geomprompt/legend",
    "route": "/geomprompt/route",
    "classes": "/geomprompt/classes",
}
_IMAGE, _STRING = "sensor_msgs/msg/Image", "std_msgs/msg/String"
_TYPES = {k: _STRING if k in ("route", "classes") else _IMAGE for k in TOPICS}


class RecordingWriter:
    """``RecordingWriter(path, class_names)``; :meth:`write` per frame, :meth:`close` at the
    end (a context manager). ``path`` ends in ``.mcap`` (one file) or is a bag folder."""

    def __init__(self, path: str | Path, class_names: list[str]) -> None:
        from geomprompt.extras import require

        require("mcap", "writing --out as a recording")
        require("rosbags", "writing --out as a recording")
        from mcap.writer import CompressionType, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.folder = None if self.path.suffix.lower() == ".mcap" else self.path
        file = self.path if self.folder is None else self.path / f"{self.path.name}.mcap"
        if self.folder is not None:
            self.folder.mkdir(parents=True)
        self.file = file
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self._stream = open(file, "xb")
        self._mcap = Writer(self._stream, compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2", library="geomprompt")
        self._channels: dict[str, int] = {}
        self._qos = {k: offered_qos(latched=k == "classes") for k in TOPICS}
        schemas = {}
        for msgtype in (_IMAGE, _STRING):
            text = self.ts.generate_msgdef(msgtype, ros_version=2)[0]
            schemas[msgtype] = self._mcap.register_schema(msgtype, "ros2msg", text.encode())
        for key, topic in TOPICS.items():
            meta = {"offered_qos_profiles": self._qos[key],
                    "topic_type_hash": self.ts.hash_rihs01(_TYPES[key])}  # fmt: skip
            self._channels[key] = self._mcap.register_channel(
                topic, "cdr", schemas[_TYPES[key]], metadata=meta
            )
        self.frames = 0
        self.counts = dict.fromkeys(TOPICS, 0)
        self._start = self._end = None
        self._classes = self._string(json.dumps(list(class_names)))

    def _string(self, text: str) -> bytes:
        return self.ts.serialize_cdr(self.ts.types[_STRING](data=text), _STRING)

    def _image(self, header: Any, arr: np.ndarray, encoding: str) -> bytes:
        h, w = arr.shape[:2]
        ch = 1 if arr.ndim == 2 else arr.shape[2]
        msg = self.ts.types[_IMAGE](
            header=header, height=h, width=w, encoding=encoding, is_bigendian=0,
            step=w * ch, data=np.ascontiguousarray(arr, np.uint8).reshape(-1),
        )  # fmt: skip
        return self.ts.serialize_cdr(msg, _IMAGE)

    def _header(self, header: Any, frame_id: str | None = None) -> Any:
        """``header`` copied (its stamp; its frame_id unless ``frame_id`` is given)."""
        t = self.ts.types
        stamp = t["builtin_interfaces/msg/Time"](sec=int(header.stamp.sec),
                                                 nanosec=int(header.stamp.nanosec))  # fmt: skip
        frame = str(header.frame_id) if frame_id is None else frame_id
        return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def _put(self, key: str, log_ns: int, data: bytes) -> None:
        self._mcap.add_message(self._channels[key], log_time=log_ns, data=data, publish_time=log_ns)
        self.counts[key] += 1
        self._start = log_ns if self._start is None else min(self._start, log_ns)
        self._end = log_ns if self._end is None else max(self._end, log_ns)

    def write(
        self,
        frame: Any,
        labels: np.ndarray,
        overlay: np.ndarray,
        legend: np.ndarray,
        route: dict[str, Any],
    ) -> None:
        """One frame: ``frame`` a :class:`~geomprompt.recordings.reader.RecordedFrame`,
        ``labels`` ``(H, W)`` class indices < 256, ``overlay`` ``(H, W, 3)`` uint8 RGB (the
        colour image's size), ``legend`` ``(h, w, 3)`` uint8 RGB, ``route`` the JSON-ready route
        record; flushed as one chunk."""
        if overlay.shape[:2] != labels.shape[:2]:
            raise ValueError(
                f"the overlay is {overlay.shape[1]}x{overlay.shape[0]} but the labels are "
                f"{labels.shape[1]}x{labels.shape[0]}: an overlay lays over the camera image, "
                "so it has its size (the legend goes apart)"
            )
        log = int(frame.log_ns)
        if self.frames == 0:
            self._put("classes", log, self._classes)
        camera, own = self._header(frame.header), self._header(frame.header, frame_id="")
        self._put("labels", log, self._image(camera, labels.astype(np.uint8), "mono8"))
        self._put("overlay", log, self._image(camera, overlay, "rgb8"))
        self._put("legend", log, self._image(own, legend, "rgb8"))
        self._put("route", log, self._string(json.dumps(route)))
        self._mcap.flush()
        self.frames += 1

    def replay(self, topic: str, log_ns: int, data: bytes) -> None:
        """One message of an earlier output (``predict --resume``), as it was written; a route
        message ends a frame."""
        key = next(k for k, t in TOPICS.items() if t == topic)
        self._put(key, log_ns, data)
        self.frames += key == "route"

    def close(self) -> None:
        """Finish the MCAP file (its ``rosbag2`` record, summary and index) and a bag folder's
        ``metadata.yaml``."""
        if self._stream.closed:
            return
        import yaml

        info = self._information()
        self._mcap.add_metadata(
            "rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)}
        )
        self._mcap.finish()
        self._stream.close()
        if self.folder is not None:
            from geomprompt.utils import atomic_write

            text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
            atomic_write(self.folder / "metadata.yaml", lambda p: p.write_text(text))

    def _information(self) -> dict[str, Any]:
        from geomprompt import __version__

        topics = [TopicRecord(topic, _TYPES[key], self.ts.hash_rihs01(_TYPES[key]),
                              self._qos[key], self.counts[key])
                  for key, topic in TOPICS.items()]  # fmt: skip
        start = self._start or 0
        return bag_information(self.file.name, topics, start, self._end or start,
                               {"writer": f"geomprompt {__version__}"})  # fmt: skip

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
