"""Writing MCAP files: the only place graspbag opens an output recording.

Output goes to a temporary file beside the target and is renamed into place when finished, so a crash
never leaves a half-written file under the target name; an existing target is replaced only with
``force``. Foxglove messages are protobuf with their ``FileDescriptorSet`` as schema; graspbag's own
messages are JSON with the JSON Schemas of ``schemas/``.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from graspbag import __version__
from graspbag.errors import OutputError, refuse_to_overwrite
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
    ) -> None:
        self.path = Path(path)
        refuse_to_overwrite(self.path, force)
        if self.path.is_dir():
            raise OutputError(f"{self.path}: is a directory; name an output file")
        self.keep_partial = keep_partial
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name[:200]}.", suffix=".part", dir=self.path.parent)
        self._tmp = Path(tmp)
        self._stream: IO[bytes] = os.fdopen(fd, "wb")
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in kinds:
            raise OutputError(f"unknown chunk compression {compression!r}; use zstd, lz4 or none")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=kinds[compression])
        self._lock = threading.Lock()  # sinks register channels from several threads
        self._writer.start(profile="", library=f"graspbag {__version__}")
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[tuple[str, str, int], int] = {}
        self._closed = False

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
        with self._lock:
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
        return channel

    def write(self, channel: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        with self._lock:
            self._writer.add_message(
                channel, log_time_ns, data, log_time_ns if publish_time_ns is None else publish_time_ns
            )

    def write_proto(self, channel: int, log_time_ns: int, message: Any) -> None:
        self.write(channel, log_time_ns, message.SerializeToString())

    def write_json(self, channel: int, log_time_ns: int, value: Any) -> None:
        self.write(channel, log_time_ns, json.dumps(value, separators=(",", ":"), allow_nan=False).encode())

    def metadata(self, name: str, values: dict[str, Any]) -> None:
        """A metadata record; non-string values are stored as JSON."""
        self._writer.add_metadata(
            name, {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in values.items()}
        )

    def close(self, keep: bool = True) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
        finally:
            self._stream.close()
        if keep:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self._tmp, 0o666 & ~umask)  # mkstemp made it private
            os.replace(self._tmp, self.path)
        else:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> McapOutput:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close(keep=exc_type is None or self.keep_partial)
