"""The one exception tree of graspbag: one base, one subclass per layer.

Messages say which value was wrong, where (file, topic, log time, line), what is supported and how to
fix it. Third-party exceptions are translated at the boundary with ``raise ... from err``.
"""

from __future__ import annotations

from enum import IntEnum
from pathlib import Path


class ExitCode(IntEnum):
    """The exit codes of every graspbag command (``graspbag --help`` says them)."""

    OK = 0
    ERROR = 1  #: a graspbag error (bad input, output or configuration; a write that failed)
    USAGE = 2  #: a usage error (click's)
    DAMAGED = 3  #: finished, but frames failed or the input was damaged (``run``)
    INTERRUPTED = 4  #: cancelled: the output is valid and marked incomplete, or none was left (``run``)


class GraspbagError(Exception):
    """Base of every error graspbag raises on purpose."""


class ConfigError(GraspbagError, ValueError):
    """A configuration value is out of range or inconsistent."""


class DatasetError(GraspbagError):
    """A dataset file (Cornell rectangles, z.txt, images) cannot be read as documented."""


class RecordingError(GraspbagError):
    """A recording (MCAP, ROS bag) cannot be read: bad container, unknown encoding, corrupt data."""


class UndecodableMessage(RecordingError):
    """A message whose bytes its decoder cannot read (one frame's error, not the recording's)."""


class DamagedInput(RecordingError):
    """The input is so damaged that nothing could be processed (``graspbag run`` exit code 3)."""


class OutputError(GraspbagError):
    """An output file cannot be written (exists without --force, bad path)."""


def refuse_to_overwrite(path: Path | None, force: bool, also: str = "") -> None:
    """Outputs are never replaced without ``--force``: the one check every writer makes first."""
    if path is not None and path.exists() and not force:
        raise OutputError(f"{path}: already exists; pass --force to overwrite it{also}")


class Interrupted(BaseException):
    """A cancel (Ctrl-C, SIGTERM) seen while reading a recording. Not a :class:`GraspbagError`, and like
    :class:`KeyboardInterrupt` not an :class:`Exception`: no ``except Exception`` on the way (a decoder's,
    a damaged chunk's) can take it for damage and read on."""


class CheckpointError(GraspbagError):
    """A checkpoint cannot be loaded: not a graspbag checkpoint, wrong version, keys or shapes."""
