"""Recording containers: MCAP files, ROS 1 ``.bag`` files and ROS 2 bag directories.

This layer yields raw messages (channel, log time, bytes) and knows how to deserialise each channel;
turning messages into images is :mod:`graspbag.images`' job. The format is detected from the content,
not the name (a ROS 2 bag directory called ``run.bag`` is common):

- a directory with ``metadata.yaml``: ROS 2 bag (sqlite3 or mcap storage), read by ``rosbags``;
- a file starting with ``#ROSBAG V2.0``: ROS 1 bag, read by ``rosbags``;
- a file starting with the MCAP magic: MCAP, read by ``mcap`` with decoders for ``cdr``/``ros2msg``,
  ``ros1``, ``protobuf`` and ``json`` (Foxglove-schema MCAPs, which rosbags refuses).

Bags without embedded message definitions are read with the ROS 2 Humble default type store. MCAP
files are streamed record by record, so a truncated or unindexed file is read as far as it is intact
and :attr:`Recording.stopped` says where and why reading stopped.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from graspbag.errors import RecordingError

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
    _decoders: dict[int, Callable[[bytes], Any]] = field(default_factory=dict)
    stopped: str | None = None  #: why reading stopped before the end, None when it read everything

    def describe(self) -> str:
        return f"{self.path} ({self.container.value}{', ' + self.storage if self.storage else ''})"

    # -- channels and statistics --------------------------------------------------------------------

    def topics(self) -> list[TopicStats]:
        """Every topic with its message count and time range (scans the file when there is no summary)."""
        if self.container is Container.MCAP:
            return _mcap_topics(self)
        out: dict[str, TopicStats] = {}
        for conn in self._reader.connections:
            ch = _bag_channel(self, conn)
            stats = out.setdefault(ch.topic, TopicStats(ch))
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
        if self.container is Container.MCAP:
            yield from _mcap_messages(self, topics, start_ns, end_ns)
            return
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        for conn, t, raw in self._reader.messages(connections=conns, start=start_ns, stop=end_ns):
            yield RawMessage(_bag_channel(self, conn), int(t), bytes(raw))

    def deserialise(self, message: RawMessage) -> Any:
        """The decoded message object (attribute access; JSON becomes a namespace too)."""
        ch = message.channel
        if self.container is not Container.MCAP:
            return self._reader.deserialize(message.data, ch.msgtype)
        decoder = self._decoders.get(ch.key)
        if decoder is None:
            decoder = _mcap_decoder(self, ch)
            self._decoders[ch.key] = decoder
        return decoder(message.data)

    def close(self) -> None:
        if self._reader is not None and self.container is not Container.MCAP:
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
            return _open_bag(p, Container.ROS2)
        raise RecordingError(
            f"{p}: a directory without metadata.yaml is not a ROS 2 bag; supported inputs: MCAP files, "
            "ROS 1 .bag files, ROS 2 bag directories (sqlite3 or mcap storage)"
        )
    with p.open("rb") as f:
        head = f.read(16)
    if not head:
        raise RecordingError(f"{p}: empty file (0 bytes); expected an MCAP file or a ROS 1 bag")
    if head.startswith(MCAP_MAGIC):
        return Recording(p, Container.MCAP)
    if head.startswith(ROS1_MAGIC):
        return _open_bag(p, Container.ROS1)
    if head.startswith(b"SQLite format 3") and (p.parent / "metadata.yaml").is_file():
        return _open_bag(p.parent, Container.ROS2)
    raise RecordingError(
        f"{p}: not a recording graspbag can read (starts with {head[:8]!r}); supported: MCAP (magic "
        "\\x89MCAP0), ROS 1 bags (#ROSBAG V2.0), ROS 2 bag directories with metadata.yaml"
    )


class _NoSuffixPath(type(Path())):  # type: ignore[misc]
    """A path that reports no suffix, so rosbags' suffix-based format guess cannot misfire."""

    @property
    def suffix(self) -> str:
        return ""


def _open_bag(path: Path, container: Container) -> Recording:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if container is Container.ROS2 and path.suffix == ".bag":
        # AnyReader picks ROS 1 for any path ending in .bag; the content says ROS 2 here.
        path = _NoSuffixPath(path)
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as err:  # rosbags raises its own error types per container
        raise RecordingError(f"{path}: cannot open the {container.value}: {err}") from err
    storage = ""
    if container is Container.ROS2:
        storage = "mcap storage" if list(path.glob("*.mcap")) else "sqlite3 storage"
    return Recording(path, container, storage, reader)


def _bag_channel(rec: Recording, conn: Any) -> Channel:
    encoding = "ros1" if rec.container is Container.ROS1 else getattr(conn.ext, "serialization_format", "cdr")
    msgdef = getattr(conn, "msgdef", None)
    data = getattr(msgdef, "data", "") if msgdef is not None else ""
    return Channel(
        conn.topic,
        conn.msgtype,
        encoding,
        "ros1msg" if encoding == "ros1" else "ros2msg",
        data.encode() if isinstance(data, str) else bytes(data or b""),
        conn.id,
    )


# --- MCAP -------------------------------------------------------------------------------------------


def _mcap_channel(schema: Any, channel: Any) -> Channel:
    return Channel(
        topic=channel.topic,
        msgtype=schema.name if schema is not None else "",
        encoding=channel.message_encoding,
        schema_encoding=schema.encoding if schema is not None else "",
        schema_data=bytes(schema.data) if schema is not None else b"",
        key=channel.id,
    )


def _mcap_stream(rec: Recording) -> Iterator[tuple[Any, Any, Any]]:
    """(schema, channel, message) in file order, stopping (and saying why) at the first damage."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    rec.stopped = None
    with rec.path.open("rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            yield from reader.iter_messages(log_time_order=False)  # file order: no buffering to the end
        except (McapError, EOFError, ValueError, OSError, KeyError) as err:
            where = f.tell()
            rec.stopped = (
                f"stopped reading at byte {where} of {rec.path.stat().st_size}: {type(err).__name__}: {err}"
            )
        except Exception as err:  # zstd/lz4 errors in a damaged chunk surface as assorted types
            where = f.tell()
            rec.stopped = (
                f"stopped reading at byte {where} of {rec.path.stat().st_size}: {type(err).__name__}: {err}"
            )


def _mcap_topics(rec: Recording) -> list[TopicStats]:
    summary = _mcap_summary(rec)
    if summary is not None:
        return summary
    out: dict[str, TopicStats] = {}
    for schema, channel, message in _mcap_stream(rec):
        s = out.setdefault(channel.topic, TopicStats(_mcap_channel(schema, channel)))
        s.count += 1
        s.first_ns = message.log_time if s.first_ns is None else min(s.first_ns, message.log_time)
        s.last_ns = message.log_time if s.last_ns is None else max(s.last_ns, message.log_time)
    return sorted(out.values(), key=lambda s: s.channel.topic)


def _mcap_summary(rec: Recording) -> list[TopicStats] | None:
    """Topic statistics from the summary section, when the file has an intact one."""
    from mcap.reader import SeekingReader

    try:
        with rec.path.open("rb") as f:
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
    channels: dict[int, Channel] = {}
    for schema, channel, message in _mcap_stream(rec):
        if topics is not None and channel.topic not in topics:
            continue
        if (start_ns is not None and message.log_time < start_ns) or (
            end_ns is not None and message.log_time >= end_ns
        ):
            continue
        ch = channels.get(channel.id)
        if ch is None:
            ch = channels[channel.id] = _mcap_channel(schema, channel)
        yield RawMessage(ch, message.log_time, bytes(message.data))


def _json_decoder(data: bytes) -> Any:
    return json.loads(data, object_hook=lambda d: SimpleNamespace(**d))


def _mcap_decoder(rec: Recording, ch: Channel) -> Callable[[bytes], Any]:
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
    from mcap_ros1.decoder import DecoderFactory as Ros1Decoders
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

    if ch.encoding == "json":
        return _json_decoder
    schema = Schema(id=ch.key, name=ch.msgtype, encoding=ch.schema_encoding, data=ch.schema_data)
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
