"""Paired RGB-D frames out of a recording: :class:`RecordingReader`.

    from geomprompt.recordings import RecordingOptions, RecordingReader

    reader = RecordingReader("run.bag", RecordingOptions(max_dt=0.02))
    for frame in reader:            # RecordedFrame: rgb (H,W,3) uint8, depth_m (H,W) metres
        ...

Topics are found by :func:`~geomprompt.recordings.topics.find_topics`, colour and depth paired
by :class:`~geomprompt.recordings.pairing.Pairer`, depth decoded to metres by
:func:`geomprompt.depth_encoding.metric_depth`. Depth of another size than the colour but
of the same aspect ratio is resized to it (nearest neighbour, said once in :attr:`notes`);
another aspect ratio is refused (the depth is not registered to the colour camera).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.recordings.bag import RawMessage, RecordingError, open_recording
from geomprompt.recordings.decode import camera_of, decode_colour, decode_depth_message, stamp_ns
from geomprompt.recordings.pairing import Pairer, default_max_dt
from geomprompt.recordings.topics import Topics, find_topics

__all__ = ["RecordedFrame", "RecordingOptions", "RecordingReader"]

_ASPECT_TOLERANCE = 0.03
_PERIOD_SAMPLE = 30


@dataclass
class RecordingOptions:
    """How a recording is read.

    Attributes:
        color_topic, depth_topic, camera_info_topic: topics (``None``: found, see
            :func:`~geomprompt.recordings.topics.find_topics`).
        max_dt: seconds a depth stamp may differ from its colour frame's (``None``: half the
            colour period measured from the stamps).
        depth_scale: metres per stored depth unit (``None``: 16-bit millimetres, float metres).
        every: every N-th colour frame; max_frames: at most this many (``None``: all).
    """

    color_topic: str | None = None
    depth_topic: str | None = None
    camera_info_topic: str | None = None
    max_dt: float | None = None
    depth_scale: float | None = None
    every: int = 1
    max_frames: int | None = None


@dataclass
class RecordedFrame:
    """One colour frame and its paired depth.

    Attributes:
        index: the colour message's index in the recording (0-based).
        stamp_ns: its stamp; log_ns: its receive time; frame_id: its header frame.
        rgb: ``(H, W, 3)`` uint8; depth_m: ``(H, W)`` float32 metres (NaN holes) or ``None``.
        depth_paired: a depth message lay within ``max_dt``; depth_dt_ms: the nearest depth's
            stamp minus the colour stamp (``None`` without depth messages).
    """

    index: int
    stamp_ns: int
    log_ns: int
    frame_id: str
    rgb: np.ndarray
    depth_m: np.ndarray | None
    depth_paired: bool
    depth_dt_ms: float | None
    header: Any = field(default=None, repr=False)

    def record(self) -> dict[str, Any]:
        """JSON-ready fields of the frame's record."""
        dt = None if self.depth_dt_ms is None else round(self.depth_dt_ms, 3)
        return {"frame": self.index, "stamp_ns": self.stamp_ns, "frame_id": self.frame_id,
                "depth_paired": self.depth_paired, "depth_dt_ms": dt}  # fmt: skip


class RecordingReader:
    """The paired frames of a recording (iterate it; each pass reads the file again).

    Attributes:
        notes: what was handled on the way (no depth topic, resized depth, a damaged end),
            each said once; topics: the :class:`Topics` used; camera: the CameraInfo's
            intrinsics (``None`` without one); max_dt: the pairing window in seconds;
            total: the number of frames the pass yields (from the message counts).
    """

    def __init__(self, path: str | Path, options: RecordingOptions | None = None) -> None:
        self.path = Path(path)
        self.options = options or RecordingOptions()
        self.notes: list[str] = []
        self.camera: dict[str, Any] | None = None
        self.topics, self.max_dt, self.total = self._inspect()

    def _note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    def _inspect(self) -> tuple[Topics, float, int]:
        """Topics, the pairing window and the frame count, from a short first read; the first
        colour and depth messages are decoded so bad encodings and sizes fail here."""
        o = self.options
        with open_recording(self.path) as rec:
            topics = find_topics(rec, o.color_topic, o.depth_topic, o.camera_info_topic)
            first_depth: RawMessage | None = None
            stamps: list[int] = []
            wanted = [topics.color.topic] + ([topics.depth.topic] if topics.depth else [])
            for m in rec.messages(wanted):
                if m.topic == topics.color.topic:
                    msg = m.decode()
                    if not stamps:
                        first_rgb = _pixels(decode_colour(msg, m.msgtype), m, msg, "colour")
                    stamps.append(stamp_ns(msg, m.log_ns))
                elif first_depth is None:
                    first_depth = m
                if len(stamps) >= _PERIOD_SAMPLE and (first_depth or not topics.depth):
                    break
            if not stamps:
                raise RecordingError(f"{self.path}: the colour topic {topics.color.topic} is empty")
            if topics.info is not None:
                for m in rec.messages([topics.info.topic]):
                    self.camera = camera_of(m.decode())
                    break
            depth0 = self._metric(first_depth) if first_depth is not None else None
        if topics.depth is None:
            self._note("the recording has no depth topic: every frame is segmented from RGB")
        if depth0 is not None:
            self._fit(depth0, first_rgb.shape[:2])
        max_dt = o.max_dt if o.max_dt is not None else default_max_dt(stamps)
        total = -(-topics.color.count // o.every)
        return topics, max_dt, min(total, o.max_frames) if o.max_frames else total

    def _metric(self, m: RawMessage) -> np.ndarray:
        from geomprompt.depth_encoding import metric_depth

        try:
            msg = m.decode()
            stored = _pixels(decode_depth_message(msg, m.msgtype), m, msg, "depth")
            return metric_depth(stored, self.options.depth_scale)
        except ValueError as err:
            if isinstance(err, RecordingError):
                raise
            raise RecordingError(f"depth topic {m.topic}: {err}") from None

    def _fit(self, depth: np.ndarray, hw: tuple[int, ...]) -> np.ndarray:
        """``depth`` at the colour size ``hw`` (nearest), or a refusal for another aspect."""
        if depth.shape == tuple(hw):
            return depth
        import cv2

        dh, dw = depth.shape
        size = f"depth {dh}x{dw} and colour {hw[0]}x{hw[1]} (HxW)"
        if abs(dw / dh - hw[1] / hw[0]) / (hw[1] / hw[0]) > _ASPECT_TOLERANCE:
            raise RecordingError(
                f"{size} have different aspect ratios: the depth is not registered to the colour "
                "camera; record the depth aligned to the colour (e.g. RealSense "
                "aligned_depth_to_color) and name it with --depth-topic"
            )
        cam = (
            f"; the colour CameraInfo is {self.camera['height']}x{self.camera['width']}"
            if self.camera
            else ""
        )
        self._note(f"{size} differ: depth resized to the colour (nearest){cam}")
        return cv2.resize(depth, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)

    def __len__(self) -> int:
        return self.total

    def __iter__(self) -> Iterator[RecordedFrame]:
        o, t = self.options, self.topics
        pairer = Pairer(self.max_dt)
        wanted = [t.color.topic] + ([t.depth.topic] if t.depth else [])
        index = done = 0
        last = None
        with open_recording(self.path) as rec:
            for m in rec.messages(wanted):
                if m.topic != t.color.topic:
                    pairer.push_depth(stamp_ns(m.decode(), m.log_ns), m)
                    continue
                if index % o.every == 0:
                    msg = m.decode()
                    s = stamp_ns(msg, m.log_ns)
                    if last is not None and s < last:
                        self._note(
                            "colour stamps go backwards in places: frames kept in receive order"
                        )
                    last = s
                    for p in pairer.push_colour(s, (index, m, msg)):
                        yield self._frame(p)
                        done += 1
                        if o.max_frames and done >= o.max_frames:
                            return
                index += 1
            for p in pairer.finish():
                if o.max_frames and done >= o.max_frames:
                    break
                yield self._frame(p)
                done += 1
            for n in rec.notes:
                self._note(n)

    def _frame(self, p: Any) -> RecordedFrame:
        index, m, msg = p.colour
        rgb = _pixels(decode_colour(msg, m.msgtype), m, msg, "colour")
        depth = self._fit(self._metric(p.depth), rgb.shape[:2]) if p.depth is not None else None
        dt = None if p.dt_ns is None else p.dt_ns / 1e6
        return RecordedFrame(index, p.stamp, m.log_ns, str(msg.header.frame_id), rgb, depth,
                             depth is not None, dt, msg.header)  # fmt: skip


def _pixels(image: np.ndarray, m: RawMessage, msg: Any, what: str) -> np.ndarray:
    """``image`` (decoded from the message ``m``), or a :class:`RecordingError` naming the
    topic and the stamp when it has no pixels (a 0x0 image)."""
    if image.size:
        return image
    h, w = image.shape[:2]
    raise RecordingError(
        f"{what} topic {m.topic}: the message stamped {stamp_ns(msg, m.log_ns)} ns is a {h}x{w} "
        "image (no pixels); cut the recording before it, or name another topic"
    )
