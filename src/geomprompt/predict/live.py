"""Live cameras as inputs of ``geomprompt predict``: ``predict realsense`` (a RealSense through
librealsense's ``rs.pipeline``, depth aligned to the colour camera; the ``realsense`` extra)
and ``predict --camera N`` (an OpenCV camera, colour only: every frame goes to GeomPrompt).

Their frames go through the same routes and outputs as a recording's
(:class:`~geomprompt.predict.recording_source.RecordingSource`): ``OUT/<name>/`` (labels,
overlay and route per frame, a ROS 2 bag), ``OUT/<name>.json``, ``--rerun``. ``--max-frames``
stops after N frames; Ctrl-C stops after the frame being segmented, and the outputs are finished
as after the last frame. ``--realsense-device`` names a camera by serial number, or a recording
librealsense wrote (``.bag``, ``.db3``), which librealsense's own playback device then plays
through the same ``rs.pipeline`` as a camera.
"""

from __future__ import annotations

import abc
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from geomprompt.predict.recording_source import RecordingSource
from geomprompt.recordings.bag import RecordingError
from geomprompt.recordings.reader import RecordedFrame

__all__ = ["CameraReader", "LiveSource", "RealSenseReader", "live_name"]

#: Milliseconds a frame may take to come before the camera is said to have stopped sending.
_WAIT_MS = 5000
#: Milliseconds of one wait for frames (a recording played back ends between two).
_SLICE_MS = 100


def live_name(token: str) -> str | None:
    """``"realsense"`` or ``"camera"`` for the INPUT tokens of live cameras, else ``None``."""
    return (
        "realsense" if token == "realsense" else "camera" if token.startswith("camera:") else None
    )


class _Interrupt:
    """Ctrl-C while frames stream sets :attr:`hit` instead of raising (main thread only), so
    the frame being segmented is finished and the outputs are closed as at the end."""

    def __init__(self) -> None:
        self.hit = False
        self._old: Any = None

    def __enter__(self) -> _Interrupt:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, *_: Any) -> None:
        self.hit = True

    def __exit__(self, *exc: object) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


class _LiveReader(abc.ABC):
    """What :class:`RecordingSource` reads of a reader: frames, notes, camera, topics, ..."""

    stamps = "receive"
    max_dt = 0.0
    depth_scale: float | None = None
    realsense = None

    def __init__(self, name: str, every: int, max_frames: int | None) -> None:
        self.notes: list[str] = []
        self.camera: dict[str, Any] | None = None
        self.every, self.max_frames = every, max_frames
        self.total = max_frames
        self.topics = SimpleNamespace(color=SimpleNamespace(topic=f"{name}:color"), depth=None)

    def _note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    @abc.abstractmethod
    def _frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray | None, int, float | None]]:
        """``(index, rgb, depth metres or None, stamp ns, depth stamp - colour stamp in ms or
        None)``."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Stop the camera (or the playback)."""

    def __iter__(self) -> Iterator[RecordedFrame]:
        done = seen = 0
        with _Interrupt() as stop:
            try:
                for index, rgb, depth, stamp, dt_ms in self._frames():
                    if stop.hit:
                        break
                    seen += 1
                    if (seen - 1) % self.every:
                        continue
                    header = SimpleNamespace(
                        stamp=SimpleNamespace(sec=stamp // 10**9, nanosec=stamp % 10**9),
                        frame_id="camera_color_optical_frame",
                    )
                    yield RecordedFrame(index, stamp, time.time_ns(), header.frame_id, rgb,
                                        depth, depth is not None, dt_ms, header, self.stamps)  # fmt: skip
                    done += 1
                    if stop.hit or (self.max_frames and done >= self.max_frames):
                        break
            finally:
                self._close()
            if stop.hit:
                self._note(f"stopped by Ctrl-C after {done} frames; the outputs hold them all")


class RealSenseReader(_LiveReader):
    """Frames of a RealSense (``device``: a serial number, ``None`` for the first camera found)
    or of a librealsense recording played back (``device`` a ``.bag`` / ``.db3``): colour
    ``rgb8`` and ``z16`` depth aligned to the colour camera (``rs.align``), in metres by the
    device's depth units, stamped with the sensor's timestamps. Each colour frame is read once
    (the pipeline's framesets repeat a frame until the next one comes), and its depth is paired
    when the depth frame's timestamp lies within half a colour period of its own, else the
    frame has none (a dropped depth frame: GeomPrompt). The pipeline starts here, so a missing
    camera is reported before any model loads."""

    stamps = "sensor"

    def __init__(self, device: str | None, every: int = 1, max_frames: int | None = None) -> None:
        from geomprompt.extras import require

        super().__init__("realsense", every, max_frames)
        rs = require("pyrealsense2", "predict realsense")
        self.rs, self.pipe = rs, rs.pipeline()
        cfg = rs.config()
        self.file = device is not None and Path(device).suffix.lower() in (".bag", ".db3")
        if self.file:
            if not Path(device).is_file():
                raise RecordingError(f"--realsense-device {device}: no such recording")
            cfg.enable_device_from_file(str(device), repeat_playback=False)
        else:
            if device is not None:
                cfg.enable_device(device)
            cfg.enable_stream(rs.stream.color, rs.format.rgb8, 30)
            cfg.enable_stream(rs.stream.depth, rs.format.z16, 30)
        try:
            profile = self.pipe.start(cfg)
        except RuntimeError as err:
            which = f"--realsense-device {device}" if device else "a RealSense camera"
            raise RecordingError(
                f"cannot start {which} ({err}): connect the camera (USB 3), check it with "
                "rs-enumerate-devices, or give a recording with --realsense-device FILE.bag"
            ) from None
        dev = profile.get_device()
        self.playback = dev.as_playback() if self.file else None
        if self.playback is not None:
            self.playback.set_real_time(False)  # every recorded frame, none skipped
        self.align = rs.align(rs.stream.color)
        colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
        self.max_dt = 0.5 / max(colour.fps(), 1)
        k = colour.get_intrinsics()
        self.camera = {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy,
                       "cx": k.ppx, "cy": k.ppy, "frame_id": "camera_color_optical_frame"}  # fmt: skip
        sensors = dev.query_sensors()
        depth = [s for s in sensors if s.is_depth_sensor()]
        self.depth_scale = depth[0].as_depth_sensor().get_depth_scale() if depth else None
        self.device = (
            dev.get_info(rs.camera_info.name) if dev.supports(rs.camera_info.name) else "?"
        )
        self._note(f"{self.device}: depth aligned to the colour camera, "
                   f"{self.depth_scale or 0.001:g} m per depth unit")  # fmt: skip

    def _frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray | None, int, float | None]]:
        from geomprompt.depth_encoding import metric_depth

        last, waited = -1, 0
        while True:
            ok, frames = self.pipe.try_wait_for_frames(_SLICE_MS)
            if not ok:
                waited += _SLICE_MS
                ended = self.playback is not None and (
                    self.playback.current_status() == self.rs.playback_status.stopped
                )
                if ended:
                    return
                if waited >= _WAIT_MS:
                    self._note(f"the camera sent no frame for {_WAIT_MS / 1000:g} s: stopped")
                    return
                continue
            waited = 0
            colour = frames.get_color_frame()
            if not colour or colour.get_frame_number() <= last:
                continue  # no colour, or the colour frame of the previous frameset again
            last = colour.get_frame_number()
            raw, dt_ms, depth = frames.get_depth_frame(), None, None
            if raw:
                dt_ms = raw.get_timestamp() - colour.get_timestamp()
            rgb = np.asanyarray(colour.get_data()).copy()
            if dt_ms is not None and abs(dt_ms) <= self.max_dt * 1e3:
                aligned = self.align.process(frames)
                d = aligned.get_depth_frame()
                depth = metric_depth(np.asanyarray(d.get_data()).copy(), d.get_units())
                rgb = np.asanyarray(aligned.get_color_frame().get_data()).copy()
            yield last, rgb, depth, int(round(colour.get_timestamp() * 1e6)), dt_ms

    def _close(self) -> None:
        try:
            self.pipe.stop()
        except RuntimeError:
            pass


class CameraReader(_LiveReader):
    """Colour frames of OpenCV camera ``index`` (no depth: GeomPrompt's route), stamped when
    read."""

    def __init__(self, index: int, every: int = 1, max_frames: int | None = None) -> None:
        import cv2

        super().__init__(f"camera{index}", every, max_frames)
        self.index = index
        self.cap = cv2.VideoCapture(index)
        if not self.cap.isOpened():
            raise RecordingError(
                f"--camera {index}: OpenCV cannot open camera {index}; list the cameras (e.g. "
                "v4l2-ctl --list-devices) and give another index"
            )
        self._note(f"camera {index}: colour only, every frame segmented from RGB (GeomPrompt)")

    def _frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray | None, int, float | None]]:
        index = 0
        while True:
            ok, bgr = self.cap.read()
            if not ok:
                self._note(f"camera {self.index} sent no more frames: stopped")
                return
            yield index, np.ascontiguousarray(bgr[..., ::-1]), None, time.time_ns(), None
            index += 1

    def _close(self) -> None:
        self.cap.release()


class LiveSource(RecordingSource):
    """A live camera as a :class:`RecordingSource` (same outputs); ``reader``: a
    :class:`RealSenseReader` or :class:`CameraReader`."""

    def __init__(self, name: str, reader: _LiveReader, target: Path, summary: Path | None,
                 rerun: Path | None) -> None:  # fmt: skip
        import sys

        super(RecordingSource, self).__init__(Path(name), None, target)
        self.target, self.summary_file, self.rerun = target, summary, rerun
        self.realsense: Path | None = None  # --realsense-bag: recordings only
        self.reader = reader
        self.bar = {"desc": name, "unit": "frame", "file": sys.stderr, "total": reader.total}
        self.damage = None
        self.frames_written = 0
