"""Opening a recording: a ROS 1 ``.bag``, a ROS 2 bag folder (``.db3`` or MCAP storage), a
bare ``.mcap`` file or a bare rosbag2 ``.db3`` file (as librealsense writes it,
:mod:`geomprompt.recordings.db3`), read with ``rosbags`` (the ``[robot]`` extra). A ROS 2 bag
without type definitions is read with ROS 2 Humble's; a ROS 1 ``Image`` longer than its
definition (librealsense 2.5x adds the depth units) is read by
:func:`geomprompt.recordings.realsense.ros1_image`.

:func:`open_recording` gives a :class:`Recording`: its topics with types and message counts,
and :meth:`Recording.messages`, a stream of :class:`RawMessage` in receive order, deserialised
one at a time (never the whole bag in memory). A truncated or damaged file whose index cannot be
read is read linearly instead (:mod:`geomprompt.recordings.salvage`): the messages up to the last
whole one, with a note saying so in :attr:`Recording.notes`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "RawMessage",
    "Recording",
    "RecordingError",
    "TopicInfo",
    "is_recording",
    "open_recording",
]


class RecordingError(ValueError):
    """A recording, topic or message that cannot be used (one line, exit 2 from the CLI)."""


@dataclass
class TopicInfo:
    """A topic of a recording: ``msgtype`` in ROS 2 spelling (``sensor_msgs/msg/Image``)."""

    topic: str
    msgtype: str
    count: int


@dataclass
class RawMessage:
    """One message: its topic and type, its receive (log) time in ns, and ``decode()``."""

    topic: str
    msgtype: str
    log_ns: int
    raw: Any
    deserialize: Any = field(repr=False)

    def decode(self) -> Any:
        """The message object (fields as in ROS 2: ``header.stamp.sec``, ``data``, ...)."""
        return self.deserialize(self.raw, self.msgtype)


def is_recording(path: Path) -> bool:
    """A ``.bag`` / ``.mcap`` / ``.db3`` file or a ROS 2 bag folder (one holding
    ``metadata.yaml``)."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in (".bag", ".mcap", ".db3")


def _tolerant(deserialize: Any) -> Any:
    """``deserialize`` that reads a ROS 1 ``sensor_msgs/Image`` with bytes beyond its
    definition (librealsense's ``depth_units``) instead of refusing it."""

    def read(raw: Any, msgtype: str) -> Any:
        try:
            return deserialize(raw, msgtype)
        except Exception as err:  # rosbags' deserialisers raise several types
            if msgtype != "sensor_msgs/msg/Image" or "size mismatch" not in str(err):
                raise
            from geomprompt.recordings.realsense import ros1_image

            return ros1_image(raw)

    return read


class Recording:
    """An open recording (a context manager); see :func:`open_recording`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.notes: list[str] = []
        self._reader: Any = None
        self._salvage: Any = None
        self._db3: Any = None

    def __enter__(self) -> Recording:
        from geomprompt.extras import require

        require("rosbags", "reading robot recordings")
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        if not self.path.exists():
            raise RecordingError(f"recording {self.path} does not exist")
        where = self.path
        if self.path.suffix.lower() == ".db3" and self.path.is_file():
            if not (self.path.parent / "metadata.yaml").is_file():
                from geomprompt.recordings.db3 import Db3

                self._db3 = Db3(self.path)
                return self
            where = self.path.parent
        try:
            humble = get_typestore(Stores.ROS2_HUMBLE)  # for bags without type definitions
            self._reader = AnyReader([where], default_typestore=humble)
            self._reader.open()
        except (AnyReaderError, OSError, KeyError, ValueError) as err:
            self._reader = None
            if self.path.is_dir():
                raise RecordingError(f"cannot read the ROS 2 bag {self.path}: {err}") from None
            from geomprompt.recordings.salvage import Salvage

            self._salvage = Salvage(self.path)
            self.notes.append(f"{self.path.name} has no readable index ({err}); read linearly")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._reader is not None:
            self._reader.close()
        if self._db3 is not None:
            self._db3.close()

    @property
    def topics(self) -> list[TopicInfo]:
        """Every topic, with its type and message count."""
        if self._salvage is not None:
            return self._salvage.topics
        if self._db3 is not None:
            return self._db3.topics
        counts: dict[tuple[str, str], int] = {}
        for c in self._reader.connections:
            counts[(c.topic, c.msgtype)] = counts.get((c.topic, c.msgtype), 0) + c.msgcount
        return [TopicInfo(t, m, n) for (t, m), n in sorted(counts.items())]

    def messages(self, topics: Sequence[str]) -> Iterator[RawMessage]:
        """The messages of ``topics`` in receive order. A damaged part stops the stream at the
        last whole message, with a note in :attr:`notes`."""
        if self._salvage is not None:
            for m in self._salvage.messages(topics, self.notes):
                m.deserialize = _tolerant(m.deserialize)
                yield m
            return
        if self._db3 is not None:
            yield from self._db3.messages(topics)
            return
        conns = [c for c in self._reader.connections if c.topic in topics]
        deserialize = _tolerant(self._reader.deserialize)
        done = 0
        try:
            for conn, log_ns, raw in self._reader.messages(connections=conns):
                yield RawMessage(conn.topic, conn.msgtype, int(log_ns), raw, deserialize)
                done += 1
        except Exception as err:  # rosbags raises several types on damaged data
            if isinstance(err, (GeneratorExit, KeyboardInterrupt)):
                raise
            self.notes.append(
                f"{self.path.name} is damaged after {done} messages ({type(err).__name__}: "
                f"{err}); stopped at the last whole message"
            )


def open_recording(path: str | Path) -> Recording:
    """``with open_recording(path) as rec: ...``: a ``.bag``, ``.mcap``, ``.db3`` or ROS 2 bag
    folder."""
    return Recording(Path(path))
