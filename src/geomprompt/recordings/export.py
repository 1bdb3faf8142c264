"""A sequence folder (``geomprompt synth --sequences``) as robot recordings: per sequence a ROS 1
``<name>.bag`` and a ROS 2 ``<name>.mcap`` with the standard message types (or the ``.bag`` in
the RealSense layout librealsense plays back, ``layout="realsense"``).

Topics: ``/camera/color/image_raw`` (``sensor_msgs/Image``, ``bgr8``, from ``RGB/<stem>.jpg``),
``/camera/depth/image_rect_raw`` (``16UC1`` millimetres from ``DepthSensor/<stem>.png``; no
message for a frame whose depth was dropped) and ``/camera/color/camera_info``. Header stamps
are the frames' ``stamp_ns``; depth is stamped :data:`DEPTH_OFFSET_NS` after its colour frame,
as a real sensor's streams are a little apart. Receive times equal the stamps.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "COLOR_TOPIC",
    "DEPTH_OFFSET_NS",
    "DEPTH_TOPIC",
    "INFO_TOPIC",
    "write_sequence_recordings",
]

COLOR_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/depth/image_rect_raw"
INFO_TOPIC = "/camera/color/camera_info"
DEPTH_OFFSET_NS = 3_000_000
_IMAGE, _INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"


def _frames(root: Path, seq: dict[str, Any]) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    """``(stamp_ns, bgr (H,W,3) uint8, depth (H,W) uint16 mm or None where dropped)`` per frame."""
    import cv2

    for f in seq["frames"]:
        bgr = cv2.imread(str(root / "RGB" / f"{f['stem']}.jpg"), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"cannot read {root / 'RGB' / (f['stem'] + '.jpg')}")
        d = None
        if f["depth"]["state"] != "dropped":
            d = cv2.imread(str(root / "DepthSensor" / f"{f['stem']}.png"), cv2.IMREAD_UNCHANGED)
            if d is None or d.dtype != np.uint16:
                raise FileNotFoundError(f"no 16-bit {root / 'DepthSensor' / (f['stem'] + '.png')}")
        yield int(f["stamp_ns"]), bgr, d


def _messages(
    root: Path, seq: dict[str, Any], meta: dict[str, Any]
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """``(topic, stamp_ns, fields)`` of one sequence, in time order (fields: header + body)."""
    cam = meta["camera"]
    h, w = int(meta["height"]), int(meta["width"])
    k = [cam["fx"], 0.0, cam["cx"], 0.0, cam["fy"], cam["cy"], 0.0, 0.0, 1.0]
    info = {"height": h, "width": w, "distortion_model": "plumb_bob", "d": np.zeros(5),
            "k": np.array(k), "r": np.eye(3).reshape(-1),
            "p": np.array([k[0], 0, k[2], 0, 0, k[4], k[5], 0, 0, 0, 1, 0], float)}  # fmt: skip
    for t, bgr, d in _frames(root, seq):
        yield INFO_TOPIC, t, info
        yield COLOR_TOPIC, t, {"height": bgr.shape[0], "width": bgr.shape[1], "encoding": "bgr8",
                               "is_bigendian": 0, "step": bgr.shape[1] * 3, "data": bgr.reshape(-1)}  # fmt: skip
        if d is None:
            continue
        d = np.ascontiguousarray(d.astype("<u2"))
        yield DEPTH_TOPIC, t + DEPTH_OFFSET_NS, {"height": d.shape[0], "width": d.shape[1],
                                                 "encoding": "16UC1", "is_bigendian": 0,
                                                 "step": d.shape[1] * 2,
                                                 "data": d.view(np.uint8).reshape(-1)}  # fmt: skip


def _write_realsense(path: Path, root: Path, seq: dict[str, Any], meta: dict[str, Any]) -> None:
    """One sequence as a RealSense bag (:mod:`.realsense_out`): ``Depth_0`` (z16, 1 mm units)
    on the ``Stereo Module``, ``Color_0`` (rgb8) on the ``RGB Camera``, frame number = the
    frame's index, depth stamped :data:`DEPTH_OFFSET_NS` after its colour frame."""
    from geomprompt.recordings.realsense_out import RealSenseBagWriter, Stream

    cam = meta["camera"]
    h, w, fps = int(meta["height"]), int(meta["width"]), max(1, round(float(meta["fps"])))
    pinhole = (cam["fx"], cam["fy"], cam["cx"], cam["cy"])
    streams = {"depth": Stream("Depth", 0, 0, w, h, fps, pinhole),
               "color": Stream("Color", 0, 1, w, h, fps, pinhole)}  # fmt: skip
    sensors = ["Stereo Module", "RGB Camera"]
    with RealSenseBagWriter(path, f"geomprompt {seq['name']}", sensors, streams, 0.001) as bag:
        for i, (t, bgr, d) in enumerate(_frames(root, seq)):
            bag.write("color", t, i, np.ascontiguousarray(bgr[..., ::-1]))
            if d is not None:
                bag.write("depth", t + DEPTH_OFFSET_NS, i, d)


def _message(ts: Any, topic: str, t: int, fields: dict[str, Any], frame_id: str, ros1: bool) -> Any:
    types = ts.types
    sec, nsec = divmod(t, 1_000_000_000)
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    hdr = {"stamp": stamp, "frame_id": frame_id} | ({"seq": 0} if ros1 else {})
    header = types["std_msgs/msg/Header"](**hdr)
    if topic == INFO_TOPIC:
        roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                        do_rectify=False)  # fmt: skip
        names = {"d": "D", "k": "K", "r": "R", "p": "P"} if ros1 else {}
        body = {names.get(k, k): v for k, v in fields.items()}
        return types[_INFO](header=header, binning_x=0, binning_y=0, roi=roi, **body), _INFO
    return types[_IMAGE](header=header, **fields), _IMAGE


def _write(path: Path, root: Path, seq: dict[str, Any], meta: dict[str, Any], ros1: bool) -> None:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    frame_id = str(seq.get("frame_id", "camera_color_optical_frame"))
    if ros1:
        from rosbags.rosbag1 import Writer

        writer: Any = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    with writer:
        conns = {t: writer.add_connection(t, m, typestore=ts)
                 for t, m in ((COLOR_TOPIC, _IMAGE), (DEPTH_TOPIC, _IMAGE), (INFO_TOPIC, _INFO))}  # fmt: skip
        items = sorted(_messages(root, seq, meta), key=lambda x: x[1])
        for topic, t, fields in items:
            msg, msgtype = _message(ts, topic, t, fields, frame_id, ros1)
            data = ts.serialize_ros1(msg, msgtype) if ros1 else ts.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], t, data)


def write_sequence_recordings(
    root: Path, out: Path | None = None, layout: str = "ros"
) -> list[Path]:
    """Write every sequence of the sequence folder ``root`` as ``<name>.bag`` (ROS 1) and
    ``<name>.mcap`` (ROS 2, MCAP storage) under ``out`` (default ``root/recordings``).

    ``layout``: the ``.bag``'s topics, ``"ros"`` (those of the module's docstring) or
    ``"realsense"`` (the RealSense layout librealsense plays back: :func:`_write_realsense`).
    Reads only ``sequences.json``, ``RGB/<stem>.jpg`` and ``DepthSensor/<stem>.png``; files
    already there are replaced. Returns the paths written, ``.bag`` then ``.mcap`` per sequence.
    """
    if layout not in ("ros", "realsense"):
        raise ValueError(f"layout {layout!r}: expected 'ros' or 'realsense'")
    from geomprompt.extras import require

    require("rosbags", "writing robot recordings")
    root = Path(root)
    meta = json.loads((root / "sequences.json").read_text())
    out = Path(out) if out is not None else root / "recordings"
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for seq in meta["sequences"]:
        name = seq["name"]
        with tempfile.TemporaryDirectory(dir=out) as tmp:
            bag = Path(tmp) / f"{name}.bag"
            if layout == "realsense":
                _write_realsense(bag, root, seq, meta)
            else:
                _write(bag, root, seq, meta, ros1=True)
            folder = Path(tmp) / name
            _write(folder, root, seq, meta, ros1=False)
            for src, dst in (
                (bag, out / f"{name}.bag"),
                (folder / f"{name}.mcap", out / f"{name}.mcap"),
            ):
                shutil.move(str(src), dst)
                written.append(dst)
    return written
