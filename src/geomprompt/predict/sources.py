"""The inputs of ``geomprompt predict`` as frame sources: an image, a folder of images and a
video each yield :class:`Frame` s, so that one loop (:meth:`FrameSource.run`) segments them
all; a robot recording is a :class:`~geomprompt.predict.recording_source.RecordingSource`.

A still source (an image or a folder) writes each frame's files and ``<stem>.json``; a video
writes its frames' images under ``OUT/<video>/`` and one ``OUT/<video>.json`` listing them.
"""

from __future__ import annotations

import sys
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.predict.io import (
    DepthFrames,
    Reading,
    depth_for,
    images_in,
    iter_video,
    read_image,
    unique_stem,
)

__all__ = [
    "FolderSource",
    "Frame",
    "FrameSource",
    "ImageSource",
    "VideoSource",
    "frame_sources",
]


@dataclass
class Frame:
    """One image to segment, and what its record says.

    Attributes:
        rgb: ``(H,W,3)`` uint8.
        depth: its depth as read (the 8-bit depth fed, or with ``raw`` the stored array; depth
            in sensor units is encoded either way), or ``None``.
        stem: the start of its file names.
        record: ``{"input", "depth"}`` paths (an image) or ``{"frame": index}`` (a video).
    """

    rgb: np.ndarray
    depth: np.ndarray | None
    stem: str
    record: dict[str, Any]


class FrameSource(ABC):
    """One input of ``predict``: :meth:`frames` to segment, each written by :meth:`save`, and
    :meth:`finish` turning the frames' records into the entries of ``predictions.json``.

    Attributes:
        path: the input; depth: its ``--depth`` path or ``None``; folder: where files go.
        sequence: the frames are a video (routing hysteresis, reset before the first).
        bar: ``tqdm`` arguments of the progress bar, ``None`` for a single image.
    """

    sequence = False
    bar: dict[str, Any] | None = None
    #: how depth files are read: ``(depth encoding, metres per unit or None, format or None)``
    depth_reading: Reading = ("minmax8", None, None)

    def __init__(self, path: Path, depth: Path | None, folder: Path) -> None:
        self.path, self.depth, self.folder = path, depth, folder

    def run(self, pipe: Any, raw: bool, bar: Any = None) -> list[dict[str, Any]]:
        """Segment every frame with ``pipe`` and :meth:`save` it (``bar.update`` per frame);
        the frames' records."""
        records = []
        for frame in self.frames(raw):
            result = pipe(frame.rgb, frame.depth, sequence=self.sequence)
            records.append(self.save(frame, result, pipe.info))
            if bar is not None:
                bar.update(1)
        return records

    @abstractmethod
    def frames(self, raw: bool) -> Iterator[Frame]:
        """The frames in order; ``raw``: depth as stored (``--route`` judges it), else decoded."""

    def save(self, frame: Frame, result: Any, info: dict[str, Any]) -> dict[str, Any]:
        """Write ``frame``'s files and ``<stem>.json`` (with ``info``, the pipeline's); its
        record."""
        from geomprompt.predict.saving import save_result

        files = save_result(result, frame.rgb, self.folder, frame.stem, {**frame.record, **info})
        return {**frame.record, **files}

    def finish(self, records: list[dict[str, Any]], pipe: Any) -> list[dict[str, Any]]:
        """The entries of ``predictions.json``: here, one per frame."""
        return records


def _still(img: Path, depth: Path | None, stem: str, raw: bool,
           reading: Reading) -> Frame:  # fmt: skip
    from geomprompt.predict.io import read_depth_input

    rgb = read_image(img)
    d = read_depth_input(depth, raw, *reading) if depth is not None else None
    return Frame(rgb, d, stem, {"input": str(img), "depth": None if depth is None else str(depth)})


class ImageSource(FrameSource):
    """One image, written to ``OUT/<stem>_*``."""

    def __init__(self, path: Path, depth: Path | None, out: Path, stem: str) -> None:
        super().__init__(path, depth, out)
        self.stem = stem

    def frames(self, raw: bool) -> Iterator[Frame]:
        yield _still(self.path, self.depth, self.stem, raw, self.depth_reading)


class FolderSource(FrameSource):
    """The images of a folder (its depth: a folder of depth images of the same names),
    written to ``OUT/<folder>/``."""

    def __init__(self, path: Path, depth: Path | None, folder: Path) -> None:
        super().__init__(path, depth, folder)
        self.images = images_in(path)
        self.bar = {"desc": path.name, "unit": "img", "file": sys.stderr, "total": len(self.images)}

    def frames(self, raw: bool) -> Iterator[Frame]:
        for img in self.images:
            dpath = depth_for(self.depth, img.stem) if self.depth is not None else None
            yield _still(img, dpath, img.stem, raw, self.depth_reading)


class VideoSource(FrameSource):
    """A video: every ``every``-th frame, at most ``max_frames``; its depth is a folder of
    depth images or a depth video (:class:`~geomprompt.predict.io.DepthFrames`)."""

    sequence = True

    def __init__(self, path: Path, depth: Path | None, out: Path, stem: str,
                 every: int, max_frames: int | None) -> None:  # fmt: skip
        super().__init__(path, depth, out / stem)
        self.summary_file = out / f"{stem}.json"
        self.every, self.max_frames = every, max_frames
        self.bar = {"desc": path.name, "unit": "frame", "file": sys.stderr}

    def frames(self, raw: bool) -> Iterator[Frame]:
        depth_of = None
        if self.depth is not None:
            depth_of = DepthFrames(self.depth, raw=raw, reading=self.depth_reading)
        for index, rgb in iter_video(self.path, self.every, self.max_frames):
            d = depth_of(index) if depth_of is not None else None
            yield Frame(rgb, d, f"frame_{index:06d}", {"frame": index})

    def save(self, frame: Frame, result: Any, info: dict[str, Any]) -> dict[str, Any]:
        """Write the frame's images (no json of its own); its record."""
        from geomprompt.predict.saving import save_result

        files = save_result(result, frame.rgb, self.folder, frame.stem, write_json=False)
        return {**frame.record, **result.summary(), **files}

    def finish(self, records: list[dict[str, Any]], pipe: Any) -> list[dict[str, Any]]:
        """Write ``OUT/<video>.json`` (the pipeline's info, every frame's record); one entry."""
        from geomprompt.utils import write_json

        summary = {"input": str(self.path), **pipe.info, "class_names": pipe.class_names}
        summary["depth"] = None if self.depth is None else str(self.depth)
        summary["frames"] = records
        return [{"input": str(self.path), "summary": str(write_json(self.summary_file, summary))}]


def frame_sources(
    jobs: list[tuple[str, Path, Path | None]],
    out: Path,
    every: int,
    max_frames: int | None,
    recording: dict[str, Any] | None = None,
    depth_reading: Reading = ("minmax8", None, None),
) -> list[FrameSource]:
    """One source per ``(kind, path, depth)`` job (:func:`geomprompt.predict.io.input_jobs`), with
    output names made unique in job order.

    ``recording``: for recordings, ``{"options": RecordingOptions, "file": the --out .mcap or
    None, "rerun": the --rerun .rrd or None, "realsense": the --realsense-bag .bag or None}``;
    ``depth_reading``: ``(encoding, depth scale, depth format)`` of depth files."""
    from geomprompt.predict.recording_source import RecordingSource

    used: set[str] = set()
    sources: list[FrameSource] = []
    for kind, path, depth in jobs:
        if kind == "recording":
            rec = recording or {}
            stem = unique_stem(path.stem if path.is_file() else path.name, used)
            file = rec.get("file")
            target, summary = (file, None) if file else (out / stem, out / f"{stem}.json")
            sources.append(RecordingSource(path, target, summary, rec.get("rerun"),
                                           rec.get("options"), rec.get("realsense")))  # fmt: skip
        elif kind in ("realsense", "camera"):
            sources.append(_live(kind, path, out, used, recording or {}))
        elif kind == "image":
            sources.append(ImageSource(path, depth, out, unique_stem(path.stem, used)))
        elif kind == "folder":
            sources.append(FolderSource(path, depth, out / unique_stem(path.name, used)))
        else:
            stem = unique_stem(path.stem, used)
            sources.append(VideoSource(path, depth, out, stem, every, max_frames))
    for source in sources:
        source.depth_reading = depth_reading
    return sources


def _live(kind: str, path: Path, out: Path, used: set[str], rec: dict[str, Any]) -> FrameSource:
    """The source of a live camera (:mod:`geomprompt.predict.live`), started now."""
    from geomprompt.predict.live import CameraReader, LiveSource, RealSenseReader

    o = rec["options"]
    name = "realsense" if kind == "realsense" else str(path).replace(":", "")
    stem = unique_stem(name, used)
    if kind == "realsense":
        reader: Any = RealSenseReader(rec.get("realsense_device"), o.every, o.max_frames)
    else:
        reader = CameraReader(int(str(path).split(":", 1)[1]), o.every, o.max_frames)
    file = rec.get("file")
    target, summary = (file, None) if file else (out / stem, out / f"{stem}.json")
    return LiveSource(name, reader, target, summary, rec.get("rerun"))
