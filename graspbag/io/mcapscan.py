"""A damage-tolerant MCAP scanner: every intact message, in file order, and a record of what was lost.

``mcap``'s own readers stop at the first bad record. graspbag reads the top-level records itself (the
record bodies are parsed by ``mcap.records``) so that:

- a chunk whose CRC fails, that does not decompress, that decompresses to another size than it declares
  or that declares more than ``max_chunk_bytes`` is skipped, and reading goes on with the next record;
  the :class:`Loss` says which bytes, which log-time range (from the chunk header) and, from the message
  index records that follow the chunk, how many messages;
- a record whose opcode or length cannot be right (a bit flip in a record header) is skipped by scanning
  forward for the next record that parses and is followed by another plausible record, as
  ``mcap recover`` does;
- a truncated file stops where the data ends, with the partial chunk counted as lost;
- a chunk holds Schema, Channel and Message records only (the specification's rule): any other record
  inside one (a run of zero bytes reads as opcode 0, length 0, over and over) is damage, found from the
  chunk's first bytes before the rest is inflated.

The summary section is read by :mod:`graspbag.io.mcapsummary`, and the top-level Metadata and Attachment
records are collected on the way (:attr:`McapScan.metadata`, :attr:`McapScan.attachments`): the
``mcap`` library's readers are never handed an input, so every byte of it goes through these bounds.

Decompression is bounded: a chunk never inflates to more than it declares, nor past ``max_chunk_bytes``.
Every loop checks the cancel token (:class:`~graspbag.io.records.CancelToken`) and raises
:class:`~graspbag.errors.Interrupted` once it is set. The file is memory-mapped, so a large recording is
not read into memory.
"""

from __future__ import annotations

import contextlib
import io
import mmap
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.opcode import Opcode

from graspbag.io.mcaprecords import (
    IN_CHUNKS,
    KNOWN,
    MAGIC,
    CancelToken,
    Damaged,
    check,
    in_chunk,
    record_name,
    walk_records,
)
from graspbag.io.mcapsummary import Summary, read_summary

MAX_CHUNK_BYTES = 256 * 2**20  #: default bound on one chunk's decompressed size
_INFLATE_STEP = 8 * 2**20  #: bytes inflated between two looks at the cancel token


@dataclass(slots=True)
class Loss:
    """A stretch of the file that could not be read."""

    byte_start: int
    byte_end: int
    reason: str
    start_ns: int | None = None  #: log-time range, when the chunk header gave one
    end_ns: int | None = None
    messages: int | None = None  #: from the message index records, when the file has them

    def as_dict(self) -> dict[str, Any]:
        return {
            "bytes": [self.byte_start, self.byte_end] if self.byte_end > self.byte_start else None,
            "log_time_ns": None if self.start_ns is None else [self.start_ns, self.end_ns],
            "messages": self.messages,
            "reason": self.reason,
        }

    def describe(self) -> str:
        when = f", log time {self.start_ns}..{self.end_ns} ns" if self.start_ns is not None else ""
        count = f", {self.messages} messages" if self.messages is not None else ""
        where = f"bytes {self.byte_start}..{self.byte_end}" if self.byte_end > self.byte_start else "messages"
        return f"{where}{when}{count}: {self.reason}"


def _inflate(
    compression: str,
    data: bytes,
    declared: int,
    limit: int,
    probe: Callable[[bytes], None] = lambda head: None,
    cancel: Callable[[], None] = lambda: None,
) -> bytes:
    """The chunk's records, inflated within ``declared`` bytes; ``probe`` sees the first bytes before
    the rest is inflated (it raises :class:`Damaged` for data that cannot be records), ``cancel`` is
    called between steps."""
    if declared > limit:
        raise Damaged(f"chunk declares {declared} bytes uncompressed, over the {limit}-byte limit")
    if compression == "":
        probe(data[:16])
        out = data
    elif compression == "zstd":
        import zstandard

        try:
            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data))
            parts: list[bytes] = []
            got = 0
            while got <= declared:
                part = reader.read(min(declared + 1 - got, 4096 if not parts else _INFLATE_STEP))
                if not part:
                    break
                if not parts:
                    probe(part)
                parts.append(part)
                got += len(part)
                cancel()
            out = b"".join(parts)
        except zstandard.ZstdError as err:
            raise Damaged(f"zstd chunk does not decompress: {err}") from err
    elif compression == "lz4":
        import lz4.frame

        try:
            inflater = lz4.frame.LZ4FrameDecompressor()
            part = inflater.decompress(data, max_length=min(declared + 1, 4096))
            probe(part)
            parts, got = [part], len(part)
            while got <= declared and not inflater.eof and part:
                cancel()
                part = inflater.decompress(b"", max_length=min(declared + 1 - got, _INFLATE_STEP))
                parts.append(part)
                got += len(part)
            out = b"".join(parts)
        except RuntimeError as err:
            raise Damaged(f"lz4 chunk does not decompress: {err}") from err
    else:
        raise Damaged(f"unsupported chunk compression {compression[:40]!r} (supported: zstd, lz4, none)")
    if len(out) != declared:
        raise Damaged(
            f"chunk decompresses to {'more' if len(out) > declared else len(out)} bytes, declared {declared}"
        )
    return out


def _probe_records(head: bytes) -> None:
    """A chunk's data starts with a Schema, Channel or Message record, or is empty."""
    if head and head[0] not in IN_CHUNKS:
        raise Damaged(
            f"{in_chunk(head[0])} inside the chunk (chunks hold Schema, Channel and Message records)"
        )


def _chunk_header(body: memoryview) -> tuple[int, int, int, int, str, int, int]:
    """start, end, uncompressed size, crc, compression, offset of the compressed data, its length."""
    if len(body) < 40:
        raise Damaged("chunk record too short for its header")
    start, end, size, crc, clen = struct.unpack_from("<QQQII", body, 0)
    if 32 + clen + 8 > len(body):
        raise Damaged("chunk header's compression name runs past the record")
    compression = bytes(body[32 : 32 + clen]).decode("utf-8", errors="replace")
    (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
    offset = 40 + clen
    if offset + dlen > len(body):
        raise Damaged("chunk data runs past the record")
    return start, end, size, crc, compression, offset, dlen


@dataclass(frozen=True, slots=True)
class AttachmentRef:
    """A top-level Attachment record: its fields, and where its data lies in the file."""

    path: Path  #: the file it is in (a ROS 2 bag has several)
    name: str
    log_time_ns: int
    media_type: str
    data_offset: int
    data_bytes: int


@dataclass(slots=True)
class _ScanState:
    """What the scan carries from one top-level record to the next."""

    pending: list[Any] = field(default_factory=list)  #: messages read, not yet handed on
    orphans: list[tuple[int, int, int]] = field(default_factory=list)  #: messages of unknown channels
    last_loss: Loss | None = None  #: a lost chunk whose message index records may follow


class McapScan:
    """Iterate ``(schema, channel, message)`` over an MCAP file, surviving damage (see the module doc).

    After (or during) iteration, :attr:`losses` lists what was skipped and :attr:`stopped` says why
    reading ended before the footer (None when the data section was read to its end).
    """

    def __init__(
        self,
        path: Path,
        max_chunk_bytes: int = MAX_CHUNK_BYTES,
        cancel: CancelToken | None = None,
        summary: Summary | None = None,
    ) -> None:
        self.path = path
        self.max_chunk_bytes = max_chunk_bytes
        self.cancel = cancel
        self.summary = summary  #: the file's summary section, read already (else read on iteration)
        self.losses: list[Loss] = []
        self.stopped: str | None = None
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.metadata: dict[str, dict[str, str]] = {}  #: the top-level Metadata records, by name
        self.attachments: list[AttachmentRef] = []  #: the top-level Attachment records
        self.finished = False  #: the scan reached the end of the data (every record was seen)

    def _check(self) -> None:
        check(self.cancel, self.path)

    # -- records -----------------------------------------------------------------------------------

    def _record(self, opcode: int, body: memoryview, on_message: Callable[[Any], None]) -> None:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Message, Schema

        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(stream)
            if schema.id != 0:
                self.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(stream)
            self.channels[channel.id] = channel
        elif opcode == Opcode.MESSAGE:
            if len(body) < 22:
                raise Damaged(f"message record of {len(body)} bytes (at least 22)")
            on_message(Message.read(stream, len(body)))

    def _chunk_records(self, data: bytes, on_message: Callable[[Any], None]) -> None:
        view = memoryview(data)
        for opcode, _pos, body in walk_records(view, 0, len(view), self._check):
            if opcode not in IN_CHUNKS:
                raise Damaged(
                    f"{in_chunk(opcode)} inside the chunk (chunks hold Schema, Channel and Message records)"
                )
            self._record(opcode, body, on_message)

    def _plausible(self, view: memoryview, pos: int) -> bool:
        """Could a record start at ``pos``? Used to find where to resume after damage."""
        if pos == len(view):
            return True
        if pos + 9 > len(view) or view[pos] not in KNOWN:
            return False
        (length,) = struct.unpack_from("<Q", view, pos + 1)
        return bool(pos + 9 + length <= len(view))

    def _resync(self, view: memoryview, start: int) -> int | None:
        """The next offset after ``start`` where a chunk (or schema/channel/message) record parses
        and is followed by another plausible record."""
        buffer: Any = view.obj  # the mmap
        pos = start + 1
        while pos + 9 <= len(view):
            self._check()
            candidates = [
                buffer.find(bytes([op]), pos)
                for op in (
                    Opcode.SCHEMA,
                    Opcode.CHANNEL,
                    Opcode.MESSAGE,
                    Opcode.CHUNK,
                    Opcode.MESSAGE_INDEX,
                    Opcode.DATA_END,
                )
            ]
            found = [c for c in candidates if c >= 0]
            if not found:
                return None
            pos = int(min(found))
            if self._plausible(view, pos):
                (length,) = struct.unpack_from("<Q", view, pos + 1)
                end = pos + 9 + length
                if self._plausible(view, end) and (
                    view[pos] != Opcode.CHUNK or self._chunk_ok(view[pos + 9 : end])
                ):
                    return pos
            pos += 1
        return None

    def _chunk_data(self, body: memoryview) -> bytes:
        """A chunk record's inner records: header read, inflated within bounds, CRC checked; a
        :class:`Damaged` when any of it fails."""
        _s, _e, size, crc, compression, offset, dlen = _chunk_header(body)
        data = _inflate(
            compression,
            bytes(body[offset : offset + dlen]),
            size,
            self.max_chunk_bytes,
            _probe_records,
            self._check,
        )
        if crc != 0 and zlib.crc32(data) != crc:
            raise Damaged("chunk CRC mismatch")
        return data

    def _chunk_ok(self, body: memoryview) -> bool:
        try:
            self._chunk_data(body)
        except Damaged:
            return False
        return True

    # -- the scan ----------------------------------------------------------------------------------

    def __iter__(self) -> Iterator[tuple[Any, Any, Any]]:
        self.losses, self.stopped, self.finished = [], None, False
        self.metadata, self.attachments = {}, []
        size = self.path.stat().st_size
        with self.path.open("rb") as f:
            if size < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
                self.stopped = "not an MCAP file (no magic)"
                return
            if size == len(MAGIC):
                self.stopped = f"truncated: the file ends after its magic ({size} bytes)"
                return
            # Schemas and channels from an intact summary: messages whose Channel record sat in a lost
            # chunk can still be read.
            summary = self.summary if self.summary is not None else read_summary(self.path, self.cancel)
            if summary is not None:
                self.schemas.update(summary.schemas)
                self.channels.update(summary.channels)
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                yield from self._scan(memoryview(mm), size)
            finally:
                # An exception's traceback (a cancel's) can still hold views of the map: then it is
                # closed when they are collected.
                with contextlib.suppress(BufferError):
                    mm.close()

    def _scan(self, view: memoryview, size: int) -> Iterator[tuple[Any, Any, Any]]:
        state = _ScanState()
        pos = len(MAGIC)
        try:
            while pos < size:
                self._check()
                end = self._step(view, size, pos, state)
                for message in state.pending:
                    channel = self.channels.get(message.channel_id)
                    if channel is None:
                        state.orphans.append((pos, pos if end is None else end, message.log_time))
                        continue
                    yield self.schemas.get(channel.schema_id), channel, message
                state.pending.clear()
                if end is None:
                    self.finished = self.stopped is None
                    return
                pos = end
            self.stopped = f"truncated: no footer (the data ends at byte {size})"
        except OSError as err:
            self.stopped = f"read error at byte {pos}: {err}"
        finally:
            if state.orphans:
                times = [t for _s, _e, t in state.orphans]
                loss = Loss(
                    state.orphans[0][0],
                    state.orphans[-1][1],
                    "messages on channels whose Channel record was lost",
                )
                loss.start_ns, loss.end_ns, loss.messages = min(times), max(times), len(state.orphans)
                self.losses.append(loss)

    def _step(self, view: memoryview, size: int, pos: int, state: _ScanState) -> int | None:
        """Read the top-level record at ``pos``: where the next one starts, or None where the scan ends
        (the footer, or a stop it recorded)."""
        if pos + 9 > size:
            self.stopped = f"truncated: the file ends inside a record header at byte {pos} of {size}"
            return None
        opcode = view[pos]
        (length,) = struct.unpack_from("<Q", view, pos + 1)
        end = pos + 9 + int(length)
        if opcode not in KNOWN:
            return self._on_bad_header(view, size, pos, opcode, state)
        if end > size:
            return self._on_past_the_end(view, size, pos, end, opcode, state)
        body = view[pos + 9 : end]
        if opcode in (Opcode.FOOTER, Opcode.DATA_END):
            return None
        if opcode == Opcode.CHUNK:
            state.last_loss = self._on_chunk(body, pos, end, state)
        elif opcode in (Opcode.METADATA, Opcode.ATTACHMENT):
            state.last_loss = None
            try:
                self._metadata_or_attachment(opcode, body, pos + 9)
            except Exception as err:  # mcap.records, or the attachment's own fields, on damaged bytes
                self._lose(pos, end, f"unreadable {record_name(opcode)} record: {type(err).__name__}: {err}")
        elif opcode == Opcode.MESSAGE_INDEX and state.last_loss is not None:
            state.last_loss.messages = (state.last_loss.messages or 0) + self._index_count(body)
        else:
            if opcode != Opcode.MESSAGE_INDEX:
                state.last_loss = None
            try:
                self._record(opcode, body, state.pending.append)
            except Exception as err:
                self._lose(pos, end, f"unreadable {record_name(opcode)} record: {type(err).__name__}: {err}")
        return end

    def _metadata_or_attachment(self, opcode: int, body: memoryview, at: int) -> None:
        if opcode == Opcode.METADATA:
            from mcap.data_stream import ReadDataStream
            from mcap.records import Metadata

            record = Metadata.read(ReadDataStream(io.BytesIO(body)))
            self.metadata[record.name] = dict(record.metadata)
            return
        # Attachment: log time, create time, name, media type, data (u64-prefixed), crc; the data is
        # left in the file (it can be large) and read by offset when asked for.
        log_time, _created = struct.unpack_from("<QQ", body, 0)
        pos = 16
        texts = []
        for _ in range(2):
            (n,) = struct.unpack_from("<I", body, pos)
            texts.append(bytes(body[pos + 4 : pos + 4 + n]).decode("utf-8"))
            pos += 4 + n
        (nbytes,) = struct.unpack_from("<Q", body, pos)
        if pos + 8 + nbytes + 4 != len(body):
            raise Damaged(f"its data of {nbytes} bytes does not fill the record")
        self.attachments.append(AttachmentRef(self.path, texts[0], log_time, texts[1], at + pos + 8, nbytes))

    def _on_bad_header(
        self, view: memoryview, size: int, pos: int, opcode: int, state: _ScanState
    ) -> int | None:
        resume = self._resync(view, pos)
        loss = self._lose(
            pos,
            resume if resume is not None else size,
            f"unknown record opcode 0x{opcode:02x}: damaged record header",
        )
        if resume is None:
            self.stopped = f"no readable record after byte {pos}"
            return None
        state.last_loss = loss  # the message index records that follow count its messages
        return resume

    def _on_past_the_end(
        self, view: memoryview, size: int, pos: int, end: int, opcode: int, state: _ScanState
    ) -> int | None:
        loss = self._lose(pos, size, f"truncated: the file ends inside a {record_name(opcode)} record")
        if opcode == Opcode.CHUNK:
            self._chunk_times(view[pos + 9 : size], loss)
        resume = self._resync(view, pos)
        if resume is None or resume <= pos:
            self.stopped = (
                f"truncated at byte {size}: the {record_name(opcode)} record at byte {pos} needs {end} bytes"
            )
            return None
        loss.byte_end, loss.reason = (
            resume,
            f"damaged {record_name(opcode)} record (its length runs past the file)",
        )
        state.last_loss = loss
        return resume

    def _on_chunk(self, body: memoryview, pos: int, end: int, state: _ScanState) -> Loss | None:
        """The chunk's messages onto ``state.pending``; the chunk's loss when it is damaged."""
        try:
            self._chunk_records(self._chunk_data(body), state.pending.append)
        except Damaged as err:
            loss = self._lose(pos, end, str(err))
        except Exception as err:  # mcap.records choking on damaged bytes that passed no CRC
            loss = self._lose(pos, end, f"unreadable chunk records: {type(err).__name__}: {err}")
        else:
            return None
        self._chunk_times(body, loss)
        return loss

    def _lose(self, start: int, end: int, reason: str) -> Loss:
        loss = Loss(start, end, reason)
        self.losses.append(loss)
        return loss

    @staticmethod
    def _chunk_times(body: memoryview, loss: Loss) -> None:
        if len(body) >= 16:
            loss.start_ns, loss.end_ns = struct.unpack_from("<QQ", body, 0)
            if loss.start_ns > loss.end_ns:  # the header itself is damaged
                loss.start_ns = loss.end_ns = None

    @staticmethod
    def _index_count(body: memoryview) -> int:
        # MessageIndex: channel id (2), then a byte-prefixed array of (log time, offset) pairs.
        if len(body) < 6:
            return 0
        (nbytes,) = struct.unpack_from("<I", body, 2)
        return int(min(nbytes, len(body) - 6) // 16)
