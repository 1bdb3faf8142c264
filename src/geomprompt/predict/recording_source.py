"""A robot recording as an input of ``geomprompt predict``: :class:`RecordingSource`.

The recording is opened, its topics found and its first messages decoded when the source is
built (before any model loads), so a missing topic, an unsupported encoding or unregistered
depth is one line before the work starts. While it runs, each frame's labels, overlay and route
go to the output recording (:class:`~geomprompt.recordings.RecordingWriter`) and, with
``--rerun``, to a Rerun file; a record per frame goes to ``OUT/<stem>.json`` when ``--out`` is
a folder. The outputs are closed (finished, valid) also when the run stops early: Ctrl-C, or a
damaged recording, which is reported after the frames read before the damage are written.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from geomprompt.predict.sources import Frame, FrameSource

__all__ = ["RecordingSource"]


class RecordingSource(FrameSource):
    """One recording. ``target``: the output ``.mcap`` file or ROS 2 bag folder; ``summary``:
    the ``<stem>.json`` of the frames' records (``None``: none); ``rerun``: a ``.rrd`` or
    ``None``; ``realsense``: a RealSense ``.bag`` of the frames and overlays, or ``None``."""

    sequence = True
    resume = False  # set by predict --resume: continue the killed run's output

    def __init__(self, path: Path, target: Path, summary: Path | None, rerun: Path | None,
                 options: Any, realsense: Path | None = None) -> None:  # fmt: skip
        from geomprompt.recordings import RecordingReader

        super().__init__(path, None, target)
        self.target, self.summary_file, self.rerun = target, summary, rerun
        self.realsense = realsense
        self.reader = RecordingReader(path, options)
        self.bar = {"desc": path.name, "unit": "frame", "file": sys.stderr,
                    "total": self.reader.total}  # fmt: skip
        self.damage: str | None = None
        self.frames_written = 0

    def frames(self, raw: bool) -> Iterator[Frame]:
        """The paired frames as :class:`Frame` s, depth encoded for the segmenter (``None``
        where none was paired); :meth:`run` uses the reader directly to time each stage."""
        from geomprompt.depth_encoding import encode_depth

        for f in self.reader:
            depth = None if f.depth_m is None else encode_depth(f.depth_m, self.depth_reading[0])
            yield Frame(f.rgb, depth, f"frame_{f.index:06d}", f.record())

    def run(self, pipe: Any, raw: bool, bar: Any = None) -> list[dict[str, Any]]:
        """Segment every frame, writing the outputs as it goes; the frames' records."""
        from geomprompt.predict.overlay import palette
        from geomprompt.predict.recording import run_recording
        from geomprompt.predict.saving import overlay_and_legend
        from geomprompt.recordings import RecordingWriter, RerunWriter

        for note in self.reader.notes:
            print(f"{self.path.name}: {note}", file=sys.stderr)
        seen = len(self.reader.notes)
        killed = self._set_aside() if self.resume else None
        for old in (self.target, self.rerun, self.realsense):  # allowed by --force
            if old is not None and old.exists():
                shutil.rmtree(old) if old.is_dir() else old.unlink()
        writer = RecordingWriter(self.target, pipe.class_names)
        records: list[dict[str, Any]] = []
        frames: Any = self.reader
        if killed is not None:
            records, frames = self._replay(writer, killed)
            if bar is not None:
                bar.update(len(records))
        rerun = realsense = None
        try:
            if self.rerun is not None:
                colours = palette(len(pipe.class_names))
                rerun = RerunWriter(self.rerun, pipe.class_names, colours, self.reader.camera)
            if self.realsense is not None:
                from geomprompt.recordings.realsense_out import SegmentationBag

                realsense = SegmentationBag(self.realsense, self.reader.camera,
                                            self.reader.topics.depth is not None,
                                            f"geomprompt {self.path.name}")  # fmt: skip
        except BaseException:  # the outputs begun are removed by run_predict
            writer.close()
            if rerun is not None:
                rerun.close()
            raise
        try:
            for frame, result, record in run_recording(pipe, frames):
                overlay, legend = overlay_and_legend(result, frame.rgb)
                writer.write(frame, result.labels, overlay, legend, record)
                if rerun is not None:
                    rerun.write(frame, result, record)
                if realsense is not None:
                    realsense.write(frame, overlay)
                records.append({**frame.record(), **record, **result.summary()})
                if bar is not None:
                    bar.update(1)
        finally:
            writer.close()
            if rerun is not None:
                rerun.close()
            if realsense is not None:
                realsense.close()
            self.frames_written = writer.frames
        for note in self.reader.notes[seen:]:
            if "damaged" in note or "ends inside" in note or "no readable index" in note:
                self.damage = note
            else:
                print(f"{self.path.name}: {note}", file=sys.stderr)
        return records

    def _set_aside(self) -> Path:
        """``--resume``: the killed run's output, moved to a hidden name beside it (its frames
        are replayed into a new output, then it is deleted)."""
        aside = self.target.with_name(f".{self.target.name}.killed")
        if aside.exists():  # a resume that was itself killed while replaying: the older copy
            return aside
        self.target.rename(aside)
        return aside

    def _replay(self, writer: Any, killed: Path) -> tuple[list[dict[str, Any]], Iterator[Any]]:
        """Write the frames the killed run finished (read back from ``killed``) to ``writer``;
        their records and the reader's frames after them."""
        import json

        from geomprompt.recordings.bag import RecordingError
        from geomprompt.recordings.recover import finished_frames
        from geomprompt.recordings.writer import TOPICS

        file = killed if killed.is_file() else killed / f"{self.target.name}.mcap"
        messages, stamps = finished_frames(file, TOPICS)
        records = []
        for topic, log_ns, data in messages:
            writer.replay(topic, log_ns, data)
            if topic == TOPICS["route"]:
                text = writer.ts.deserialize_cdr(data, "std_msgs/msg/String").data
                records.append({**json.loads(text), "resumed": True})
        shutil.rmtree(killed) if killed.is_dir() else killed.unlink()
        print(f"{self.path.name}: --resume: {len(stamps)} frames kept from the killed run",
              file=sys.stderr)  # fmt: skip

        def rest() -> Iterator[Any]:
            frames = iter(self.reader)
            for i, stamp in enumerate(stamps):
                frame = next(frames, None)
                if frame is None or frame.log_ns != stamp:
                    raise RecordingError(
                        f"--resume: frame {i} of {self.target} does not match frame {i} of "
                        f"{self.path} read with these settings: it was made from another "
                        "recording or settings; pass --force to start over"
                    )
            yield from frames

        return records, rest()

    def finish(self, records: list[dict[str, Any]], pipe: Any) -> list[dict[str, Any]]:
        """Write ``<stem>.json`` (when asked for); one entry naming the outputs."""
        from geomprompt.utils import write_json

        entry: dict[str, Any] = {"input": str(self.path), "recording": str(self.target),
                                 "frames": len(records)}  # fmt: skip
        if self.rerun is not None:
            entry["rerun"] = str(self.rerun)
        if self.realsense is not None:
            entry["realsense_bag"] = str(self.realsense)
        if self.summary_file is not None:
            summary = {"input": str(self.path), **pipe.info, "class_names": pipe.class_names,
                       "topics": {"color": self.reader.topics.color.topic,
                                  "depth": getattr(self.reader.topics.depth, "topic", None)},
                       "max_dt_s": self.reader.max_dt, "stamps": self.reader.stamps,
                       "depth_scale_m": self.reader.depth_scale,
                       "depth_encoding": pipe.depth_encoding, "notes": self.reader.notes,
                       "frames": records}  # fmt: skip
            if self.reader.realsense is not None:
                rs = self.reader.realsense
                summary["realsense"] = {"layout": rs.layout, "depth_units_m": rs.depth_units,
                                        "streams": rs.profiles}  # fmt: skip
            entry["summary"] = str(write_json(self.summary_file, summary))
        return [entry]
