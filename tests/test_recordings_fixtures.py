"""Building blocks of the recording tests: a tiny sequence folder as ``synth --sequences``
writes it (rendered 48x64 frames, millimetre depth, some depth messages dropped) and tiny
models. No tests here."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from geomprompt.data.synth.render import depth_to_uint8
from geomprompt.data.synth.writer import render_item

T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000  # 10 fps


def write_sequence_folder(root: Path, frames: int = 6, dropped: tuple[int, ...] = (2, 3)) -> Path:
    """``root`` in the sequence-folder layout: one sequence ``seq000`` of ``frames`` frames,
    depth dropped on ``dropped``; returns ``root``."""
    for sub in ("RGB", "Depth", "DepthMetric", "DepthSensor", "labels"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    listed = []
    for i in range(frames):
        stem = f"seq000_{i:05d}"
        f = render_item(7, "test", i, size=(48, 64))
        cv2.imwrite(
            str(root / "RGB" / f"{stem}.jpg"), f.rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95]
        )
        cv2.imwrite(str(root / "Depth" / f"{stem}.png"), depth_to_uint8(f.depth))
        cv2.imwrite(str(root / "labels" / f"{stem}.png"), f.label)
        mm = np.round(f.depth * 1000).astype(np.uint16)
        cv2.imwrite(str(root / "DepthMetric" / f"{stem}.png"), mm)
        state = "dropped" if i in dropped else "ok"
        if state == "ok":
            cv2.imwrite(str(root / "DepthSensor" / f"{stem}.png"), mm)
        listed.append({"stem": stem, "stamp_ns": T0 + i * PERIOD, "depth": {"state": state}})
    (root / "test.txt").write_text("\n".join(x["stem"] for x in listed) + "\n")
    (root / "train.txt").write_text("")
    meta = {
        "format": "geomprompt-sequences/1", "fps": 10.0, "height": 48, "width": 64,
        "camera": {"fx": 60.0, "fy": 60.0, "cx": 32.0, "cy": 24.0},
        "classes": ["wall", "floor", "chair", "table"],
        "sequences": [{"name": "seq000", "split": "test",
                       "frame_id": "camera_color_optical_frame", "frames": listed}],
    }  # fmt: skip
    (root / "sequences.json").write_text(json.dumps(meta))
    return root


def image_fields(arr: np.ndarray, encoding: str) -> dict:
    """``sensor_msgs/Image`` body fields of ``arr`` (little-endian, no row padding)."""
    a = np.ascontiguousarray(arr)
    h, w = a.shape[:2]
    return {"height": h, "width": w, "encoding": encoding, "is_bigendian": 0,
            "step": a.nbytes // h, "data": a.view(np.uint8).reshape(-1)}  # fmt: skip


def write_recording(path: Path, streams: dict[str, list[tuple[int, dict]]]) -> Path:
    """A ROS 1 ``.bag`` (``path`` ends in .bag) or ROS 2 ``.mcap`` with ``Image`` messages:
    ``streams[topic] = [(stamp_ns, image_fields), ...]``; receive time = stamp."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = path.suffix == ".bag"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        folder = path.with_suffix("")
        writer = Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP)
    t = ts.types
    with writer:
        conns = {
            k: writer.add_connection(k, "sensor_msgs/msg/Image", typestore=ts) for k in streams
        }
        items = sorted(((s, k, f) for k, v in streams.items() for s, f in v), key=lambda x: x[:2])
        for stamp, topic, fields in items:
            sec, nsec = divmod(stamp, 1_000_000_000)
            hdr = {"stamp": t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                   "frame_id": "cam"} | ({"seq": 0} if ros1 else {})  # fmt: skip
            msg = t["sensor_msgs/msg/Image"](header=t["std_msgs/msg/Header"](**hdr), **fields)
            ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
            writer.write(conns[topic], stamp, ser(msg, "sensor_msgs/msg/Image"))
    if not ros1:
        (folder / f"{folder.name}.mcap").rename(path)
        import shutil

        shutil.rmtree(folder)
    return path


def rgbd_streams(
    n: int = 4,
    hw=(48, 64),
    depth_hw=None,
    colour="/cam/color/image_raw",
    depth="/cam/depth/image_raw",
    drop=(),
) -> dict:
    """Colour (``bgr8``) and depth (``16UC1``) streams of rendered frames at 10 fps."""
    depth_hw = depth_hw or hw
    out = {colour: [], depth: []}
    for i in range(n):
        f = render_item(3, "test", i, size=hw)
        out[colour].append((T0 + i * PERIOD, image_fields(f.rgb[..., ::-1], "bgr8")))
        if i not in drop:
            mm = np.round(f.depth * 1000).astype(np.uint16)
            mm = cv2.resize(mm, depth_hw[::-1], interpolation=cv2.INTER_NEAREST)
            out[depth].append((T0 + i * PERIOD + 2_000_000, image_fields(mm, "16UC1")))
    return out
