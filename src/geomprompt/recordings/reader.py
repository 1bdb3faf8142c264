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

Stamps (``stamps``): ``header`` (the messages' header stamps), ``sensor`` (the camera's own
timestamps: for librealsense's rosbag2 layout those of the ``.../image/metadata`` messages, for
its ROS 1 layout the header stamps, which are the sensor's there) or ``receive`` (the times the
messages were logged); left out, ``sensor`` for librealsense's recordings and ``header`` for
others. The depth units of librealsense's recordings are read from the recording
(:mod:`geomprompt.recordings.realsense`) unless ``depth_scale`` is given.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from geomprompt.recordings.bag import RawMessage, RecordingError, open_recording
from geomprompt.recordings.decode import camera_of, decode_colour, decode_depth_message, stamp_ns
from geomprompt.recordings.pairing import MAX_DT_LIMIT, Pairer, check_max_dt, default_max_dt
from geomprompt.recordings.topics import Topics, find_topics

__all__ = ["RecordedFrame", "RecordingOptions", "RecordingReader"]

_ASPECT_TOLERANCE = 0.03
#: The ways to stamp frames (:class:`RecordingOptions` ``stamps``).
STAMPS = ("header", "sensor", "receive")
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
        stamps: ``header``, ``sensor`` or ``receive`` (``None``: by the layout, see the module).
    """

    color_topic: str | None = None
    depth_topic: str | None = None
    camera_info_topic: str | None = None
    max_dt: float | None = None
    depth_scale: float | None = None
    every: int = 1
    max_frames: int | None = None
    stamps: str | None = None


@dataclass
class RecordedFrame:
    """One colour frame and its paired depth.

    Attributes:
        index: the colour message's index in the recording (0-based).
        stamp_ns: its stamp; log_ns: its receive time; frame_id: its header frame; header:
            its header at ``stamp_ns`` (what the outputs are stamped with).
        rgb: ``(H, W, 3)`` uint8; depth_m: ``(H, W)`` float32 metres (NaN holes) or ``None``.
        depth_paired: a depth message lay within ``max_dt``; depth_dt_ms: the nearest depth's
            stamp minus the colour stamp (``None`` without depth messages); stamps: what
            ``stamp_ns`` is (``header``, ``sensor`` or ``receive``).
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
    stamps: str = "header"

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
            total: the number of frames the pass yields (from the message counts);
            realsense: the facts of a librealsense recording
            (:class:`~geomprompt.recordings.realsense.StreamFacts`, ``None`` for others);
            stamps: the stamps used (``header``, ``sensor`` or ``receive``); depth_scale: the
            metres per depth unit used (``None``: 16-bit millimetres, float metres).
    """

    def __init__(self, path: str | Path, options: RecordingOptions | None = None) -> None:
        self.path = Path(path)
        self.options = options or RecordingOptions()
        self.notes: list[str] = []
        self.camera: dict[str, Any] | None = None
        self.realsense: Any = None
        self.stamps, self.depth_scale = self.options.stamps or "header", self.options.depth_scale
        self._sensor: dict[tuple[str, int], int] = {}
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
            self._layout(rec, topics)
            first_depth: RawMessage | None = None
            stamps: list[int] = []
            depth_stamps: list[int] = []
            after = 0  # colour frames received after the first depth message
            wanted = [topics.color.topic] + ([topics.depth.topic] if topics.depth else [])
            for m in rec.messages(wanted):
                if m.topic == topics.color.topic:
                    msg = m.decode()
                    if not stamps:
                        first_rgb = _pixels(decode_colour(msg, m.msgtype), m, msg, "colour")
                    stamps.append(self._stamp(m, msg))
                    after += first_depth is not None
                else:
                    first_depth = first_depth or m
                    depth_stamps.append(self._stamp(m, m.decode()))
                if len(stamps) >= _PERIOD_SAMPLE and (after >= _PERIOD_SAMPLE or not topics.depth):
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
        max_dt = check_max_dt(o.max_dt) if o.max_dt is not None else default_max_dt(stamps)
        self._check_stamps(stamps, depth_stamps, max_dt, topics)
        total = -(-topics.color.count // o.every)
        return topics, max_dt, min(total, o.max_frames) if o.max_frames else total

    def _layout(self, rec: Any, topics: Topics) -> None:
        """Facts of a librealsense recording; the stamps and depth units to use."""
        from geomprompt.recordings.realsense import layout, stream_facts

        kind = layout(rec.topics)
        if kind is not None:
            depth = topics.depth.topic if topics.depth else None
            self.realsense = stream_facts(rec, kind, depth)
            units = self.realsense.depth_units
            if self.depth_scale is None and units and abs(units - 1e-3) > 1e-9:
                self.depth_scale = units
                self._note(f"depth units {units:g} m, as the recording says (--depth-scale "
                           "overrides)")  # fmt: skip
        if self.options.stamps is None:
            self.stamps = "sensor" if kind is not None else "header"
        if self.stamps not in STAMPS:
            raise RecordingError(f"--stamps {self.stamps!r}: choose one of {', '.join(STAMPS)}")
        if self.stamps == "sensor":
            if kind is None:
                raise RecordingError(
                    f"{self.path.name} records no sensor timestamps apart from its header "
                    "stamps (it is not a librealsense recording): use --stamps header or receive"
                )
            if kind == "realsense-rosbag2":
                self._sensor = self._sensor_stamps(rec, topics)

    def _sensor_stamps(self, rec: Any, topics: Topics) -> dict[tuple[str, int], int]:
        """``(image topic, receive ns) -> sensor ns`` from the rosbag2 layout's metadata."""
        from geomprompt.recordings.realsense import sensor_stamp_ns

        meta = self.realsense.metadata
        images = [t.topic for t in (topics.color, topics.depth) if t is not None]
        of = {meta[i]: i for i in images if i in meta}
        out: dict[tuple[str, int], int] = {}
        for m in rec.messages(list(of)):
            ns = sensor_stamp_ns(m.decode())
            if ns is not None:
                out[(of[m.topic], m.log_ns)] = ns
        if not out:
            self._note("the recording's metadata holds no sensor timestamps: header stamps used")
        return out

    def _stamp(self, m: RawMessage, msg: Any) -> int:
        """The stamp of message ``m`` (decoded: ``msg``) by :attr:`stamps`."""
        if self.stamps == "receive":
            return m.log_ns
        if self._sensor:
            ns = self._sensor.get((m.topic, m.log_ns))
            if ns is not None:
                return ns
            self._note("some frames have no sensor timestamp in the metadata: header stamp used")
        return stamp_ns(msg, m.log_ns)

    def _check_stamps(self, colour: list[int], depth: list[int], max_dt: float,
                      topics: Topics) -> None:  # fmt: skip
        """Stamps that would pair wrongly, from the first messages: every colour frame on one
        stamp, or no depth message near any colour frame (clocks apart), refused; repeated
        colour stamps and a window wider than the colour period, said once."""
        c = topics.color.topic
        if len(colour) > 1 and len(set(colour)) == 1 and topics.depth is not None:
            raise RecordingError(
                f"{self.path}: the first {len(colour)} colour frames of {c} all have the stamp "
                f"{colour[0]} ns, so depth cannot be paired to them by time; the driver wrote no "
                "real stamps: record again with stamps set"
            )
        repeated = len(colour) - len(set(colour))
        if repeated:
            self._note(
                f"{repeated} of the first {len(colour)} colour frames of {c} repeat an earlier "
                "frame's stamp: frames on one stamp are paired with the same depth message"
            )
        period = default_max_dt(colour) * 2
        if self.options.max_dt is not None and len(set(colour)) > 1 and max_dt > period:
            self._note(
                f"--max-dt {max_dt:g} s is wider than the colour period ({period:.3g} s): a frame "
                "whose depth was dropped takes a neighbouring frame's depth"
            )
        if not depth or not colour:
            return
        dts = np.asarray(depth, np.int64)[None, :] - np.asarray(colour, np.int64)[:, None]
        dt = dts[np.arange(len(colour)), np.abs(dts).argmin(axis=1)] / 1e9  # nearest, per frame
        closest = float(dt[np.abs(dt).argmin()])
        if abs(closest) <= max_dt:
            return
        where = (
            f"none of the first {len(colour)} colour frames of {c} has a depth message of "
            f"{topics.depth.topic} within --max-dt {max_dt:.3g} s: the closest depth stamp lies "
            f"{closest:+.3f} s from a colour stamp"
        )
        if abs(closest) > MAX_DT_LIMIT:
            raise RecordingError(
                f"{self.path}: {where}, so no frame would get depth; the two streams are not "
                "stamped on one clock: fix the stamps of the recording, or name another depth "
                "topic with --depth-topic"
            )
        self._note(f"{where}: such frames have missing depth (a wider --max-dt pairs them)")

    def _metric(self, m: RawMessage) -> np.ndarray:
        from geomprompt.depth_encoding import metric_depth

        msg = m.decode()
        scale = self.depth_scale
        frame_units = getattr(msg, "depth_units", None)  # librealsense 2.5x, per frame
        if self.options.depth_scale is None and frame_units:
            scale = float(frame_units)
        try:
            stored = _pixels(decode_depth_message(msg, m.msgtype), m, msg, "depth")
            return metric_depth(stored, scale)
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
                    pairer.push_depth(self._stamp(m, m.decode()), m)
                    continue
                if index % o.every == 0:
                    msg = m.decode()
                    s = self._stamp(m, msg)
                    if last is not None and s < last:
                        self._note(
                            "colour stamps go backwards in places: frames kept in receive order"
                        )
                    elif s == last:
                        self._note(
                            "colour frames repeat the previous frame's stamp in places: frames "
                            "on one stamp are paired with the same depth message"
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
        stamp = SimpleNamespace(sec=p.stamp // 10**9, nanosec=p.stamp % 10**9)
        header = SimpleNamespace(
            stamp=stamp, frame_id=str(msg.header.frame_id)
        )  # at the stamp used
        return RecordedFrame(index, p.stamp, m.log_ns, header.frame_id, rgb, depth,
                             depth is not None, dt, header, self.stamps)  # fmt: skip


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
