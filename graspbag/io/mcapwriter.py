"""Writing MCAP files: the only place graspbag opens an output recording.

Output goes to a temporary file beside the target and is renamed into place when finished, so a crash
never leaves a half-written file under the target name; an existing target is replaced only with
``force``. An ``OSError`` while writing (disk full, quota, file too large, I/O error) removes the
temporary file and is one :class:`~graspbag.io.files.WriteFailed` naming the output. Foxglove messages are protobuf with their ``FileDescriptorSet`` as schema; graspbag's own
messages are JSON with the JSON Schemas of ``schemas/``.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from graspbag import __version__
from graspbag.errors import OutputError, refuse_to_overwrite
from graspbag.io.choices import Compression, choice
from graspbag.io.files import WriteFailed, part_path, publish
from graspbag.schemas import json_schema_bytes, protobuf_schema


class McapOutput:
    """An MCAP file being written; use as a context manager.

    On a clean exit the file is finished and renamed to ``path``. On an exception it is removed,
    unless ``keep_partial`` is set: then it is finished (valid, readable) and renamed all the same, and
    the caller is expected to have written metadata saying it is incomplete.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        force: bool = False,
        keep_partial: bool = False,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
        mirror: Any = None,
    ) -> None:
        """``mirror``: an object with ``channel(topic, encoding, schema_name, schema_encoding, schema)``
        and ``publish(channel, log_time_ns, data)`` that sees every channel and message as it is written
        (``graspbag run --live``: :class:`graspbag.run.live.LiveView`)."""
        self.path = Path(path)
        refuse_to_overwrite(self.path, force)
        if self.path.is_dir():
            raise OutputError(f"{self.path}: is a directory; name an output file")
        self.keep_partial = keep_partial
        kinds = {
            Compression.ZSTD: CompressionType.ZSTD,
            Compression.LZ4: CompressionType.LZ4,
            Compression.NONE: CompressionType.NONE,
        }
        compression = choice(Compression, compression, "--compression")
        self._closed = False
        self._failure: WriteFailed | None = None
        self._tmp: Path | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, self._tmp = part_path(self.path)
        except OSError as err:
            raise WriteFailed(self.path, err) from err
        self._stream: IO[bytes] = os.fdopen(fd, "wb")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=kinds[compression])
        self._lock = threading.Lock()  # sinks register channels from several threads
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[tuple[str, str, int], int] = {}
        self._mirror = mirror
        self._mirrored: dict[int, Any] = {}  #: channel id → the mirror's channel
        with self._writing():
            self._writer.start(profile="", library=f"graspbag {__version__}")

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """An ``OSError`` of the stream becomes :class:`WriteFailed` and the temporary file goes; every
        later write raises the same failure."""
        if self._failure is not None:
            raise self._failure
        try:
            yield
        except OSError as err:
            self._failure = WriteFailed(self.path, err)
            self._discard()
            raise self._failure from err

    def protobuf_channel(self, topic: str, message_type: Any) -> int:
        return self.raw_channel(
            topic, "protobuf", message_type.DESCRIPTOR.full_name, "protobuf", protobuf_schema(message_type)
        )

    def json_channel(self, topic: str, schema: str) -> int:
        title = f"graspbag.{''.join(p.title() for p in schema.split('_'))}"
        return self.raw_channel(topic, "json", title, "jsonschema", json_schema_bytes(schema))

    def raw_channel(
        self, topic: str, encoding: str, schema_name: str, schema_encoding: str, schema_data: bytes
    ) -> int:
        """The channel for (topic, schema, encoding): channels are never keyed by topic alone, so two
        input channels on one topic stay two channels, each with its own schema."""
        with self._lock, self._writing():
            return self._register(topic, encoding, schema_name, schema_encoding, schema_data)

    def _register(
        self, topic: str, encoding: str, schema_name: str, schema_encoding: str, schema_data: bytes
    ) -> int:
        key = (schema_name, schema_encoding, schema_data)
        schema_id = self._schemas.get(key)
        if schema_id is None:
            schema_id = self._schemas[key] = self._writer.register_schema(
                schema_name, schema_encoding, schema_data
            )
        channel_key = (topic, encoding, schema_id)
        channel = self._channels.get(channel_key)
        if channel is None:
            channel = self._channels[channel_key] = self._writer.register_channel(topic, encoding, schema_id)
            if self._mirror is not None:
                self._mirrored[channel] = self._mirror.channel(
                    topic, encoding, schema_name, schema_encoding, schema_data
                )
        return channel

    def write(self, channel: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        with self._lock, self._writing():
            self._writer.add_message(
                channel, log_time_ns, data, log_time_ns if publish_time_ns is None else publish_time_ns
            )
            if self._mirror is not None:  # after the file has it: the viewer sees what the file holds
                self._mirror.publish(self._mirrored[channel], log_time_ns, data)

    def write_proto(self, channel: int, log_time_ns: int, message: Any) -> None:
        self.write(channel, log_time_ns, message.SerializeToString())

    def write_json(self, channel: int, log_time_ns: int, value: Any) -> None:
        self.write(channel, log_time_ns, json.dumps(value, separators=(",", ":"), allow_nan=False).encode())

    def attachment(self, name: str, log_time_ns: int, data: bytes) -> None:
        """Bytes kept in the file outside every channel (input messages that do not decode)."""
        with self._lock, self._writing():
            self._writer.add_attachment(log_time_ns, log_time_ns, name, "application/octet-stream", data)

    def metadata(self, name: str, values: dict[str, Any]) -> None:
        """A metadata record; non-string values are stored as JSON."""
        with self._lock, self._writing():
            self._writer.add_metadata(
                name,
                {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in values.items()},
            )

    def close(self, keep: bool = True) -> None:
        """Finish and rename into place (``keep``), or remove. A failure to finish removes the file too."""
        if self._closed:
            return
        if not keep:
            self._discard()
            return
        with self._writing():
            self._writer.finish()  # type: ignore[no-untyped-call]
            self._stream.close()
            assert self._tmp is not None
            publish(self._tmp, self.path)
        self._closed = True

    def _discard(self) -> None:
        """Close without finishing and remove the temporary file: nothing is left behind."""
        self._closed = True
        with contextlib.suppress(OSError, ValueError):
            self._stream.close()  # its buffer may not flush on a full disk: that is the point
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> McapOutput:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close(keep=exc_type is None or self.keep_partial)
