"""Recording containers: MCAP files, ROS 1 ``.bag`` files and ROS 2 bag directories.

This layer yields raw messages (channel, log time, bytes) and knows how to deserialise each channel;
turning messages into images is :mod:`graspbag.io.images`' job. The format is detected from the content,
not the name (a ROS 2 bag directory called ``run.bag`` is common):

- a directory with ``metadata.yaml``: ROS 2 bag (sqlite3 or mcap storage), read by ``rosbags``;
- a file starting with ``#ROSBAG V2.0``: ROS 1 bag, read by ``rosbags``;
- a file starting with the MCAP magic: MCAP, read by ``mcap`` with decoders for ``cdr``/``ros2msg``,
  ``ros1``, ``protobuf`` and ``json`` (Foxglove-schema MCAPs, which rosbags refuses).

Bags without embedded message definitions are read with the ROS 2 Humble default type store, and their
channels carry the definition that type store holds (never an empty schema: the viewer refuses one);
``ros1msg`` schemas carry ROS 1 type names (``sensor_msgs/Image``). MCAP
files are streamed record by record, so a truncated or unindexed file is read as far as it is intact
and :attr:`Recording.stopped` says where and why reading stopped.
"""

from __future__ import annotations

import base64
import functools
import json
import stat
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from graspbag.errors import DamagedInput, GraspbagError, RecordingError, UndecodableMessage
from graspbag.io.mcapscan import MAX_CHUNK_BYTES, Loss, McapScan

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0"


class Container(StrEnum):
    MCAP = "mcap"
    ROS1 = "ros1-bag"
    ROS2 = "ros2-bag"


@dataclass(frozen=True, slots=True)
class Channel:
    """A topic with its type and encodings; ``schema_data`` is the schema as stored (may be empty)."""

    topic: str
    msgtype: str  #: schema name, e.g. ``sensor_msgs/msg/Image`` or ``foxglove.RawImage``
    encoding: str  #: message encoding: cdr, ros1, protobuf, json
    schema_encoding: str = ""
    schema_data: bytes = b""
    key: int = 0  #: container-specific id
    schema_name: str = ""  #: the schema's name as written, when not ``msgtype`` (ROS 1 names for ros1msg)

    @property
    def written_schema_name(self) -> str:
        return self.schema_name or self.msgtype


@dataclass(frozen=True, slots=True)
class RawMessage:
    channel: Channel
    log_time_ns: int
    data: bytes


@dataclass(slots=True)
class TopicStats:
    channel: Channel
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


@dataclass(slots=True)
class Recording:
    """An opened recording: its channels, a message iterator and a deserialiser per channel."""

    path: Path
    container: Container
    storage: str = ""
    _reader: Any = None
    _decoders: dict[Channel, Callable[[bytes], Any]] = field(default_factory=dict)
    _stats: list[TopicStats] | None = None
    _bag_channels: dict[int, Channel] = field(default_factory=dict)
    #: the MCAP files read through graspbag's damage-tolerant scanner: the file itself, or a ROS 2 bag's
    #: mcap storage files in order (empty: the bag is read by rosbags)
    mcap_files: tuple[Path, ...] = ()
    #: a ROS 1 bag rosbags could not open, read by walking its records instead (None: rosbags reads it)
    walk: Any = None
    index_problem: str = ""  #: why the bag was walked
    stopped: str | None = None  #: why reading stopped before the end, None when it read everything
    losses: list[Loss] = field(default_factory=list)  #: stretches skipped as damaged, reading went on
    max_chunk_bytes: int = MAX_CHUNK_BYTES

    @property
    def damaged(self) -> bool:
        """Whether the last scan lost anything (skipped damage or stopped early)."""
        return self.stopped is not None or bool(self.losses)

    def damage_report(self) -> list[str]:
        """One line per loss, and where reading stopped: for stderr, the summary and the metadata."""
        return [loss.describe() for loss in self.losses] + ([self.stopped] if self.stopped else [])

    def describe(self) -> str:
        return f"{self.path} ({self.container.value}{', ' + self.storage if self.storage else ''})"

    # -- channels and statistics --------------------------------------------------------------------

    def topics(self) -> list[TopicStats]:
        """Every topic with its message count and time range (scans the file once when there is no
        summary; later calls reuse the result)."""
        if self._stats is None:
            if self.mcap_files:
                self._stats = _mcap_topics(self)
            else:
                self._stats = _walk_topics(self) if self.walk is not None else self._bag_topics()
        return self._stats

    def _bag_topics(self) -> list[TopicStats]:
        out: dict[tuple[str, str], TopicStats] = {}
        for conn in self._reader.connections:
            ch = _bag_channel(self, conn)
            stats = out.setdefault((ch.topic, ch.msgtype), TopicStats(ch))
            stats.count += conn.msgcount
        start, end = self._reader.start_time, self._reader.end_time
        for s in out.values():
            if s.count:
                s.first_ns, s.last_ns = start, end  # rosbags gives the bag's range, not per topic
        return sorted(out.values(), key=lambda s: s.channel.topic)

    # -- messages -----------------------------------------------------------------------------------

    def messages(
        self, topics: Sequence[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[RawMessage]:
        """Raw messages of ``topics`` (all when None) in file order, within ``[start_ns, end_ns)``."""
        if self.mcap_files:
            yield from _mcap_messages(self, topics, start_ns, end_ns)
            return
        if self.walk is not None:
            yield from _walk_messages(self, topics, start_ns, end_ns)
            return
        yield from _bag_messages(self, topics, start_ns, end_ns)

    def deserialise(self, message: RawMessage) -> Any:
        """The decoded message object (attribute access; JSON becomes a namespace too); bytes its
        decoder cannot read are :class:`UndecodableMessage`, naming the topic and time."""
        ch = message.channel
        try:
            if not self.mcap_files and self.walk is None:
                return self._reader.deserialize(message.data, ch.msgtype)
            decoder = self._decoders.get(ch)
            if decoder is None:
                decoder = _mcap_decoder(self, ch)
                self._decoders[ch] = decoder
            return decoder(message.data)
        except GraspbagError:
            raise
        except Exception as err:  # the decoder libraries raise many kinds on corrupt bytes
            raise UndecodableMessage(
                f"{self.path}: the {ch.encoding} message on {short(ch.topic, 120)} at log time "
                f"{message.log_time_ns} ns ({short(ch.msgtype, 80)}, {len(message.data)} bytes) does not "
                f"decode: {short(str(err) or type(err).__name__, 200)}"
            ) from err

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
        self._reader = None

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_recording(path: str | Path) -> Recording:
    """Open a recording, detecting its format from the content."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file or directory")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            for part in files_read(p):
                _require_regular(part)
            return _open_bag(p, Container.ROS2)
        raise RecordingError(
            f"{p}: a directory without metadata.yaml is not a ROS 2 bag; supported inputs: MCAP files, "
            "ROS 1 .bag files, ROS 2 bag directories (sqlite3 or mcap storage)"
        )
    _require_regular(p)
    with p.open("rb") as f:
        head = f.read(16)
    if not head:
        raise RecordingError(f"{p}: empty file (0 bytes); expected an MCAP file or a ROS 1 bag")
    if head.startswith(MCAP_MAGIC):
        return Recording(p, Container.MCAP, mcap_files=(p,))
    if head.startswith(ROS1_MAGIC):
        return _open_bag(p, Container.ROS1)
    if head.startswith(b"SQLite format 3") and (p.parent / "metadata.yaml").is_file():
        return _open_bag(p.parent, Container.ROS2)
    raise RecordingError(
        f"{p}: not a recording graspbag can read (starts with {head[:8]!r}); supported: MCAP (magic "
        "\\x89MCAP0), ROS 1 bags (#ROSBAG V2.0), ROS 2 bag directories with metadata.yaml"
    )


def _require_regular(p: Path) -> None:
    """Only regular files are read: a FIFO, socket or device would block or never end."""
    if not stat.S_ISREG(p.stat().st_mode):
        kind = (
            "a FIFO"
            if p.is_fifo()
            else "a socket"
            if p.is_socket()
            else "a device"
            if p.is_char_device() or p.is_block_device()
            else "not a regular file"
        )
        raise RecordingError(f"{p}: {kind}; graspbag reads recordings from regular files only")


def files_read(rec_path: Path) -> list[Path]:
    """The files a recording is read from (a ROS 2 bag directory is several)."""
    if rec_path.is_dir():
        return [rec_path / "metadata.yaml", *sorted(rec_path.glob("*.db3")), *sorted(rec_path.glob("*.mcap"))]
    return [rec_path]


class _NoSuffixPath(type(Path())):  # type: ignore[misc]
    """A path that reports no suffix, so rosbags' suffix-based format guess cannot misfire."""

    @property
    def suffix(self) -> str:
        return ""


def _ros2_mcap_files(path: Path) -> tuple[Path, ...]:
    """A ROS 2 bag's uncompressed mcap storage files, in the order metadata.yaml lists them."""
    files = sorted(path.glob("*.mcap"))
    if not files:
        return ()
    listed: list[Path] = []
    for line in (path / "metadata.yaml").read_text(encoding="utf-8", errors="replace").splitlines():
        name = line.strip().removeprefix("- ").removeprefix("path: ").strip().strip("'\"")
        if name.endswith(".mcap") and (path / name) in files and (path / name) not in listed:
            listed.append(path / name)
    return tuple(listed) or tuple(files)


def _open_bag(path: Path, container: Container) -> Recording:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if container is Container.ROS2:
        # mcap storage goes through graspbag's own scanner: a truncated or damaged file is read as far
        # as it is intact, as an MCAP file given directly is.
        files = _ros2_mcap_files(path)
        if files:
            return Recording(path, container, "mcap storage", mcap_files=files)

    if container is Container.ROS2 and path.suffix == ".bag":
        # AnyReader picks ROS 1 for any path ending in .bag; the content says ROS 2 here.
        path = _NoSuffixPath(path)
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as err:  # rosbags raises its own error types per container
        if container is Container.ROS1:
            walked = _walked_ros1(path, err)
            if walked is not None:
                return walked
        kind = DamagedInput if "malformed" in str(err) or "Corrupt" in type(err).__name__ else RecordingError
        raise kind(f"{path}: cannot open the {container.value}: {short(str(err))}") from err
    storage = ""
    if container is Container.ROS2:
        storage = "mcap storage" if list(path.glob("*.mcap")) else "sqlite3 storage"
    return Recording(path, container, storage, reader)


def _walked_ros1(path: Path, err: Exception) -> Recording | None:
    """A ROS 1 bag rosbags refused (a damaged or missing index, a broken chunk), read by walking its
    records; None when the walk finds no connection either."""
    from graspbag.io.ros1walk import Ros1Walk

    walk = Ros1Walk(path)
    if not walk.connections:
        return None
    rec = Recording(path, Container.ROS1, "no usable index: read by walking its records", walk=walk)
    rec.index_problem = f"the bag's index could not be used ({type(err).__name__}: {short(str(err))}); its records were walked"
    return rec


def _walk_channel(conn: Any) -> Channel:
    return Channel(
        conn.topic,
        ros2_name(conn.msgtype),
        "ros1",
        "ros1msg",
        conn.definition.encode() or _default_definition(conn.msgtype, "ros1msg"),
        conn.id,
        schema_name=conn.msgtype,
    )


def _walk_topics(rec: Recording) -> list[TopicStats]:
    walk = rec.walk
    out: dict[tuple[str, str], TopicStats] = {}
    for conn in walk.connections.values():
        ch = _walk_channel(conn)
        stats = out.setdefault((ch.topic, ch.msgtype), TopicStats(ch))
        stats.count += walk.counts.get(conn.id, 0)
        if stats.count and walk.time_range is not None:
            stats.first_ns, stats.last_ns = walk.time_range
    return sorted(out.values(), key=lambda s: s.channel.topic)


def _walk_messages(
    rec: Recording, topics: Sequence[str] | None, start_ns: int | None, end_ns: int | None
) -> Iterator[RawMessage]:
    walk = rec.walk
    channels: dict[int, Channel] = {}
    try:
        for conn_id, t, data in walk.messages():
            conn = walk.connections[conn_id]
            if (topics is not None and conn.topic not in topics) or (start_ns is not None and t < start_ns):
                continue
            if end_ns is not None and t >= end_ns:
                continue
            ch = channels.get(conn_id)
            if ch is None:
                ch = channels[conn_id] = _walk_channel(conn)
            yield RawMessage(ch, t, data)
    finally:
        note = Loss(0, 0, rec.index_problem)
        rec.losses, rec.stopped = [note, *walk.losses], walk.stopped


def _bag_channel(rec: Recording, conn: Any) -> Channel:
    """The channel of a rosbags connection, with the full definition of its type (from the bag, else
    from the type store the bag was read with), made once per connection."""
    cached = rec._bag_channels.get(conn.id)
    if cached is not None and cached.topic == conn.topic:
        return cached
    encoding = "ros1" if rec.container is Container.ROS1 else getattr(conn.ext, "serialization_format", "cdr")
    schema_encoding = "ros1msg" if encoding == "ros1" else "ros2msg"
    msgdef = getattr(conn, "msgdef", None)
    data = getattr(msgdef, "data", "") if msgdef is not None else ""
    raw = data.encode() if isinstance(data, str) else bytes(data or b"")
    if not raw.strip():
        raw = _definition_from(getattr(rec._reader, "typestore", None), conn.msgtype, schema_encoding)
    ch = Channel(
        conn.topic,
        conn.msgtype,
        encoding,
        schema_encoding,
        raw,
        conn.id,
        schema_name=ros1_name(conn.msgtype) if schema_encoding == "ros1msg" else "",
    )
    rec._bag_channels[conn.id] = ch
    return ch


def ros1_name(msgtype: str) -> str:
    """``sensor_msgs/msg/Image`` → ``sensor_msgs/Image`` (ROS 1 names have no interface kind)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[2]}" if len(parts) == 3 and parts[1] == "msg" else msgtype


def ros2_name(msgtype: str) -> str:
    """``sensor_msgs/Image`` → ``sensor_msgs/msg/Image`` (how rosbags' type stores name types)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def _definition_from(typestore: Any, msgtype: str, schema_encoding: str) -> bytes:
    """The full ``ros1msg`` / ``ros2msg`` text of ``msgtype`` with its dependencies (the form rosbag
    and rosbag2's MCAP storage write), from ``typestore`` or the default one; empty when unknown."""
    version = 1 if schema_encoding == "ros1msg" else 2
    if typestore is not None:
        try:
            text, _ = typestore.generate_msgdef(ros2_name(msgtype), ros_version=version)
            return str(text).encode()
        except Exception:
            pass
    return _default_definition(msgtype, schema_encoding)


@functools.cache
def _default_definition(msgtype: str, schema_encoding: str) -> bytes:
    from rosbags.typesys import Stores, get_typestore

    version = 1 if schema_encoding == "ros1msg" else 2
    store = get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)
    try:
        text, _ = store.generate_msgdef(ros2_name(msgtype), ros_version=version)
    except Exception:
        return b""
    return str(text).encode()


def _bag_messages(
    rec: Recording, topics: Sequence[str] | None, start_ns: int | None, end_ns: int | None
) -> Iterator[RawMessage]:
    """Messages of a ROS bag; an error from rosbags is a recorded stop (or, for a ROS 1 chunk, a
    recorded loss and reading goes on), never a silent end of the file."""
    rec.losses, rec.stopped = [], None
    conns = [c for c in rec._reader.connections if topics is None or c.topic in topics]
    if not conns:
        return
    last_ns: int | None = None
    at_last = 0  #: messages yielded at ``last_ns`` (several can share a time)
    try:
        if rec.container is Container.ROS1 and _ros1_internals(rec):
            source = _ros1_messages(rec, conns, start_ns, end_ns)
        else:
            source = (
                (c, int(t), bytes(raw))
                for c, t, raw in rec._reader.messages(connections=conns, start=start_ns, stop=end_ns)
            )
        for conn, t, raw in source:
            at_last = at_last + 1 if t == last_ns else 1
            last_ns = t
            yield RawMessage(_bag_channel(rec, conn), t, raw)
    except Exception as err:  # rosbags raises assorted types on damaged chunks or database pages
        after = (
            f" after the message at log time {last_ns} ns"
            if last_ns is not None
            else " before the first message"
        )
        reason = f"{type(err).__name__}: {short(str(err))}"
        db = _sqlite_connection(rec)
        if db is None:
            rec.stopped = f"stopped reading{after}: {reason}"
            return
        first = start_ns if last_ns is None else last_ns
        yield from _sqlite_resume(
            rec, db, conns, first, end_ns, at_last if last_ns is not None else 0, reason
        )


def _ros1_internals(rec: Recording) -> bool:
    readers: list[Any] = list(getattr(rec._reader, "readers", None) or [])
    return len(readers) == 1 and all(hasattr(readers[0], a) for a in ("indexes", "chunks", "bio"))


def _ros1_messages(
    rec: Recording, conns: list[Any], start_ns: int | None, end_ns: int | None
) -> Iterator[tuple[Any, int, bytes]]:
    """ROS 1 messages chunk by chunk from the bag's index, like rosbags' own reader, except that a
    chunk that does not decompress (or a record that does not parse) is recorded as a loss, counted
    from the index, and reading goes on with the next chunk."""
    import heapq
    import io

    from rosbags.rosbag1.reader import Header, RecordType, read_bytes, read_uint32

    bag = rec._reader.readers[0]
    by_id = {c.id: c for c in conns}
    current: tuple[int, io.BytesIO | None] = (-1, None)
    bad: dict[int, Loss] = {}
    for entry in heapq.merge(*(bag.indexes[c.id] for c in conns)):
        if start_ns is not None and entry.time < start_ns:
            continue
        if end_ns is not None and entry.time >= end_ns:
            return
        loss = bad.get(entry.chunk_pos)
        if loss is None:
            try:
                if current[0] != entry.chunk_pos:
                    chunk = bag.chunks[entry.chunk_pos]
                    bag.bio.seek(chunk.datapos)
                    current = (
                        entry.chunk_pos,
                        io.BytesIO(chunk.decompressor(read_bytes(bag.bio, chunk.datasize))),
                    )
                buf = current[1]
                assert buf is not None
                buf.seek(entry.offset)
                while True:
                    header = Header.read(buf)
                    op = header.get_uint8("op")
                    if op != RecordType.CONNECTION:
                        break
                    buf.seek(read_uint32(buf), io.SEEK_CUR)
                if op != RecordType.MSGDATA:
                    raise RecordingError("the index points at a record that is not message data")
                data = read_bytes(buf, read_uint32(buf))
                conn = by_id[header.get_uint32("conn")]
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
                rec.losses.append(loss)
                current = (-1, None)
            else:
                yield conn, int(entry.time), bytes(data)
                continue
        loss.messages = (loss.messages or 0) + 1
        loss.start_ns = min(loss.start_ns or entry.time, entry.time)
        loss.end_ns = max(loss.end_ns or entry.time, entry.time)


def _sqlite_connection(rec: Recording) -> Any:
    """The database of a single-file sqlite3 ROS 2 bag (rosbags internals), or None."""
    if rec.container is not Container.ROS2:
        return None
    readers = list(getattr(rec._reader, "readers", None) or [])
    storage = getattr(readers[0], "storage", None) if len(readers) == 1 else None
    storages = list(getattr(storage, "storages", None) or [])
    return getattr(storages[0], "dbconn", None) if len(storages) == 1 else None


def _sqlite_resume(
    rec: Recording, db: Any, conns: list[Any], from_ns: int | None, end_ns: int | None, skip: int, reason: str
) -> Iterator[RawMessage]:
    """Go on past damaged database pages one message at a time: the timestamp index (which holds the
    row ids) says which messages exist; a row that cannot be read is a loss, the others are read."""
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
        rec.stopped = (
            f"stopped reading after log time {from_ns} ns: {reason}; the timestamp index is unreadable "
            f"too ({type(err).__name__})"
        )
        return
    for row_id, t in rows:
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
                rec.losses.append(lost)
            lost.messages = (lost.messages or 0) + 1
            lost.end_ns = t
            continue
        if found and found[0][0] in by_id:
            yield RawMessage(_bag_channel(rec, by_id[found[0][0]]), int(t), bytes(found[0][1]))


def short(text: str, limit: int = 200) -> str:
    """A value quoted in a message, cut to ``limit`` characters (a hostile file can hold megabytes)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


# --- MCAP -------------------------------------------------------------------------------------------


def _mcap_channel(schema: Any, channel: Any) -> Channel:
    """A channel of an MCAP file; a ROS schema stored empty gets the default type store's definition."""
    encoding = schema.encoding if schema is not None else ""
    data = bytes(schema.data) if schema is not None else b""
    name = schema.name if schema is not None else ""
    if encoding in ("ros1msg", "ros2msg") and not data.strip() and name:
        data = _default_definition(name, encoding)
    return Channel(
        topic=channel.topic,
        msgtype=name,
        encoding=channel.message_encoding,
        schema_encoding=encoding,
        schema_data=data,
        key=channel.id,
    )


def _mcap_stream(rec: Recording) -> Iterator[tuple[Any, Any, Any]]:
    """(schema, channel, message) of every file in order; damage is skipped and recorded on ``rec``
    (a file that ends early is a stop, and the next file is read all the same)."""
    losses: list[Loss] = []
    stops: list[str] = []
    try:
        for path in rec.mcap_files:
            scan = McapScan(path, rec.max_chunk_bytes)
            try:
                yield from scan
            finally:
                losses += scan.losses
                if scan.stopped:
                    stops.append(scan.stopped if len(rec.mcap_files) == 1 else f"{path.name}: {scan.stopped}")
    finally:
        rec.losses, rec.stopped = losses, "; ".join(stops) or None


def _mcap_topics(rec: Recording) -> list[TopicStats]:
    summary = _mcap_summary(rec)
    if summary is not None:
        return summary
    out: dict[tuple[str, str, str], TopicStats] = {}
    for schema, channel, message in _mcap_stream(rec):
        key = (channel.topic, schema.name if schema is not None else "", channel.message_encoding)
        s = out.setdefault(key, TopicStats(_mcap_channel(schema, channel)))
        s.count += 1
        s.first_ns = message.log_time if s.first_ns is None else min(s.first_ns, message.log_time)
        s.last_ns = message.log_time if s.last_ns is None else max(s.last_ns, message.log_time)
    return sorted(out.values(), key=lambda s: s.channel.topic)


def _mcap_summary(rec: Recording) -> list[TopicStats] | None:
    """Topic statistics from the summary section, when the file has an intact one."""
    from mcap.reader import SeekingReader

    if len(rec.mcap_files) != 1:
        return None
    try:
        with rec.mcap_files[0].open("rb") as f:
            summary = SeekingReader(f, validate_crcs=True).get_summary()
    except Exception:  # no or damaged summary: the caller scans the file instead
        return None
    if summary is None or summary.statistics is None:
        return None
    stats = summary.statistics
    out = []
    for cid, channel in summary.channels.items():
        ch = _mcap_channel(summary.schemas.get(channel.schema_id), channel)
        count = stats.channel_message_counts.get(cid, 0)
        out.append(
            TopicStats(
                ch,
                count,
                stats.message_start_time if count else None,
                stats.message_end_time if count else None,
            )
        )
    return sorted(out, key=lambda s: s.channel.topic)


def _mcap_messages(
    rec: Recording, topics: Sequence[str] | None, start_ns: int | None, end_ns: int | None
) -> Iterator[RawMessage]:
    # Keyed by the records themselves: a channel id redefined later in the file is another channel.
    channels: dict[tuple[int, int], tuple[Any, Any, Channel]] = {}
    for schema, channel, message in _mcap_stream(rec):
        if topics is not None and channel.topic not in topics:
            continue
        if (start_ns is not None and message.log_time < start_ns) or (
            end_ns is not None and message.log_time >= end_ns
        ):
            continue
        key = (id(channel), id(schema))
        cached = channels.get(key)
        if cached is None or cached[0] is not channel or cached[1] is not schema:
            cached = channels[key] = (channel, schema, _mcap_channel(schema, channel))
        yield RawMessage(cached[2], message.log_time, bytes(message.data))


def _json_decoder(data: bytes) -> Any:
    return json.loads(data, object_hook=lambda d: SimpleNamespace(**d))


def _mcap_decoder(rec: Recording, ch: Channel) -> Callable[[bytes], Any]:
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
    from mcap_ros1.decoder import DecoderFactory as Ros1Decoders
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

    if ch.encoding == "json":
        return _json_decoder
    schema = Schema(id=ch.key, name=ch.written_schema_name, encoding=ch.schema_encoding, data=ch.schema_data)
    for factory in (Ros2Decoders(), Ros1Decoders(), ProtobufDecoders()):
        try:
            decoder = factory.decoder_for(ch.encoding, schema)
        except Exception as err:  # a factory that recognises the encoding but cannot parse the schema
            raise RecordingError(
                f"{rec.path}: topic {ch.topic}: cannot parse the {ch.schema_encoding} schema of {ch.msgtype}: {err}"
            ) from err
        if decoder is not None:
            return decoder
    raise RecordingError(
        f"{rec.path}: topic {ch.topic}: unsupported message encoding {ch.encoding!r} (schema {ch.schema_encoding!r}); "
        "supported: cdr/ros2msg, ros1/ros1msg, protobuf, json"
    )


def b64_or_bytes(value: Any) -> bytes:
    """Image data as bytes: JSON carries it as base64 text, binary encodings as bytes or arrays."""
    if isinstance(value, str):
        return base64.b64decode(value)
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    import numpy as np

    return np.asarray(value, dtype=np.uint8).tobytes()
