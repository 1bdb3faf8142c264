"""A video with a depth dropout burst, and how fast predict's route follows it.

For checking the routing hysteresis (docs/routing.md): :func:`burst_video` writes the RGB frames
of a dataset split as a video (lossless-enough MJPG) and their depth as a folder of PNGs, with
the depth all zero on frames ``start`` to ``end - 1``; :func:`switch_latency` reads
``geomprompt predict --route auto``'s ``OUT/<video>.json`` and says how many frames after the
burst's start the route became GeomPrompt and how many after its end it left GeomPrompt.

    from geomprompt.routing.video import burst_video, switch_latency
    video, depth = burst_video("data", "test", "clip", frames=40, start=15, end=25)
    # geomprompt predict ... --route auto --router R clip/clip.avi --depth clip/depth --out p
    switch_latency("p/clip.json", 15, 25)
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["burst_video", "switch_latency"]


def burst_video(
    data: str | os.PathLike,
    split: str,
    out: str | os.PathLike,
    frames: int = 40,
    start: int = 15,
    end: int = 25,
    fps: int = 5,
) -> tuple[Path, Path]:
    """Write ``out/<name>.avi`` (the split's first ``frames`` RGB images) and ``out/depth/``
    (their depth, all zero on frames ``start..end-1``); returns ``(video, depth folder)``."""
    import cv2
    from PIL import Image

    from geomprompt.data import RGBDDataset

    dataset = RGBDDataset(data, split)
    if len(dataset) < frames:
        raise ValueError(f"{data} {split} has {len(dataset)} images, fewer than {frames} frames")
    if not 0 <= start < end <= frames:
        raise ValueError(f"the burst {start}..{end} must lie inside the {frames} frames")
    root = Path(out)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    video = root / f"{root.name}.avi"
    first = dataset[0]["rgb"]
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    try:
        for i in range(frames):
            sample = dataset[i]
            writer.write(np.ascontiguousarray(sample["rgb"][..., ::-1]))
            depth = np.asarray(sample["depth_u8"])
            if start <= i < end:
                depth = np.zeros_like(depth)
            Image.fromarray(depth).save(root / "depth" / f"{i:06d}.png")
    finally:
        writer.release()
    return video, root / "depth"


def switch_latency(record: str | os.PathLike | dict[str, Any], start: int, end: int) -> dict:
    """``{"to_geomprompt", "back"}``: frames from the burst's start to the first GeomPrompt
    frame, and from its end to the first frame off GeomPrompt (``None``: never), with the
    routes per frame."""
    if not isinstance(record, dict):
        record = json.loads(Path(record).read_text())
    routes = [f["route"] for f in record["frames"]]
    to_gp = next((i - start for i in range(start, len(routes)) if routes[i] == "geomprompt"), None)
    back = next((i - end for i in range(end, len(routes)) if routes[i] != "geomprompt"), None)
    return {"to_geomprompt": to_gp, "back": back, "routes": routes}
