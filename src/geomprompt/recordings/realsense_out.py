"""Writing a ROS 1 ``.bag`` in the RealSense layout, the one librealsense 2.5x records and plays
back (``rs.config.enable_device_from_file`` + ``rs.pipeline``, the RealSense Viewer, ``rs-*``
tools): :class:`RealSenseBagWriter`.

The layout (librealsense's ``src/media/ros/ros_file_format.h``, file version 4):

* ``/file_version``: ``std_msgs/UInt32`` 4;
* ``/device_0/info`` and ``/device_0/sensor_<s>/info``: ``diagnostic_msgs/KeyValue`` ``Name``;
* per stream, ``/device_0/sensor_<s>/<Depth|Color>_<i>/info``: ``realsense_msgs/StreamInfo``
  (fps, encoding), ``.../info/camera_info``: ``sensor_msgs/CameraInfo`` (size, K, no
  distortion) and ``.../tf/<i>``: ``geometry_msgs/Transform`` (identity: the streams are
  registered to one another);
* ``/device_0/sensor_<depth>/option/Depth_Units/value`` (``std_msgs/Float32``, metres per unit)
  and ``.../description`` (``std_msgs/String``);
* frames on ``.../<Depth|Color>_<i>/image/data``: ``sensor_msgs/Image`` (``mono16`` = z16,
  ``rgb8``), ``header.seq`` the frame number, ``header.stamp`` the frame's timestamp.

These are written at the first instant of the bag (1 ns), the frames at their stamp minus the
first frame's stamp plus :data:`LEAD_NS`: a bag's time is the time since the recording began,
as librealsense records it. The images are the standard ``sensor_msgs/Image``, readable by
every ROS 1 tool: librealsense appends a ``depth_units`` field only to images whose
``header.frame_id`` is ``"1"``, and takes the depth units from ``Depth_Units`` otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FILE_VERSION",
    "LEAD_NS",
    "RealSenseBagWriter",
    "SegmentationBag",
    "Stream",
    "metres_to_mm",
    "stream_topic",
]

FILE_VERSION = 4
#: The bag time of the first frame: earlier stamps (up to this much) keep their order.
LEAD_NS = 1_000_000_000
_STATIC_NS = 1  # rosbag's TIME_MIN, where librealsense writes a recording's description
_STREAM_INFO = "realsense_msgs/msg/StreamInfo"
_STREAM_INFO_MSG = "uint32 fps\nstring encoding\nbool is_recommended\n"
_FRAME_IDS = {"Depth": "camera_depth_optical_frame", "Color": "camera_color_optical_frame"}
_DEPTH_UNITS_TEXT = "Number of meters represented by a single depth unit"


@dataclass(frozen=True)
class Stream:
    """A video stream: ``kind`` ``"Depth"`` (``mono16``, z16) or ``"Color"`` (``rgb8``), its
    ``index`` among the streams of that kind, the ``sensor`` it belongs to (an index into the
    writer's sensor names), its size, nominal frame rate and pinhole ``(fx, fy, cx, cy)``."""

    kind: str
    index: int
    sensor: int
    width: int
    height: int
    fps: int
    pinhole: tuple[float, float, float, float]

    @property
    def encoding(self) -> str:
        return "mono16" if self.kind == "Depth" else "rgb8"


def stream_topic(s: Stream, leaf: str = "image/data") -> str:
    """``/device_0/sensor_<s>/<Kind>_<i>/<leaf>``."""
    return f"/device_0/sensor_{s.sensor}/{s.kind}_{s.index}/{leaf}"


class RealSenseBagWriter:
    """``RealSenseBagWriter(path, device, sensors, streams)``: :meth:`write` each frame,
    :meth:`close` at the end (a context manager).

    Args:
        path: the ``.bag`` to write (must not exist).
        device: the device's name (``/device_0/info``).
        sensors: the sensors' names (``sensor_<s>``), e.g. ``["Stereo Module", "RGB Camera"]``:
            librealsense knows a depth sensor by ``Stereo Module``, a colour one by ``RGB Camera``.
        streams: the streams by key.
        depth_units: metres per depth unit (the ``Depth_Units`` option of every sensor with a
            depth stream).
    """

    def __init__(self, path: str | Path, device: str, sensors: list[str],
                 streams: dict[str, Stream], depth_units: float = 0.001) -> None:  # fmt: skip
        from geomprompt.extras import require

        require("rosbags", "writing a RealSense bag")
        from rosbags.rosbag1 import Writer
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.path, self.streams = Path(path), streams
        self.ts = get_typestore(Stores.ROS1_NOETIC)
        self.ts.register(get_types_from_msg(_STREAM_INFO_MSG, _STREAM_INFO))
        self._bag = Writer(self.path)
        self._bag.open()
        self._conns: dict[str, Any] = {}
        self._origin: int | None = None
        self.counts = dict.fromkeys(streams, 0)
        self._description(device, sensors, depth_units)

    def _put(self, topic: str, msgtype: str, t_ns: int, msg: Any) -> None:
        if topic not in self._conns:
            self._conns[topic] = self._bag.add_connection(topic, msgtype, typestore=self.ts)
        self._bag.write(self._conns[topic], t_ns, self.ts.serialize_ros1(msg, msgtype))

    def _description(self, device: str, sensors: list[str], units: float) -> None:
        t = self.ts.types
        static = _STATIC_NS

        def kv(topic: str, key: str, value: str) -> None:
            msg = t["diagnostic_msgs/msg/KeyValue"](key=key, value=value)
            self._put(topic, "diagnostic_msgs/msg/KeyValue", static, msg)

        self._put("/file_version", "std_msgs/msg/UInt32", static,
                  t["std_msgs/msg/UInt32"](data=FILE_VERSION))  # fmt: skip
        kv("/device_0/info", "Name", device)
        for i, name in enumerate(sensors):
            kv(f"/device_0/sensor_{i}/info", "Name", name)
        for s in self.streams.values():
            info = t[_STREAM_INFO](fps=s.fps, encoding=s.encoding, is_recommended=True)
            self._put(stream_topic(s, "info"), _STREAM_INFO, static, info)
            self._put(stream_topic(s, "info/camera_info"), "sensor_msgs/msg/CameraInfo", static,
                      self._camera_info(s))  # fmt: skip
            vec = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            rot = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
            tf = t["geometry_msgs/msg/Transform"](translation=vec, rotation=rot)
            self._put(stream_topic(s, f"tf/{s.index}"), "geometry_msgs/msg/Transform", static, tf)
        for sensor in sorted({s.sensor for s in self.streams.values() if s.kind == "Depth"}):
            base = f"/device_0/sensor_{sensor}/option/Depth_Units"
            self._put(f"{base}/value", "std_msgs/msg/Float32", static,
                      t["std_msgs/msg/Float32"](data=float(units)))  # fmt: skip
            self._put(f"{base}/description", "std_msgs/msg/String", static,
                      t["std_msgs/msg/String"](data=_DEPTH_UNITS_TEXT))  # fmt: skip

    def _header(self, kind: str, frame_number: int, stamp_ns: int) -> Any:
        t = self.ts.types
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        return t["std_msgs/msg/Header"](seq=int(frame_number), stamp=stamp,
                                        frame_id=_FRAME_IDS[kind])  # fmt: skip

    def _camera_info(self, s: Stream) -> Any:
        t = self.ts.types
        fx, fy, cx, cy = (float(v) for v in s.pinhole)
        roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)  # fmt: skip
        return t["sensor_msgs/msg/CameraInfo"](
            header=self._header(s.kind, 0, 0), height=s.height, width=s.width,
            distortion_model="None", D=np.zeros(5), K=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]),
            R=np.zeros(9), P=np.zeros(12), binning_x=0, binning_y=0, roi=roi,
        )  # fmt: skip

    def write(self, key: str, stamp_ns: int, frame_number: int, image: np.ndarray) -> None:
        """One frame of the stream ``key``: ``image`` ``(H, W)`` uint16 depth units (Depth) or
        ``(H, W, 3)`` uint8 RGB (Color), of the stream's size; ``stamp_ns`` its timestamp."""
        s = self.streams[key]
        want = (s.height, s.width) if s.kind == "Depth" else (s.height, s.width, 3)
        dtype = np.uint16 if s.kind == "Depth" else np.uint8
        if image.shape != want or image.dtype != dtype:
            raise ValueError(
                f"{stream_topic(s)}: got a {image.dtype} image of shape {image.shape}, expected "
                f"{np.dtype(dtype).name} {want}"
            )
        if self._origin is None:
            self._origin = int(stamp_ns)
        t_ns = max(_STATIC_NS + 1, int(stamp_ns) - self._origin + LEAD_NS)
        data = np.ascontiguousarray(image, image.dtype.newbyteorder("<")).view(np.uint8)
        msg = self.ts.types["sensor_msgs/msg/Image"](
            header=self._header(s.kind, frame_number, stamp_ns), height=s.height, width=s.width,
            encoding=s.encoding, is_bigendian=0, step=data.size // s.height, data=data.reshape(-1),
        )  # fmt: skip
        self._put(stream_topic(s), "sensor_msgs/msg/Image", t_ns, msg)
        self.counts[key] += 1

    def close(self) -> None:
        """Finish the bag (its index)."""
        self._bag.close()

    def __enter__(self) -> RealSenseBagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def metres_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """``(H, W)`` float metres (NaN / inf holes) -> ``(H, W)`` uint16 millimetres, 0 = hole."""
    mm = np.round(np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0) * 1000.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


class SegmentationBag:
    """A recording's frames and their segmentation as a RealSense bag: ``Color_0`` the colour
    (``RGB Camera``), ``Depth_0`` the paired depth in 1 mm units (``Stereo Module``; none for a
    frame without paired depth, stamped at the depth's own stamp) and ``Color_1`` the overlay
    (a ``Segmentation`` sensor), each with the colour frame's index as frame number.

    The bag is opened at the second frame: the streams' frame rate is that of the first two
    colour stamps (1 for a recording of one frame). ``camera``: the colour CameraInfo's
    ``{"fx", "fy", "cx", "cy"}`` (``None``: a pinhole of zeros, unknown); ``with_depth``: the
    recording has a depth topic.
    """

    def __init__(self, path: str | Path, camera: dict[str, Any] | None, with_depth: bool,
                 device: str) -> None:  # fmt: skip
        self.path, self.camera, self.with_depth, self.device = (
            Path(path),
            camera,
            with_depth,
            device,
        )
        self._bag: RealSenseBagWriter | None = None
        self._first: tuple[Any, np.ndarray] | None = None
        self.frames = 0

    def _open(self, h: int, w: int, fps: int) -> RealSenseBagWriter:
        c = self.camera or {}
        pinhole = tuple(float(c.get(k, 0.0)) for k in ("fx", "fy", "cx", "cy"))
        streams = {"color": Stream("Color", 0, 1, w, h, fps, pinhole),
                   "overlay": Stream("Color", 1, 2, w, h, fps, pinhole)}  # fmt: skip
        if self.with_depth:
            streams["depth"] = Stream("Depth", 0, 0, w, h, fps, pinhole)
        sensors = ["Stereo Module", "RGB Camera", "Segmentation"]
        return RealSenseBagWriter(self.path, self.device, sensors, streams, 0.001)

    def _put(self, frame: Any, overlay: np.ndarray) -> None:
        assert self._bag is not None
        self._bag.write("color", frame.stamp_ns, frame.index, frame.rgb)
        self._bag.write("overlay", frame.stamp_ns, frame.index, overlay)
        if frame.depth_m is not None and self.with_depth:
            dt = round((frame.depth_dt_ms or 0.0) * 1e6)
            self._bag.write("depth", frame.stamp_ns + dt, frame.index, metres_to_mm(frame.depth_m))
        self.frames += 1

    def write(self, frame: Any, overlay: np.ndarray) -> None:
        """One frame: a :class:`~geomprompt.recordings.reader.RecordedFrame` and its overlay
        ``(H, W, 3)`` uint8 RGB of the colour image's size."""
        if self.frames == 0 and self._first is None:
            self._first = (frame, overlay)
            return
        if self._bag is None:
            first = self._first[0]
            period = max(1, int(frame.stamp_ns) - int(first.stamp_ns))
            self._bag = self._open(*first.rgb.shape[:2], max(1, round(1e9 / period)))
            self._put(*self._first)
            self._first = None
        self._put(frame, overlay)

    def close(self) -> None:
        """Write what is held and finish the bag (a bag with no frame is not written)."""
        if self._first is not None:
            self._bag = self._open(*self._first[0].rgb.shape[:2], 1)
            self._put(*self._first)
            self._first = None
        if self._bag is not None:
            self._bag.close()
            self._bag = None
