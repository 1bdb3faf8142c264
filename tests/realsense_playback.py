"""librealsense's own playback of a ``.bag`` (``rs.config.enable_device_from_file`` +
``rs.pipeline``, the code path of a camera), for the tests of the RealSense bags the package
writes; pyrealsense2 is imported when called."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def play(path: Path, streams: list[tuple[str, int]] | None = None) -> dict:
    """Every frame librealsense's playback gives through ``rs.pipeline``, with the device's
    description: ``{"sensors": [names], "streams": {(type, index): {"format", "size", "fps",
    "pinhole"}}, "frames": {(type, index, frame number): (timestamp ms, data, depth units or
    None)}}`` (a frame the syncer hands out twice is kept once). ``streams``: only these
    ``(name, index)``, e.g. ``[("color", 0)]`` (the pipeline's syncer holds back the colour
    frames after the last depth frame of a file, waiting for their depth: play the colour
    streams on their own to get every one)."""
    import pyrealsense2 as rs

    cfg = rs.config()
    cfg.enable_device_from_file(str(path), repeat_playback=False)
    for name, index in streams or []:
        cfg.enable_stream(getattr(rs.stream, name), index)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    device = profile.get_device()
    device.as_playback().set_real_time(False)
    got: dict = {"frames": {}, "sensors": [s.get_info(rs.camera_info.name) for s in device.query_sensors()]}  # fmt: skip
    got["streams"] = {}
    for s in profile.get_streams():  # plain values: the profiles end with the pipeline
        v = s.as_video_stream_profile()
        i = v.get_intrinsics()
        got["streams"][(s.stream_type(), s.stream_index())] = {
            "format": s.format(), "size": (v.width(), v.height()), "fps": s.fps(),
            "pinhole": (i.fx, i.fy, i.ppx, i.ppy)}  # fmt: skip
    try:
        playback, deadline = device.as_playback(), time.monotonic() + 30
        while time.monotonic() < deadline:
            ok, frames = pipe.try_wait_for_frames(200)
            if not ok:
                if playback.current_status() == rs.playback_status.stopped:
                    break  # the end of the file
                continue
            for f in frames:
                p = f.get_profile()
                units = f.as_depth_frame().get_units() if f.is_depth_frame() else None
                key = (p.stream_type(), p.stream_index(), f.get_frame_number())
                got["frames"][key] = (f.get_timestamp(), np.asanyarray(f.get_data()).copy(), units)
    finally:
        pipe.stop()
    return got
