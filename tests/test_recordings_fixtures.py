"""Building blocks of the recording tests: a tiny sequence folder as ``synth --sequences``
writes it (rendered 48x64 frames, millimetre depth, some depth messages dropped) and recordings
as a camera driver writes them: receive times later than the header stamps (colour more than
depth) and two depth topics, the one aligned to the colour and the depth camera's own. No tests
here."""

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


#: Receive time minus header stamp: colour arrives 80 ms after its exposure (a slow colour
#: pipeline), depth 1 ms after. Pairing by receive time would give frame i the depth of frame i+1
#: (23 ms apart) instead of its own (3 ms apart).
COLOUR_LAG = 80_000_000
DEPTH_LAG = 1_000_000
DEPTH_OFFSET = 3_000_000  # depth stamped 3 ms after its colour frame
COLOUR_TOPIC = "/camera/color/image_raw"
ALIGNED_TOPIC = "/camera/aligned_depth_to_color/image_raw"
UNALIGNED_TOPIC = "/camera/depth/image_rect_raw"
INFO_TOPIC = "/camera/color/camera_info"


def write_recording(path: Path, streams: dict[str, list[tuple]], frame_id: str = "cam") -> Path:
    """A ROS 1 ``.bag`` (``path`` ends in .bag) or ROS 2 ``.mcap``: ``streams[topic] =
    [(stamp_ns, fields) or (stamp_ns, fields, receive_ns), ...]`` (receive time = stamp when
    left out); ``fields`` with a ``k`` are a ``CameraInfo``, else an ``Image``. Messages are
    written in receive order, as a recorder writes them."""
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
    kinds = {k: "sensor_msgs/msg/CameraInfo" if "k" in v[0][1] else "sensor_msgs/msg/Image"
             for k, v in streams.items()}  # fmt: skip
    with writer:
        conns = {k: writer.add_connection(k, kinds[k], typestore=ts) for k in streams}
        items = sorted(((x[2] if len(x) > 2 else x[0], x[0], k, x[1])
                        for k, v in streams.items() for x in v), key=lambda x: x[:3])  # fmt: skip
        for receive, stamp, topic, fields in items:
            sec, nsec = divmod(stamp, 1_000_000_000)
            hdr = {"stamp": t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                   "frame_id": frame_id} | ({"seq": 0} if ros1 else {})  # fmt: skip
            header = t["std_msgs/msg/Header"](**hdr)
            kind = kinds[topic]
            if kind.endswith("CameraInfo"):
                msg = _camera_info(t, header, fields, ros1)
            else:
                msg = t[kind](header=header, **fields)
            ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
            writer.write(conns[topic], receive, ser(msg, kind))
    if not ros1:
        (folder / f"{folder.name}.mcap").rename(path)
        import shutil

        shutil.rmtree(folder)
    return path


def _camera_info(t, header, fields: dict, ros1: bool):
    """A ``CameraInfo`` of ``fields`` = ``{"height", "width", "k"}`` (plumb_bob, no distortion)."""
    k = np.asarray(fields["k"], float)
    p = np.array([k[0], 0, k[2], 0, 0, k[4], k[5], 0, 0, 0, 1, 0], float)
    body = {"d": np.zeros(5), "k": k, "r": np.eye(3).reshape(-1), "p": p}
    if ros1:
        body = {name.upper(): v for name, v in body.items()}
    roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                do_rectify=False)  # fmt: skip
    return t["sensor_msgs/msg/CameraInfo"](
        header=header, height=fields["height"], width=fields["width"],
        distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **body,
    )  # fmt: skip


def unaligned(mm: np.ndarray) -> np.ndarray:
    """What the depth camera's own (unregistered) stream holds next to the aligned one: the
    same scene seen from a camera a few centimetres off, here shifted 9 columns and 20 mm."""
    return np.roll(mm, 9, axis=1) + np.uint16(20)


def rgbd_streams(
    n: int = 4,
    hw=(48, 64),
    depth_hw=None,
    colour="/cam/color/image_raw",
    depth="/cam/aligned_depth_to_color/image_raw",
    unaligned_topic: str | None = "/cam/depth/image_rect_raw",
    drop=(),
) -> dict:
    """Colour (``bgr8``) and depth (``16UC1`` millimetres, :func:`frame_mm`) streams of
    rendered frames at 10 fps, as a RealSense driver records them: depth aligned to the colour
    on ``depth`` and the depth camera's own stream on ``unaligned_topic`` (``None``: none);
    receive times :data:`COLOUR_LAG` / :data:`DEPTH_LAG` after the stamps."""
    depth_hw = depth_hw or hw
    out = {colour: [], depth: []} | ({unaligned_topic: []} if unaligned_topic else {})
    for i in range(n):
        f = render_item(3, "test", i, size=hw)
        t = T0 + i * PERIOD
        out[colour].append((t, image_fields(f.rgb[..., ::-1], "bgr8"), t + COLOUR_LAG))
        mm = cv2.resize(frame_mm(i, hw), depth_hw[::-1], interpolation=cv2.INTER_NEAREST)
        td = t + DEPTH_OFFSET
        if unaligned_topic:
            out[unaligned_topic].append((td, image_fields(unaligned(mm), "16UC1"), td + DEPTH_LAG))
        if i not in drop:
            out[depth].append((td, image_fields(mm, "16UC1"), td + DEPTH_LAG))
    return out


def frame_mm(i: int, hw=(48, 64)) -> np.ndarray:
    """The millimetre depth of :func:`rgbd_streams`' frame ``i`` (``(H, W)`` uint16)."""
    return np.round(render_item(3, "test", i, size=hw).depth * 1000).astype(np.uint16)


def sequence_streams(root: Path) -> dict:
    """The sequence folder ``root`` (:func:`write_sequence_folder`) as a RealSense-like
    recording's streams: colour from ``RGB/``, the aligned depth from ``DepthSensor/`` (none for
    a dropped frame), the unaligned depth stream (:func:`unaligned`, never dropped) and the
    colour CameraInfo; stamps from ``sequences.json``, receive times lagging as in
    :func:`rgbd_streams`."""
    meta = json.loads((root / "sequences.json").read_text())
    cam, h, w = meta["camera"], meta["height"], meta["width"]
    k = [cam["fx"], 0.0, cam["cx"], 0.0, cam["fy"], cam["cy"], 0.0, 0.0, 1.0]
    out = {INFO_TOPIC: [], COLOUR_TOPIC: [], ALIGNED_TOPIC: [], UNALIGNED_TOPIC: []}
    for f in meta["sequences"][0]["frames"]:
        t, stem = f["stamp_ns"], f["stem"]
        out[INFO_TOPIC].append((t, {"height": h, "width": w, "k": k}, t + COLOUR_LAG))
        bgr = cv2.imread(str(root / "RGB" / f"{stem}.jpg"))
        out[COLOUR_TOPIC].append((t, image_fields(bgr, "bgr8"), t + COLOUR_LAG))
        mm = cv2.imread(str(root / "DepthMetric" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        td = t + DEPTH_OFFSET
        out[UNALIGNED_TOPIC].append((td, image_fields(unaligned(mm), "16UC1"), td + DEPTH_LAG))
        if f["depth"]["state"] == "ok":
            sensor = cv2.imread(str(root / "DepthSensor" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
            out[ALIGNED_TOPIC].append((td, image_fields(sensor, "16UC1"), td + DEPTH_LAG))
    return out
