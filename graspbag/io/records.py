"""The records every container reader yields: channels, raw messages, topic statistics; and the
interface a container's reader implements (:class:`ContainerReader`)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Protocol

from graspbag.io.mcaprecords import CancelToken as CancelToken  # re-exported: the readers' token
from graspbag.io.mcapscan import AttachmentRef, Loss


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


class ContainerReader(Protocol):
    """One container's reader, behind :class:`~graspbag.io.recordings.Recording` (as mcap's
    ``make_reader`` hides its seeking and streaming readers). After each pass over :meth:`messages`,
    ``losses`` holds what was skipped as damaged and ``stopped`` why reading ended early (None: it read
    everything)."""

    storage: str  #: how the container stores its messages, for the user ("" when there is one way)
    losses: list[Loss]
    stopped: str | None

    def topics(self) -> list[TopicStats]:
        """Every topic with its message count and time range."""
        ...

    def messages(
        self, topics: Sequence[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[RawMessage]:
        """Raw messages of ``topics`` (all when None) in file order, within ``[start_ns, end_ns)``."""
        ...

    def deserialise(self, message: RawMessage) -> Any:
        """The decoded message object; may raise anything on corrupt bytes (the caller translates)."""
        ...

    def metadata(self) -> dict[str, dict[str, str]]:
        """The container's metadata records by name (MCAP's; empty for a bag)."""
        ...

    def attachments(self) -> list[AttachmentRef]:
        """The container's attachments (MCAP's; none for a bag), their data left in the file."""
        ...

    def attachment_data(self, ref: AttachmentRef) -> bytes: ...

    def close(self) -> None: ...


def short(text: str, limit: int = 200) -> str:
    """A value quoted in a message, cut to ``limit`` characters (a hostile file can hold megabytes)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"
