"""Recording containers: MCAP files, ROS 1 ``.bag`` files and ROS 2 bag directories.

This layer yields raw messages (channel, log time, bytes) and knows how to deserialise each channel;
turning messages into images is :mod:`graspbag.io.images`' job. The format is detected from the content,
not the name (a ROS 2 bag directory called ``run.bag`` is common):

- a directory with ``metadata.yaml``: ROS 2 bag (sqlite3 or mcap storage), read by ``rosbags``;
- a file starting with ``#ROSBAG V2.0``: ROS 1 bag, read by ``rosbags``;
- a file starting with the MCAP magic: MCAP, read by ``mcap`` with decoders for ``cdr``/``ros2msg``,
  ``ros1``, ``protobuf`` and ``json`` (Foxglove-schema MCAPs, which rosbags refuses).

Each container has its reader behind one interface (:class:`~graspbag.io.records.ContainerReader`):
:mod:`graspbag.io.mcapreader` (MCAP files and a ROS 2 bag's mcap storage), :mod:`graspbag.io.bagreader`
(rosbags: ROS 1 bags, ROS 2 sqlite3 storage) and :mod:`graspbag.io.ros1walk` (a ROS 1 bag whose index
is unusable). :class:`Recording` is what the rest of graspbag sees: a truncated or damaged file is read
as far as it is intact and :attr:`Recording.stopped` says where and why reading stopped.
"""

from __future__ import annotations

import base64
import stat
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from graspbag.errors import DamagedInput, GraspbagError, RecordingError, UndecodableMessage
from graspbag.io.bagreader import BagReader
from graspbag.io.mcapreader import McapReader
from graspbag.io.mcaprecords import MAGIC, check
from graspbag.io.mcapscan import AttachmentRef, Loss
from graspbag.io.records import (
    CancelToken,
    Channel,
    Container,
    ContainerReader,
    RawMessage,
    TopicStats,
    short,
)

__all__ = [
    "MCAP_MAGIC",
    "ROS1_MAGIC",
    "AttachmentRef",
    "CancelToken",
    "Channel",
    "Container",
    "RawMessage",
    "Recording",
    "TopicStats",
    "b64_or_bytes",
    "check",
    "files_read",
    "open_recording",
    "short",
]

MCAP_MAGIC = MAGIC
ROS1_MAGIC = b"#ROSBAG V2.0"


class Recording:
    """An opened recording: its channels, a message iterator and a deserialiser per channel, its
    metadata and attachments, whatever the container (its reader does the container's work). This is
    the one way graspbag reads an input's bytes: every pass is bounded (inflation, damage accounting)
    and, when the recording was opened with a cancel token, raises
    :class:`~graspbag.errors.Interrupted` soon after it is set."""

    def __init__(self, path: Path, container: Container, reader: ContainerReader) -> None:
        self.path, self.container, self.reader = path, container, reader
        self._stats: list[TopicStats] | None = None

    @property
    def storage(self) -> str:
        return self.reader.storage

    @property
    def stopped(self) -> str | None:
        """Why the last pass stopped reading before the end; None when it read everything."""
        return self.reader.stopped

    @property
    def losses(self) -> list[Loss]:
        """Stretches the last pass skipped as damaged (reading went on)."""
        return self.reader.losses

    @property
    def damaged(self) -> bool:
        """Whether the last scan lost anything (skipped damage or stopped early)."""
        return self.stopped is not None or bool(self.losses)

    def damage_report(self) -> list[str]:
        """One line per loss, and where reading stopped: for stderr, the summary and the metadata."""
        return [loss.describe() for loss in self.losses] + ([self.stopped] if self.stopped else [])

    def describe(self) -> str:
        return f"{self.path} ({self.container.value}{', ' + self.storage if self.storage else ''})"

    def topics(self) -> list[TopicStats]:
        """Every topic with its message count and time range (scans the file once when there is no
        summary; later calls reuse the result)."""
        if self._stats is None:
            self._stats = self.reader.topics()
        return self._stats

    def messages(
        self, topics: Sequence[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[RawMessage]:
        """Raw messages of ``topics`` (all when None) in file order, within ``[start_ns, end_ns)``."""
        yield from self.reader.messages(topics, start_ns, end_ns)

    def metadata(self) -> dict[str, dict[str, str]]:
        """The recording's metadata records by name (MCAP ``Metadata``; none for a bag): from the
        summary's index, or from the pass that counted the topics, or from a pass made now."""
        return self.reader.metadata()

    def attachments(self) -> list[AttachmentRef]:
        """The recording's attachments (MCAP ``Attachment`` records; none for a bag), data left in
        the file: :meth:`attachment_data` reads it."""
        return self.reader.attachments()

    def attachment_data(self, ref: AttachmentRef) -> bytes:
        return self.reader.attachment_data(ref)

    def deserialise(self, message: RawMessage) -> Any:
        """The decoded message object (attribute access; JSON becomes a namespace too); bytes its
        decoder cannot read are :class:`UndecodableMessage`, naming the topic and time."""
        ch = message.channel
        try:
            return self.reader.deserialise(message)
        except GraspbagError:
            raise
        except Exception as err:  # the decoder libraries raise many kinds on corrupt bytes
            raise UndecodableMessage(
                f"{self.path}: the {ch.encoding} message on {short(ch.topic, 120)} at log time "
                f"{message.log_time_ns} ns ({short(ch.msgtype, 80)}, {len(message.data)} bytes) does not "
                f"decode: {short(str(err) or type(err).__name__, 200)}"
            ) from err

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_recording(path: str | Path, cancel: CancelToken | None = None) -> Recording:
    """Open a recording, detecting its format from the content; ``cancel``: a token every pass over
    it looks at (:class:`~graspbag.errors.Interrupted` once it is set)."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file or directory")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            for part in files_read(p):
                _require_regular(part)
            return _open_bag(p, Container.ROS2, cancel)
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
        return Recording(p, Container.MCAP, McapReader(p, (p,), cancel=cancel))
    if head.startswith(ROS1_MAGIC):
        return _open_bag(p, Container.ROS1, cancel)
    if head.startswith(b"SQLite format 3") and (p.parent / "metadata.yaml").is_file():
        return _open_bag(p.parent, Container.ROS2, cancel)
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


def _open_bag(path: Path, container: Container, cancel: CancelToken | None) -> Recording:
    if container is Container.ROS2:
        # mcap storage goes through graspbag's own scanner: a truncated or damaged file is read as far
        # as it is intact, as an MCAP file given directly is.
        files = _ros2_mcap_files(path)
        if files:
            return Recording(path, container, McapReader(path, files, "mcap storage", cancel=cancel))
    try:
        reader = BagReader(path, container, cancel)
    except Exception as err:  # rosbags raises its own error types per container
        if container is Container.ROS1:
            walked = _walked_ros1(path, err, cancel)
            if walked is not None:
                return walked
        kind = DamagedInput if "malformed" in str(err) or "Corrupt" in type(err).__name__ else RecordingError
        raise kind(f"{path}: cannot open the {container.value}: {short(str(err))}") from err
    return Recording(path, container, reader)


def _walked_ros1(path: Path, err: Exception, cancel: CancelToken | None) -> Recording | None:
    """A ROS 1 bag rosbags refused (a damaged or missing index, a broken chunk), read by walking its
    records; None when the walk finds no connection either."""
    from graspbag.io.ros1walk import Ros1Walk, WalkReader

    walk = Ros1Walk(path, cancel=cancel)
    if not walk.connections:
        return None
    problem = f"the bag's index could not be used ({type(err).__name__}: {short(str(err))}); its records were walked"
    return Recording(path, Container.ROS1, WalkReader(walk, problem))


def b64_or_bytes(value: Any) -> bytes:
    """Image data as bytes: JSON carries it as base64 text, binary encodings as bytes or arrays."""
    if isinstance(value, str):
        return base64.b64decode(value)
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    import numpy as np

    return np.asarray(value, dtype=np.uint8).tobytes()
