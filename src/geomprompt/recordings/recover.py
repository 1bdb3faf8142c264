"""Repairing an MCAP file cut short (a run killed while writing it, a copy cut off): every
message that can still be read is rewritten into a new, valid file with its summary and index
(:func:`recover_mcap`, ``geomprompt recover FILE``), by the ``mcap`` package's own stream
reader (CRCs checked) and writer.

Reading stops at the first record that is cut or damaged; the messages before it are kept. A
file that ends properly (its footer read) is copied as it is, message by message.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geomprompt.recordings.bag import RecordingError

__all__ = ["McapScan", "finished_frames", "recover_mcap"]


@dataclass
class McapScan:
    """The readable part of the MCAP file ``path``: :meth:`messages` yields it; afterwards
    ``complete`` says whether the file ended properly and ``stopped`` why reading stopped
    early (``None``: it did not)."""

    path: Path
    profile: str = ""
    library: str = ""
    complete: bool = False
    stopped: str | None = None
    count: int = 0

    def messages(self) -> Iterator[tuple[Any, Any, Any]]:
        """``(schema, channel, message)`` (the ``mcap.records`` of each readable message, in
        file order; ``schema`` ``None`` for a channel without one)."""
        from mcap.records import Channel, DataEnd, Footer, Header, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        with open(self.path, "rb") as f:
            records = StreamReader(f, validate_crcs=True).records
            while True:
                try:
                    rec = next(records, None)
                except Exception as err:  # the reader's or a decompressor's error on a cut record
                    self.stopped = (
                        f"cut or damaged at byte {f.tell()} ({type(err).__name__} {err})".strip()
                    )
                    return
                if rec is None:
                    self.stopped = "the file ends without its footer"
                    return
                if isinstance(rec, Header):
                    self.profile, self.library = rec.profile, rec.library
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    channel = channels[rec.channel_id]
                    self.count += 1
                    yield schemas.get(channel.schema_id), channel, rec
                elif isinstance(rec, (DataEnd, Footer)):
                    self.complete = True
                    return


def recover_mcap(path: str | os.PathLike, out: str | os.PathLike) -> McapScan:
    """Write the readable messages of the MCAP file ``path`` (:class:`McapScan`) to ``out``, a
    valid MCAP with summary and index (written to a temporary name, then renamed); ``path`` is
    only read. Returns the scan (messages kept, whether and why reading stopped early).

    Raises:
        RecordingError: ``path`` is no MCAP file (its magic bytes), or nothing in it is
            readable.
    """
    from mcap.writer import CompressionType, Writer

    from geomprompt.utils import atomic_write

    path = Path(path)
    with open(path, "rb") as f:
        if f.read(5) != b"\x89MCAP":
            raise RecordingError(f"{path} is not an MCAP file (it does not start as one)")
    scan = McapScan(path)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as stream:
            writer = Writer(stream, compression=CompressionType.ZSTD)
            ids: dict[tuple[str, int], int] = {}
            started = False
            for schema, channel, msg in scan.messages():
                if not started:
                    writer.start(profile=scan.profile, library=scan.library or "geomprompt")
                    started = True
                if schema is not None and ("schema", schema.id) not in ids:
                    ids["schema", schema.id] = writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                if ("channel", channel.id) not in ids:
                    ids["channel", channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding,
                        ids.get(("schema", channel.schema_id), 0), dict(channel.metadata),
                    )  # fmt: skip
                writer.add_message(ids["channel", channel.id], msg.log_time, msg.data,
                                   msg.publish_time, msg.sequence)  # fmt: skip
            if not started:
                raise RecordingError(
                    f"{path}: no message can be read from it ({scan.stopped}): nothing to recover"
                )
            writer.finish()

    atomic_write(out, write)
    return scan


def finished_frames(
    file: Path, topics: dict[str, str]
) -> tuple[list[tuple[str, int, bytes]], list[int]]:
    """The messages of the frames a killed ``predict`` run finished in its output ``file``
    (``topics``: :data:`~geomprompt.recordings.writer.TOPICS`), as ``(topic, log_ns, data)``
    in file order, and those frames' log times. A frame is finished when its route message
    (written last) was read; the class names are kept with the first frame."""
    scan = McapScan(file)
    found = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in scan.messages()
             if c.topic in topics.values()]  # fmt: skip
    stamps = [log for topic, log, _ in found if topic == topics["route"]]
    if not stamps:
        return [], []
    limit = {t: len(stamps) for t in topics.values()} | {topics["classes"]: 1}
    kept = []
    for message in found:
        if limit[message[0]] > 0:
            limit[message[0]] -= 1
            kept.append(message)
    if limit[topics["labels"]] or limit[topics["overlay"]]:
        raise RecordingError(f"{file}: a frame has its route but not its images")
    return kept, stamps
