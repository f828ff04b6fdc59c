"""An MCAP file's summary section, read by graspbag itself with the same bounds as its data (the
``mcap`` library's readers are never handed an input): the footer, the section's CRC, its records
walked within it and the cancel token looked at; and the Metadata records its index points at."""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.opcode import Opcode

from graspbag.errors import Interrupted
from graspbag.io.mcaprecords import FOOTER_BYTES, MAGIC, CancelToken, Damaged, check, walk_records


@dataclass(slots=True)
class Summary:
    """What an intact summary section holds (:func:`read_summary`)."""

    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    statistics: Any = None
    metadata_indexes: list[Any] = field(default_factory=list)
    attachment_indexes: list[Any] = field(default_factory=list)


def read_summary(path: Path, cancel: CancelToken | None = None) -> Summary | None:
    """The summary section of an MCAP file, read with the same bounds as its data (None when the file
    has none, or one that is damaged: its CRC, a record running past it, a record that does not
    parse). Raises :class:`Interrupted` on a cancel."""
    size = path.stat().st_size
    if size < len(MAGIC) * 2 + FOOTER_BYTES:
        return None
    try:
        with path.open("rb") as f:
            return _summary(f, size, lambda: check(cancel, path))
    except (Damaged, OSError):
        return None
    except Interrupted:
        raise
    except Exception:  # mcap.records choking on a record body: no usable summary
        return None


def _summary(f: Any, size: int, cancel: Callable[[], None]) -> Summary | None:
    from mcap.data_stream import ReadDataStream
    from mcap.records import AttachmentIndex, Channel, MetadataIndex, Schema, Statistics

    footer = size - FOOTER_BYTES
    f.seek(footer)
    tail = f.read(FOOTER_BYTES)
    if tail[-len(MAGIC) :] != MAGIC or tail[0] != Opcode.FOOTER:
        return None
    start, offsets, crc = struct.unpack_from("<QQI", tail, 9)
    if start == 0:
        return None
    end = offsets if offsets else footer
    if not len(MAGIC) <= start <= end <= footer:
        return None
    f.seek(start)
    section = f.read(footer - start)  # the summary, its offsets and nothing more: at most the file
    if crc != 0 and zlib.crc32(tail[: 9 + 16], zlib.crc32(section)) != crc:
        return None
    summary = Summary()
    kinds: dict[int, Any] = {
        Opcode.SCHEMA: Schema,
        Opcode.CHANNEL: Channel,
        Opcode.STATISTICS: Statistics,
        Opcode.METADATA_INDEX: MetadataIndex,
        Opcode.ATTACHMENT_INDEX: AttachmentIndex,
    }
    for opcode, _pos, body in walk_records(memoryview(section), 0, end - start, cancel):
        kind = kinds.get(opcode)
        if kind is None:
            continue  # chunk indexes, private records: not needed to read the data section
        record = kind.read(ReadDataStream(io.BytesIO(body)))
        if isinstance(record, Schema):
            if record.id != 0:
                summary.schemas[record.id] = record
        elif isinstance(record, Channel):
            summary.channels[record.id] = record
        elif isinstance(record, Statistics):
            summary.statistics = record
        elif isinstance(record, MetadataIndex):
            summary.metadata_indexes.append(record)
        else:
            summary.attachment_indexes.append(record)
    return summary


def read_metadata(
    path: Path, summary: Summary, cancel: CancelToken | None = None
) -> dict[str, dict[str, str]] | None:
    """The Metadata records the summary's index points at (None when one of them is not where the
    index says: the caller scans the file instead)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Metadata

    size = path.stat().st_size
    out: dict[str, dict[str, str]] = {}
    with path.open("rb") as f:
        for index in summary.metadata_indexes:
            check(cancel, path)
            if index.offset + index.length > size or index.length < 9:
                return None
            f.seek(index.offset)
            raw = f.read(index.length)
            (length,) = struct.unpack_from("<Q", raw, 1)
            if raw[0] != Opcode.METADATA or 9 + length != len(raw):
                return None
            try:
                record = Metadata.read(ReadDataStream(io.BytesIO(raw[9:])))
            except Exception:  # a damaged record where the index points
                return None
            out[record.name] = dict(record.metadata)
    return out
