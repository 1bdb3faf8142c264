"""Reading a recording whose index is gone (a recorder killed, a copy cut short): a linear scan
from the start that keeps every whole message and stops at the first damaged record.

ROS 1 bags (format 2.0) are walked record by record (chunks uncompressed, ``bz2`` or ``lz4``);
MCAP files record by record (an uncompressed chunk cut short keeps its whole messages). Messages are deserialised with ``rosbags``' standard
type stores (ROS 1 Noetic, ROS 2 Humble), which cover ``sensor_msgs`` and ``std_msgs``.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from geomprompt.recordings.bag import RawMessage, RecordingError, TopicInfo

__all__ = ["Salvage"]

_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_MCAP_MAGIC = b"\x89MCAP"


def _ros1_type(name: str) -> str:
    """``sensor_msgs/Image`` -> ``sensor_msgs/msg/Image``."""
    pkg, _, msg = name.partition("/")
    return f"{pkg}/msg/{msg}"


def _fields(blob: bytes) -> dict[str, bytes]:
    out, i = {}, 0
    while i + 4 <= len(blob):
        (n,) = struct.unpack_from("<I", blob, i)
        key, _, value = blob[i + 4 : i + 4 + n].partition(b"=")
        out[key.decode()] = value
        i += 4 + n
    return out


def _ros1_records(
    blob: Any, pos: int, partial: bool = False
) -> Iterator[tuple[dict[str, bytes], bytes, int]]:
    """``(header, data, end)`` records of ``blob`` from ``pos``; stops at a cut record, which
    with ``partial`` is yielded with the data there is (``end`` = -1)."""
    while pos + 4 <= len(blob):
        (hlen,) = struct.unpack_from("<I", blob, pos)
        if pos + 8 + hlen > len(blob):
            return
        header = _fields(bytes(blob[pos + 4 : pos + 4 + hlen]))
        (dlen,) = struct.unpack_from("<I", blob, pos + 4 + hlen)
        start = pos + 8 + hlen
        if "op" not in header:
            return
        if start + dlen > len(blob):
            if partial:
                yield header, bytes(blob[start:]), -1
            return
        yield header, bytes(blob[start : start + dlen]), start + dlen
        pos = start + dlen


def _unchunk(header: dict[str, bytes], data: bytes) -> bytes:
    kind = header.get("compression", b"none").decode()
    if kind == "bz2":
        import bz2

        return bz2.decompress(data)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    return data


class Salvage:
    """The messages of a ``.bag`` / ``.mcap`` file read linearly (see the module docstring)."""

    def __init__(self, path: Path) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        with open(path, "rb") as f:
            magic = f.read(16)
        if magic.startswith(_ROS1_MAGIC):
            self.kind, store = "ros1", Stores.ROS1_NOETIC
        elif magic.startswith(_MCAP_MAGIC):
            self.kind, store = "mcap", Stores.ROS2_HUMBLE
        else:
            raise RecordingError(
                f"{path} is neither a ROS 1 bag nor an MCAP file (it starts with {magic[:8]!r})"
            )
        self.typestore = get_typestore(store)
        counts: dict[tuple[str, str], int] = {}
        for topic, msgtype, _, _ in self._scan([], None):
            counts[(topic, msgtype)] = counts.get((topic, msgtype), 0) + 1
        self.topics = [TopicInfo(t, m, n) for (t, m), n in sorted(counts.items())]

    def _deserialize(self, raw: bytes, msgtype: str) -> Any:
        if self.kind == "ros1":
            return self.typestore.deserialize_ros1(raw, msgtype)
        return self.typestore.deserialize_cdr(raw, msgtype)

    def messages(self, topics: Sequence[str], notes: list[str]) -> Iterator[RawMessage]:
        """The messages of ``topics`` up to the last whole one (a note when cut short)."""
        for topic, msgtype, log_ns, raw in self._scan(topics, notes):
            yield RawMessage(topic, msgtype, log_ns, raw, self._deserialize)

    def _scan(
        self, topics: Sequence[str], notes: list[str] | None
    ) -> Iterator[tuple[str, str, int, bytes]]:
        """``(topic, msgtype, log_ns, raw)``; ``topics`` empty: every message."""
        scan = self._ros1 if self.kind == "ros1" else self._mcap
        done = 0
        for item in scan():
            if item is None:  # the cut: stop here
                if notes is not None:
                    notes.append(f"{self.path.name} ends inside a record: read {done} messages")
                return
            if not topics or item[0] in topics:
                done += 1
                yield item

    def _ros1(self) -> Iterator[tuple[str, str, int, bytes] | None]:
        import mmap

        with open(self.path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as blob:
            yield from self._ros1_walk(blob)

    def _ros1_walk(self, blob: Any) -> Iterator[tuple[str, str, int, bytes] | None]:
        """The records of a mapped ROS 1 bag; ``None`` where it is cut."""
        conns: dict[int, tuple[str, str]] = {}
        end = len(_ROS1_MAGIC)
        for header, data, stop in _ros1_records(blob, end, partial=True):
            op = header["op"][0]
            if stop < 0 and op != 0x05:
                break
            if op == 0x05:  # chunk: a cut one keeps its whole records when uncompressed
                try:
                    inner = _unchunk(header, data)
                except Exception:  # a cut compressed chunk: its messages are lost
                    yield None
                    return
                for h, d, _ in _ros1_records(inner, 0):
                    yield from self._ros1_record(h, d, conns)
            else:
                yield from self._ros1_record(header, data, conns)
            if stop < 0:
                break
            end = stop
        if end < len(blob) - 8 or not conns:
            yield None

    @staticmethod
    def _ros1_record(
        header: dict[str, bytes], data: bytes, conns: dict[int, tuple[str, str]]
    ) -> Iterator[tuple[str, str, int, bytes]]:
        op = header["op"][0]
        if op == 0x07:  # connection
            cid = struct.unpack("<I", header["conn"])[0]
            conns[cid] = (header["topic"].decode(), _ros1_type(_fields(data)["type"].decode()))
        elif op == 0x02:  # message data
            cid = struct.unpack("<I", header["conn"])[0]
            sec, nsec = struct.unpack("<II", header["time"])
            if cid in conns:
                yield conns[cid][0], conns[cid][1], sec * 1_000_000_000 + nsec, data

    def _mcap(self) -> Iterator[tuple[str, str, int, bytes] | None]:
        import mmap

        with open(self.path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as blob:
            yield from self._mcap_walk(blob)

    def _mcap_walk(self, blob: Any) -> Iterator[tuple[str, str, int, bytes] | None]:
        """The messages of a mapped MCAP file; ``None`` where it is cut."""
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        for op, body, whole in _mcap_records(blob, 8):
            if op == 0x06:  # chunk
                try:
                    records = _mcap_chunk(body, whole)
                except Exception:  # a cut compressed chunk: its messages are lost
                    yield None
                    return
                for op2, body2, whole2 in _mcap_records(records, 0):
                    if whole2:
                        yield from _mcap_record(op2, body2, schemas, channels)
            else:
                yield from _mcap_record(op, body, schemas, channels)
            if op in (0x0F, 0x02):  # data end, footer: the messages are done
                return
            if not whole:
                break
        yield None


def _mcap_str(b: bytes, i: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", b, i)
    return bytes(b[i + 4 : i + 4 + n]).decode(), i + 4 + n


def _mcap_records(blob: Any, pos: int) -> Iterator[tuple[int, bytes, bool]]:
    """``(opcode, body, whole)`` from ``pos``; a cut last record comes with ``whole`` False."""
    while pos + 9 <= len(blob):
        op = blob[pos]
        (n,) = struct.unpack_from("<Q", blob, pos + 1)
        body = bytes(blob[pos + 9 : pos + 9 + n])
        yield op, body, pos + 9 + n <= len(blob)
        pos += 9 + n


def _mcap_chunk(body: bytes, whole: bool) -> bytes:
    """The records of a chunk; of a cut one, the part there is when it is uncompressed."""
    compression, i = _mcap_str(body, 28)
    (n,) = struct.unpack_from("<Q", body, i)
    data = body[i + 8 : i + 8 + n]
    if compression == "":
        return data
    if not whole:
        raise ValueError("cut compressed chunk")
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=2**32)
    import lz4.frame

    return lz4.frame.decompress(data)


def _mcap_record(op: int, body: bytes, schemas: dict[int, str],
                 channels: dict[int, tuple[str, str]]) -> Iterator[tuple[str, str, int, bytes]]:  # fmt: skip
    if op == 0x03 and len(body) >= 2:  # schema
        (sid,) = struct.unpack_from("<H", body, 0)
        schemas[sid] = _mcap_str(body, 2)[0]
    elif op == 0x04:  # channel
        cid, sid = struct.unpack_from("<HH", body, 0)
        channels[cid] = (_mcap_str(body, 4)[0], schemas.get(sid, ""))
    elif op == 0x05:  # message
        (cid,) = struct.unpack_from("<H", body, 0)
        (log,) = struct.unpack_from("<Q", body, 6)
        if cid in channels:
            yield channels[cid][0], channels[cid][1], int(log), body[22:]
