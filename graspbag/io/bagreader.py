"""The ROS bag containers' reader: ROS 1 ``.bag`` files and ROS 2 bag directories with sqlite3 storage,
read by ``rosbags`` (a ROS 2 bag's mcap storage goes through :mod:`graspbag.io.mcapreader`).

Bags without embedded message definitions are read with the ROS 2 Humble default type store, and their
channels carry the definition that type store holds; ``ros1msg`` schemas carry ROS 1 type names
(``sensor_msgs/Image``). Damage is read past where the container allows: a ROS 1 chunk that does not
decompress is a loss and reading goes on with the next chunk (from the bag's index); a sqlite3 bag's
damaged pages are skipped message by message through the timestamp index.
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from graspbag.errors import RecordingError
from graspbag.io.mcaprecords import check
from graspbag.io.mcapscan import MAX_CHUNK_BYTES, AttachmentRef, Loss
from graspbag.io.msgdefs import definition_from, ros1_name
from graspbag.io.records import CancelToken, Channel, Container, RawMessage, TopicStats, short


class BagReader:
    """A bag opened by rosbags' ``AnyReader`` (its errors on opening are the caller's to translate)."""

    def __init__(self, path: Path, container: Container, cancel: CancelToken | None = None) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path, self.container, self.cancel = path, container, cancel
        if container is Container.ROS2 and path.suffix == ".bag":
            # AnyReader picks ROS 1 for any path ending in .bag; the content says ROS 2 here.
            path = _NoSuffixPath(path)
        self._reader: Any = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        self._reader.open()
        self.storage = ""
        if container is Container.ROS2:
            self.storage = "mcap storage" if list(self.path.glob("*.mcap")) else "sqlite3 storage"
        self.losses: list[Loss] = []
        self.stopped: str | None = None
        self._channels: dict[int, Channel] = {}

    def topics(self) -> list[TopicStats]:
        out: dict[tuple[str, str], TopicStats] = {}
        for conn in self._reader.connections:
            ch = self._channel(conn)
            stats = out.setdefault((ch.topic, ch.msgtype), TopicStats(ch))
            stats.count += conn.msgcount
        start, end = self._reader.start_time, self._reader.end_time
        for s in out.values():
            if s.count:
                s.first_ns, s.last_ns = start, end  # rosbags gives the bag's range, not per topic
        return sorted(out.values(), key=lambda s: s.channel.topic)

    def messages(
        self, topics: Sequence[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[RawMessage]:
        """Messages of the bag; an error from rosbags is a recorded stop (or, for a ROS 1 chunk, a
        recorded loss and reading goes on), never a silent end of the file."""
        self.losses, self.stopped = [], None
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        last_ns: int | None = None
        at_last = 0  #: messages yielded at ``last_ns`` (several can share a time)
        try:
            if self.container is Container.ROS1 and self._ros1_internals():
                source = self._ros1_messages(conns, start_ns, end_ns)
            else:
                source = (
                    (c, int(t), bytes(raw))
                    for c, t, raw in self._reader.messages(connections=conns, start=start_ns, stop=end_ns)
                )
            for conn, t, raw in source:
                check(self.cancel, self.path)
                at_last = at_last + 1 if t == last_ns else 1
                last_ns = t
                yield RawMessage(self._channel(conn), t, raw)
        except Exception as err:  # rosbags raises assorted types on damaged chunks or database pages
            after = (
                f" after the message at log time {last_ns} ns"
                if last_ns is not None
                else " before the first message"
            )
            reason = f"{type(err).__name__}: {short(str(err))}"
            db = self._sqlite_connection()
            if db is None:
                self.stopped = f"stopped reading{after}: {reason}"
                return
            first = start_ns if last_ns is None else last_ns
            yield from self._sqlite_resume(
                db, conns, first, end_ns, at_last if last_ns is not None else 0, reason
            )

    def deserialise(self, message: RawMessage) -> Any:
        return self._reader.deserialize(message.data, message.channel.msgtype)

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
        self._reader = None

    def metadata(self) -> dict[str, dict[str, str]]:
        return {}  # a bag's metadata.yaml is not MCAP metadata: graspbag writes none into bags

    def attachments(self) -> list[AttachmentRef]:
        return []

    def attachment_data(self, ref: AttachmentRef) -> bytes:
        raise RecordingError(f"{self.path}: a {self.container.value} has no attachments")

    def _channel(self, conn: Any) -> Channel:
        """The channel of a rosbags connection, with the full definition of its type (from the bag,
        else from the type store the bag was read with), made once per connection."""
        cached = self._channels.get(conn.id)
        if cached is not None and cached.topic == conn.topic:
            return cached
        ros1 = self.container is Container.ROS1
        encoding = "ros1" if ros1 else getattr(conn.ext, "serialization_format", "cdr")
        schema_encoding = "ros1msg" if encoding == "ros1" else "ros2msg"
        msgdef = getattr(conn, "msgdef", None)
        data = getattr(msgdef, "data", "") if msgdef is not None else ""
        raw = data.encode() if isinstance(data, str) else bytes(data or b"")
        if not raw.strip():
            raw = definition_from(getattr(self._reader, "typestore", None), conn.msgtype, schema_encoding)
        ch = Channel(
            conn.topic,
            conn.msgtype,
            encoding,
            schema_encoding,
            raw,
            conn.id,
            schema_name=ros1_name(conn.msgtype) if schema_encoding == "ros1msg" else "",
        )
        self._channels[conn.id] = ch
        return ch

    def _ros1_internals(self) -> bool:
        readers: list[Any] = list(getattr(self._reader, "readers", None) or [])
        return len(readers) == 1 and all(hasattr(readers[0], a) for a in ("indexes", "chunks", "bio"))

    def _ros1_messages(
        self, conns: list[Any], start_ns: int | None, end_ns: int | None
    ) -> Iterator[tuple[Any, int, bytes]]:
        """ROS 1 messages chunk by chunk from the bag's index, like rosbags' own reader, except that a
        chunk that does not decompress (or a record that does not parse) is recorded as a loss, counted
        from the index, and reading goes on with the next chunk."""
        import heapq

        bag = self._reader.readers[0]
        by_id = {c.id: c for c in conns}
        chunks = _ChunkCursor(bag)
        bad: dict[int, Loss] = {}
        for entry in heapq.merge(*(bag.indexes[c.id] for c in conns)):
            if start_ns is not None and entry.time < start_ns:
                continue
            if end_ns is not None and entry.time >= end_ns:
                return
            loss = bad.get(entry.chunk_pos)
            if loss is None:
                try:
                    conn_id, data = chunks.record(entry.chunk_pos, entry.offset)
                    conn = by_id[conn_id]
                except Exception as err:  # a damaged chunk: bz2/lz4 errors, short reads, bad headers
                    chunk = bag.chunks[entry.chunk_pos]
                    loss = bad[entry.chunk_pos] = Loss(
                        chunk.datapos,
                        chunk.datapos + chunk.datasize,
                        f"damaged chunk: {type(err).__name__}: {short(str(err))}",
                        entry.time,
                        entry.time,
                        0,
                    )
                    self.losses.append(loss)
                    chunks.forget()
                else:
                    yield conn, int(entry.time), data
                    continue
            loss.messages = (loss.messages or 0) + 1
            loss.start_ns = min(loss.start_ns or entry.time, entry.time)
            loss.end_ns = max(loss.end_ns or entry.time, entry.time)

    def _sqlite_connection(self) -> Any:
        """The database of a single-file sqlite3 ROS 2 bag (rosbags internals), or None."""
        if self.container is not Container.ROS2:
            return None
        readers = list(getattr(self._reader, "readers", None) or [])
        storage = getattr(readers[0], "storage", None) if len(readers) == 1 else None
        storages = list(getattr(storage, "storages", None) or [])
        return getattr(storages[0], "dbconn", None) if len(storages) == 1 else None

    def _sqlite_resume(
        self, db: Any, conns: list[Any], from_ns: int | None, end_ns: int | None, skip: int, reason: str
    ) -> Iterator[RawMessage]:
        """Go on past damaged database pages one message at a time: the timestamp index (which holds
        the row ids) says which messages exist; a row that cannot be read is a loss, the others are read."""
        by_id = {c.id: c for c in conns}
        lost: Loss | None = None
        try:
            rows = list(
                db.execute(
                    "SELECT id, timestamp FROM messages INDEXED BY timestamp_idx WHERE timestamp >= ? "
                    "ORDER BY timestamp",
                    (from_ns or 0,),
                )
            )
        except Exception as err:  # the index is damaged too: nothing more can be found
            self.stopped = (
                f"stopped reading after log time {from_ns} ns: {reason}; the timestamp index is unreadable "
                f"too ({type(err).__name__})"
            )
            return
        for row_id, t in rows:
            check(self.cancel, self.path)
            if end_ns is not None and t >= end_ns:
                break
            if t == from_ns and skip > 0:
                skip -= 1
                continue
            try:
                found = list(db.execute("SELECT topic_id, data FROM messages WHERE id = ?", (row_id,)))
            except Exception:  # this row's page is damaged
                if lost is None:
                    lost = Loss(0, 0, f"damaged database pages: {reason}", t, t, 0)
                    self.losses.append(lost)
                lost.messages = (lost.messages or 0) + 1
                lost.end_ns = t
                continue
            if found and found[0][0] in by_id:
                yield RawMessage(self._channel(by_id[found[0][0]]), int(t), bytes(found[0][1]))


class _ChunkCursor:
    """The decompressed ROS 1 chunk last read (index entries of one chunk come together)."""

    def __init__(self, bag: Any) -> None:
        self.bag, self.pos = bag, -1
        self.buf: io.BytesIO | None = None

    def forget(self) -> None:
        self.pos, self.buf = -1, None

    def record(self, chunk_pos: int, offset: int) -> tuple[int, bytes]:
        """(connection id, message bytes) of the message data record at ``offset`` in the chunk."""
        from rosbags.rosbag1.reader import Header, RecordType, read_bytes, read_uint32

        from graspbag.io.ros1walk import inflate_chunk

        if self.pos != chunk_pos or self.buf is None:
            # The chunk's own header, read again for its declared size: inflated within it and the
            # limit (rosbags' decompressors have no bound).
            bio = self.bag.bio
            bio.seek(chunk_pos)
            header = Header.read(bio, RecordType.CHUNK)
            compression, size = header.get_string("compression"), header.get_uint32("size")
            datasize = read_uint32(bio)
            self.buf = io.BytesIO(
                inflate_chunk(compression, size, read_bytes(bio, datasize), MAX_CHUNK_BYTES)
            )
            self.pos = chunk_pos
        buf = self.buf
        assert buf is not None
        buf.seek(offset)
        while True:
            header = Header.read(buf)
            op = header.get_uint8("op")
            if op != RecordType.CONNECTION:
                break
            buf.seek(read_uint32(buf), io.SEEK_CUR)
        if op != RecordType.MSGDATA:
            raise RecordingError("the index points at a record that is not message data")
        return header.get_uint32("conn"), bytes(read_bytes(buf, read_uint32(buf)))


class _NoSuffixPath(type(Path())):  # type: ignore[misc]
    """A path that reports no suffix, so rosbags' suffix-based format guess cannot misfire."""

    @property
    def suffix(self) -> str:
        return ""
