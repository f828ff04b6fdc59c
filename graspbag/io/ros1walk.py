"""Reading a ROS 1 bag by walking its records, as ``rosbag reindex`` does, for a bag whose index is
missing or damaged (a recorder killed mid-write, a copy cut short, a chunk whose records are broken).

A bag (format 2.0) is the line ``#ROSBAG V2.0`` then records, each ``header length, header fields
(length, name=value), data length, data``; the ``op`` field says the kind. Messages and connection
records sit inside chunk records (compressed: none, bz2 or lz4); after the chunks come the connection
records again and the index. The walk reads every chunk in file order and keeps every message whose
record is intact: a chunk that does not decompress or whose records do not parse is one
:class:`~graspbag.io.mcapscan.Loss` and the walk goes on with the next chunk; a file that ends inside a
record is where the walk stops (:attr:`Ros1Walk.stopped`).
"""

from __future__ import annotations

import bz2
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

from graspbag.errors import RecordingError
from graspbag.io.mcapreader import decoder_for
from graspbag.io.mcaprecords import check
from graspbag.io.mcapscan import MAX_CHUNK_BYTES, AttachmentRef, Loss
from graspbag.io.msgdefs import default_definition, ros2_name
from graspbag.io.records import CancelToken, Channel, RawMessage, TopicStats

MAGIC = b"#ROSBAG V2.0\n"
_U32 = struct.Struct("<I")


class Op(IntEnum):
    MESSAGE = 0x02
    BAG_HEADER = 0x03
    INDEX = 0x04
    CHUNK = 0x05
    CHUNK_INFO = 0x06
    CONNECTION = 0x07


class _Truncated(Exception):
    pass


class _Broken(Exception):
    pass


@dataclass(frozen=True, slots=True)
class Connection:
    id: int
    topic: str
    msgtype: str  #: the ROS 1 name, ``sensor_msgs/Image``
    definition: str  #: the full message definition the recorder stored


@dataclass(frozen=True, slots=True)
class _Record:
    op: int
    fields: dict[str, bytes]
    data: memoryview
    end: int


def _fields(raw: memoryview) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    pos = 0
    while pos < len(raw):
        if pos + 4 > len(raw):
            raise _Broken("a header field length runs past the header")
        (n,) = _U32.unpack_from(raw, pos)
        pos += 4
        if n > len(raw) - pos:
            raise _Broken(f"a header field of {n} bytes runs past the header")
        name, eq, value = bytes(raw[pos : pos + n]).partition(b"=")
        if not eq:
            raise _Broken("a header field without '='")
        out[name.decode("ascii", "replace")] = value
        pos += n
    return out


def _record(buf: memoryview, pos: int) -> _Record:
    """The record at ``pos``; :class:`_Truncated` when the buffer ends inside it, :class:`_Broken`
    when its header does not parse."""
    if pos + 4 > len(buf):
        raise _Truncated(f"the file ends inside the record header length at byte {pos}")
    (hlen,) = _U32.unpack_from(buf, pos)
    if pos + 8 + hlen > len(buf):
        raise _Truncated(f"the record at byte {pos} declares a {hlen}-byte header past the end")
    fields = _fields(buf[pos + 4 : pos + 4 + hlen])
    op = fields.get("op", b"")
    if len(op) != 1:
        raise _Broken(f"the record at byte {pos} has no op field")
    (dlen,) = _U32.unpack_from(buf, pos + 4 + hlen)
    start = pos + 8 + hlen
    if start + dlen > len(buf):
        raise _Truncated(f"the record at byte {pos} declares {dlen} data bytes past the end")
    return _Record(op[0], fields, buf[start : start + dlen], start + dlen)


def _u32(fields: dict[str, bytes], name: str) -> int:
    value = fields.get(name, b"")
    if len(value) != 4:
        raise _Broken(f"field {name!r} is not 4 bytes")
    return int(_U32.unpack(value)[0])


def _time_ns(fields: dict[str, bytes]) -> int:
    value = fields.get("time", b"")
    if len(value) != 8:
        raise _Broken("a message without an 8-byte time")
    sec, nsec = struct.unpack("<II", value)
    return int(sec) * 1_000_000_000 + int(nsec)


def _inflate(fields: dict[str, bytes], data: memoryview, limit: int) -> bytes:
    compression = fields.get("compression", b"none").decode("ascii", "replace")
    return inflate_chunk(compression, _u32(fields, "size"), data, limit)


def inflate_chunk(compression: str, size: int, data: bytes | memoryview, limit: int) -> bytes:
    """A ROS 1 chunk's records, inflated to the ``size`` it declares and never past ``limit``
    (the one inflation of ROS 1 chunks: the walk's and :class:`~graspbag.io.bagreader.BagReader`'s)."""
    if size > limit:
        raise _Broken(f"a chunk declares {size} bytes, over the {limit}-byte limit")
    if compression == "none":
        out = bytes(data)
    elif compression == "bz2":
        out = bz2.BZ2Decompressor().decompress(bytes(data), max_length=size + 1)
    elif compression == "lz4":
        import lz4.frame

        out = lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=size + 1)
    else:
        raise _Broken(f"unknown chunk compression {compression[:40]!r} (supported: none, bz2, lz4)")
    if len(out) != size:
        raise _Broken(f"the chunk inflates to {len(out)} bytes, not the {size} it declares")
    return out


@dataclass(slots=True)
class Ros1Walk:
    """One walk over a bag's records (:meth:`messages`); connections, losses and where it stopped are
    known after it (a first walk is made on construction, for the connections and counts)."""

    path: Path
    max_chunk_bytes: int = MAX_CHUNK_BYTES
    connections: dict[int, Connection] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    time_range: tuple[int, int] | None = None
    losses: list[Loss] = field(default_factory=list)
    stopped: str | None = None
    cancel: CancelToken | None = None

    def __post_init__(self) -> None:
        first = last = None
        for conn, t, _ in self.messages():
            self.counts[conn] = self.counts.get(conn, 0) + 1
            first = t if first is None else min(first, t)
            last = t if last is None else max(last, t)
        if first is not None and last is not None:
            self.time_range = (first, last)

    def _connection(self, fields: dict[str, bytes], data: memoryview) -> None:
        conn = _u32(fields, "conn")
        info = _fields(data)
        topic = (info.get("topic") or fields.get("topic") or b"").decode("utf-8", "replace")
        self.connections.setdefault(
            conn,
            Connection(
                conn,
                topic,
                info.get("type", b"").decode("utf-8", "replace"),
                info.get("message_definition", b"").decode("utf-8", "replace"),
            ),
        )

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        """(connection id, log time ns, serialised message) in file order; messages of a connection
        defined only later in the file come at the end."""
        self.losses, self.stopped = [], None
        with self.path.open("rb") as f:
            buf = memoryview(f.read())
        if bytes(buf[: len(MAGIC)]) != MAGIC:
            self.stopped = "not a ROS 1 bag (no #ROSBAG V2.0 line)"
            return
        self._index_connections(buf)
        waiting: list[tuple[int, int, bytes]] = []
        pos = len(MAGIC)
        while pos < len(buf):
            check(self.cancel, self.path)
            try:
                record = _record(buf, pos)
            except _Truncated as err:
                self.stopped = f"truncated: {err}"
                break
            except _Broken as err:
                found = _resync(buf, pos + 1)
                self.losses.append(Loss(pos, found or len(buf), f"damaged record: {err}"))
                if found is None:
                    break
                pos = found
                continue
            if record.op == Op.CHUNK:
                for item in self._chunk(record, pos):
                    if item[0] in self.connections:
                        yield item
                    else:
                        waiting.append(item)
            elif record.op == Op.CONNECTION:
                try:
                    self._connection(record.fields, record.data)
                except _Broken as err:
                    self.losses.append(Loss(pos, record.end, f"damaged connection record: {err}"))
            pos = record.end
        lost = [m for m in waiting if m[0] not in self.connections]
        yield from (m for m in waiting if m[0] in self.connections)
        if lost:
            self.losses.append(
                Loss(
                    0, 0, "messages of a connection the bag never defines", lost[0][1], lost[-1][1], len(lost)
                )
            )

    def _index_connections(self, buf: memoryview) -> None:
        """The connection records after the chunks, when the bag header points at them (so that a
        damaged chunk does not take its connection records with it)."""
        try:
            header = _record(buf, len(MAGIC))
            if header.op != Op.BAG_HEADER:
                return
            index = struct.unpack("<Q", header.fields.get("index_pos", b""))[0]
        except (_Truncated, _Broken, struct.error):
            return
        pos = int(index)
        while len(MAGIC) < pos < len(buf):
            try:
                record = _record(buf, pos)
                if record.op == Op.CONNECTION:
                    self._connection(record.fields, record.data)
            except (_Truncated, _Broken):
                return
            pos = record.end

    def _chunk(self, chunk: _Record, at: int) -> Iterator[tuple[int, int, bytes]]:
        try:
            inner = memoryview(_inflate(chunk.fields, chunk.data, self.max_chunk_bytes))
        except Exception as err:  # bz2 / lz4 errors and our own checks: the chunk is lost
            self.losses.append(Loss(at, chunk.end, f"damaged chunk: {type(err).__name__}: {err}"))
            return
        pos, kept, first, last = 0, 0, None, None
        try:
            while pos < len(inner):
                if not kept % 1024:
                    check(self.cancel, self.path)
                record = _record(inner, pos)
                if record.op == Op.CONNECTION:
                    self._connection(record.fields, record.data)
                elif record.op == Op.MESSAGE:
                    t = _time_ns(record.fields)
                    first = t if first is None else first
                    last = t
                    kept += 1
                    yield _u32(record.fields, "conn"), t, bytes(record.data)
                pos = record.end
        except (_Truncated, _Broken) as err:
            what = f"after {kept} messages" if kept else "before its first message"
            self.losses.append(Loss(at, chunk.end, f"damaged chunk ({what}): {err}", first, last))


def _resync(buf: memoryview, start: int) -> int | None:
    """The next offset after ``start`` where an intact chunk record begins (a record whose header
    parses, with op=CHUNK, and whose data fits), or None."""
    marker = b"op=" + bytes([Op.CHUNK])
    raw = bytes(buf)
    at = raw.find(marker, start)
    while at != -1:
        for begin in range(max(start, at - 256), at - 4 + 1):
            try:
                record = _record(buf, begin)
            except (_Truncated, _Broken, struct.error):
                continue
            if record.op == Op.CHUNK:
                return begin
        at = raw.find(marker, at + 1)
    return None


class WalkReader:
    """The reader of a ROS 1 bag rosbags refused (a damaged or missing index, a broken chunk): its
    records walked; every pass notes first why the bag was walked (``index_problem``)."""

    storage = "no usable index: read by walking its records"

    def __init__(self, walk: Ros1Walk, index_problem: str) -> None:
        self.walk, self.index_problem = walk, index_problem
        self.losses: list[Loss] = []
        self.stopped: str | None = None
        self._decoders: dict[Channel, Any] = {}

    def topics(self) -> list[TopicStats]:
        walk = self.walk
        out: dict[tuple[str, str], TopicStats] = {}
        for conn in walk.connections.values():
            ch = _channel(conn)
            stats = out.setdefault((ch.topic, ch.msgtype), TopicStats(ch))
            stats.count += walk.counts.get(conn.id, 0)
            if stats.count and walk.time_range is not None:
                stats.first_ns, stats.last_ns = walk.time_range
        return sorted(out.values(), key=lambda s: s.channel.topic)

    def messages(
        self, topics: Sequence[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[RawMessage]:
        walk = self.walk
        channels: dict[int, Channel] = {}
        try:
            for conn_id, t, data in walk.messages():
                conn = walk.connections[conn_id]
                if (topics is not None and conn.topic not in topics) or (
                    start_ns is not None and t < start_ns
                ):
                    continue
                if end_ns is not None and t >= end_ns:
                    continue
                ch = channels.get(conn_id)
                if ch is None:
                    ch = channels[conn_id] = _channel(conn)
                yield RawMessage(ch, t, data)
        finally:
            self.losses, self.stopped = [Loss(0, 0, self.index_problem), *walk.losses], walk.stopped

    def deserialise(self, message: RawMessage) -> Any:
        ch = message.channel
        decoder = self._decoders.get(ch)
        if decoder is None:
            decoder = self._decoders[ch] = decoder_for(self.walk.path, ch)
        return decoder(message.data)

    def close(self) -> None:
        pass

    def metadata(self) -> dict[str, dict[str, str]]:
        return {}

    def attachments(self) -> list[AttachmentRef]:
        return []

    def attachment_data(self, ref: AttachmentRef) -> bytes:
        raise RecordingError(f"{self.walk.path}: a ROS 1 bag has no attachments")


def _channel(conn: Connection) -> Channel:
    return Channel(
        conn.topic,
        ros2_name(conn.msgtype),
        "ros1",
        "ros1msg",
        conn.definition.encode() or default_definition(conn.msgtype, "ros1msg"),
        conn.id,
        schema_name=conn.msgtype,
    )
