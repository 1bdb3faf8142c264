"""A bare rosbag2 SQLite file (``.db3`` without ``metadata.yaml``), as librealsense 2.57+ writes
it: topics and messages read from its two tables, messages deserialised with rosbags' ROS 2
Humble typestore (the file carries no type definitions)."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator, Sequence
from pathlib import Path

from geomprompt.recordings.bag import RawMessage, RecordingError, TopicInfo

__all__ = ["Db3"]


class Db3:
    """``Db3(path)``: :attr:`topics` and :meth:`messages` of a bare ``.db3`` (read only)."""

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        try:
            self.db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            rows = self.db.execute("SELECT id, name, type FROM topics").fetchall()
        except sqlite3.Error as err:
            raise RecordingError(
                f"cannot read {path} as a rosbag2 SQLite file (tables topics, messages): {err}"
            ) from None
        self.names = {tid: (name, kind) for tid, name, kind in rows}
        store = get_typestore(Stores.ROS2_HUMBLE)
        self.deserialize = store.deserialize_cdr

    @property
    def topics(self) -> list[TopicInfo]:
        counts = dict(
            self.db.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id").fetchall()
        )
        found = [TopicInfo(n, k, int(counts.get(tid, 0))) for tid, (n, k) in self.names.items()]
        return sorted(found, key=lambda t: (t.topic, t.msgtype))

    def messages(self, topics: Sequence[str]) -> Iterator[RawMessage]:
        """The messages of ``topics`` in receive order (ties in write order)."""
        ids = [tid for tid, (name, _) in self.names.items() if name in topics]
        if not ids:
            return
        marks = ",".join("?" * len(ids))
        query = (f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) "
                 "ORDER BY timestamp, id")  # fmt: skip
        for tid, log_ns, data in self.db.execute(query, ids):
            name, kind = self.names[tid]
            yield RawMessage(name, kind, int(log_ns), data, self.deserialize)

    def close(self) -> None:
        self.db.close()
