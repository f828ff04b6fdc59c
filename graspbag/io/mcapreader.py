"""The MCAP container's reader: MCAP files, and a ROS 2 bag's mcap storage files in order.

Files are streamed record by record through graspbag's damage-tolerant scanner
(:class:`~graspbag.io.mcapscan.McapScan`), so a truncated or unindexed file is read as far as it is
intact; statistics come from an intact summary section when there is one. Messages are deserialised by
the ``mcap`` decoder factories for ``cdr``/``ros2msg``, ``ros1``, ``protobuf``, and by ``json``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from graspbag.errors import RecordingError
from graspbag.io.mcaprecords import check
from graspbag.io.mcapscan import MAX_CHUNK_BYTES, AttachmentRef, Loss, McapScan
from graspbag.io.mcapsummary import Summary, read_metadata, read_summary
from graspbag.io.msgdefs import default_definition
from graspbag.io.records import CancelToken, Channel, RawMessage, TopicStats


class McapReader:
    """Reads ``files`` (one MCAP file, or a ROS 2 bag's storage files) as one recording at ``path``."""

    def __init__(
        self,
        path: Path,
        files: tuple[Path, ...],
        storage: str = "",
        max_chunk_bytes: int = MAX_CHUNK_BYTES,
        cancel: CancelToken | None = None,
    ) -> None:
        self.path, self.files, self.storage, self.max_chunk_bytes = path, files, storage, max_chunk_bytes
        self.cancel = cancel
        self.losses: list[Loss] = []
        self.stopped: str | None = None
        self._decoders: dict[Channel, Callable[[bytes], Any]] = {}
        self._summaries: dict[Path, Summary | None] = {}
        #: what the last pass that read every record found (metadata, attachments), per file
        self._seen: dict[Path, tuple[dict[str, dict[str, str]], list[AttachmentRef]]] = {}

    def topics(self) -> list[TopicStats]:
        summary = self._summary()
        if summary is not None:
            return summary
        out: dict[tuple[str, str, str], TopicStats] = {}
        for schema, channel, message in self._stream():
            key = (channel.topic, schema.name if schema is not None else "", channel.message_encoding)
            s = out.setdefault(key, TopicStats(_channel(schema, channel)))
            s.count += 1
            s.first_ns = message.log_time if s.first_ns is None else min(s.first_ns, message.log_time)
            s.last_ns = message.log_time if s.last_ns is None else max(s.last_ns, message.log_time)
        return sorted(out.values(), key=lambda s: s.channel.topic)

    def messages(
        self, topics: Sequence[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[RawMessage]:
        # Keyed by the records themselves: a channel id redefined later in the file is another channel.
        channels: dict[tuple[int, int], tuple[Any, Any, Channel]] = {}
        for schema, channel, message in self._stream():
            if topics is not None and channel.topic not in topics:
                continue
            if (start_ns is not None and message.log_time < start_ns) or (
                end_ns is not None and message.log_time >= end_ns
            ):
                continue
            key = (id(channel), id(schema))
            cached = channels.get(key)
            if cached is None or cached[0] is not channel or cached[1] is not schema:
                cached = channels[key] = (channel, schema, _channel(schema, channel))
            yield RawMessage(cached[2], message.log_time, bytes(message.data))

    def deserialise(self, message: RawMessage) -> Any:
        ch = message.channel
        decoder = self._decoders.get(ch)
        if decoder is None:
            decoder = self._decoders[ch] = decoder_for(self.path, ch)
        return decoder(message.data)

    def close(self) -> None:
        pass

    def metadata(self) -> dict[str, dict[str, str]]:
        """The Metadata records of every file, by name (a later file's record of the same name wins):
        through the summary's index where it is intact, else from a pass over the data (the one that
        counted the topics, when there was one)."""
        out: dict[str, dict[str, str]] = {}
        for path in self.files:
            summary = self._summary_of(path)
            found = read_metadata(path, summary, self.cancel) if summary is not None else None
            if found is None:
                found = self._seen_in(path)[0]
            out.update(found)
        return out

    def attachments(self) -> list[AttachmentRef]:
        """The Attachment records of every file, in file order (their data stays in the file)."""
        return [a for path in self.files for a in self._seen_in(path)[1]]

    def attachment_data(self, ref: AttachmentRef) -> bytes:
        """The data of one attachment of :meth:`attachments`."""
        with ref.path.open("rb") as f:
            f.seek(ref.data_offset)
            return f.read(ref.data_bytes)

    def _seen_in(self, path: Path) -> tuple[dict[str, dict[str, str]], list[AttachmentRef]]:
        """The metadata and attachments of ``path``, from the last full pass or from one made now."""
        if path not in self._seen:
            scan = McapScan(path, self.max_chunk_bytes, self.cancel, self._summary_of(path))
            for _ in scan:
                pass
            self._seen[path] = (scan.metadata, scan.attachments)
        return self._seen[path]

    def _summary_of(self, path: Path) -> Summary | None:
        if path not in self._summaries:
            self._summaries[path] = read_summary(path, self.cancel)
        return self._summaries[path]

    def _stream(self) -> Iterator[tuple[Any, Any, Any]]:
        """(schema, channel, message) of every file in order; damage is skipped and recorded (a file
        that ends early is a stop, and the next file is read all the same)."""
        losses: list[Loss] = []
        stops: list[str] = []
        try:
            for path in self.files:
                check(self.cancel, path)
                scan = McapScan(path, self.max_chunk_bytes, self.cancel, self._summary_of(path))
                try:
                    yield from scan
                finally:
                    losses += scan.losses
                    if scan.stopped:
                        stops.append(scan.stopped if len(self.files) == 1 else f"{path.name}: {scan.stopped}")
                    if scan.finished or scan.stopped:  # every record there was to read was seen
                        self._seen[path] = (scan.metadata, scan.attachments)
        finally:
            self.losses, self.stopped = losses, "; ".join(stops) or None

    def _summary(self) -> list[TopicStats] | None:
        """Topic statistics from the summary section, when the file has an intact one."""
        if len(self.files) != 1:
            return None
        summary = self._summary_of(self.files[0])
        if summary is None or summary.statistics is None:
            return None
        stats = summary.statistics
        out = []
        for cid, channel in summary.channels.items():
            ch = _channel(summary.schemas.get(channel.schema_id), channel)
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


def _channel(schema: Any, channel: Any) -> Channel:
    """A channel of an MCAP file; a ROS schema stored empty gets the default type store's definition."""
    encoding = schema.encoding if schema is not None else ""
    data = bytes(schema.data) if schema is not None else b""
    name = schema.name if schema is not None else ""
    if encoding in ("ros1msg", "ros2msg") and not data.strip() and name:
        data = default_definition(name, encoding)
    return Channel(
        topic=channel.topic,
        msgtype=name,
        encoding=channel.message_encoding,
        schema_encoding=encoding,
        schema_data=data,
        key=channel.id,
    )


def _json_decoder(data: bytes) -> Any:
    return json.loads(data, object_hook=lambda d: SimpleNamespace(**d))


def decoder_for(path: Path, ch: Channel) -> Callable[[bytes], Any]:
    """The deserialiser of a channel's messages (mcap's decoder factories, or json)."""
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
                f"{path}: topic {ch.topic}: cannot parse the {ch.schema_encoding} schema of "
                f"{ch.msgtype}: {err}"
            ) from err
        if decoder is not None:
            return decoder
    raise RecordingError(
        f"{path}: topic {ch.topic}: unsupported message encoding {ch.encoding!r} (schema "
        f"{ch.schema_encoding!r}); supported: cdr/ros2msg, ros1/ros1msg, protobuf, json"
    )
