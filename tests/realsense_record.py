"""Write a recording with librealsense itself (pyrealsense2's ``software_device`` + ``recorder``):
``python realsense_record.py OUT FRAMES DEPTH_UNITS DROPPED`` (``DROPPED``: comma-separated frame
indices without depth; ``-`` for none). pyrealsense2 up to 2.56 writes a ROS 1 ``.bag``, 2.57 on
a rosbag2 ``.db3``. Frame ``i``: sensor timestamp ``T0_MS + i * PERIOD_MS`` (hardware clock),
colour ``colour(i)``, depth ``depth_m(i)`` metres in ``DEPTH_UNITS`` units; intrinsics fx = fy =
50, cx = 31.5, cy = 23.5 at 64x48. Run as a script by the tests (one pyrealsense2 per process)."""

from __future__ import annotations

import sys
import time

import numpy as np

W, H = 64, 48
T0_MS, PERIOD_MS = 1000.0, 33.3


def colour(i: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of frame ``i``: three different channels, a gradient in x."""
    c = np.zeros((H, W, 3), np.uint8)
    c[..., 0] = (10 * i) % 256
    c[..., 1] = np.arange(W, dtype=np.uint8)[None, :] * 2
    c[..., 2] = 200
    return c


def depth_m(i: int) -> np.ndarray:
    """``(H, W)`` metres of frame ``i``: 0.8 .. 4 m in y, a hole in the top-left corner."""
    d = np.linspace(0.8, 4.0, H, dtype=np.float64)[:, None].repeat(W, 1) + 0.05 * (i % 20)
    d[:4, :4] = 0.0
    return d


def main(out: str, frames: int, units: float, dropped: set[int]) -> None:
    import pyrealsense2 as rs

    dev = rs.software_device()
    sensors, profiles = {}, {}
    for uid, (name, stream, fmt, bpp) in enumerate(
        [
            ("Depth", rs.stream.depth, rs.format.z16, 2),
            ("Color", rs.stream.color, rs.format.rgb8, 3),
        ]
    ):
        intr = rs.intrinsics()
        intr.width, intr.height, intr.ppx, intr.ppy, intr.fx, intr.fy = W, H, 31.5, 23.5, 50.0, 50.0
        intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height = stream, 0, uid, W, H
        vs.fps, vs.bpp, vs.fmt, vs.intrinsics = 30, bpp, fmt, intr
        sensors[name] = dev.add_sensor(name)
        profiles[name] = sensors[name].add_video_stream(vs)
    sensors["Depth"].add_read_only_option(rs.option.depth_units, units)
    recorder = rs.recorder(out, dev)
    queues = {}
    for name, sensor in sensors.items():
        sensor.open(profiles[name])
        queues[name] = rs.frame_queue()
        sensor.start(queues[name])
    for i in range(frames):
        ts = T0_MS + i * PERIOD_MS
        raw = {"Color": (colour(i), 3)}
        if i not in dropped:
            raw["Depth"] = (np.round(depth_m(i) / units).astype(np.uint16), 2)
        for name in ("Depth", "Color"):
            if name not in raw:
                continue
            pixels, bpp = raw[name]
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride, f.timestamp = np.ascontiguousarray(pixels), bpp, bpp * W, ts
            f.domain, f.frame_number = rs.timestamp_domain.hardware_clock, i
            f.profile = profiles[name].as_video_stream_profile()
            if name == "Depth":
                f.depth_units = units
            sensors[name].on_video_frame(f)
        time.sleep(0.01)
    time.sleep(0.1)
    for sensor in sensors.values():
        sensor.stop()
        sensor.close()
    del recorder


if __name__ == "__main__":
    drop = set() if sys.argv[4] == "-" else {int(x) for x in sys.argv[4].split(",")}
    main(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), drop)
