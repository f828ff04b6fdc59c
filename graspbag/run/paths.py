"""The output paths of a run and its companions, checked before anything is loaded: never a file the
run reads, never an existing file without ``force``, a directory that can take a new file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from graspbag.errors import OutputError, refuse_to_overwrite

MAX_NAME_BYTES = 200  #: output file names (file systems allow 255, the temporary name adds to it)


def check_output_path(output: Path, force: bool, reads: list[Path], what: str = "output") -> None:
    """Refuse an output that is (or would replace) a file the run reads, that exists without
    ``force``, or whose directory cannot take a new file — before the model is loaded."""
    target = Path(os.path.abspath(output))
    if len(target.name.encode()) > MAX_NAME_BYTES:
        raise OutputError(
            f"{output}: the file name is {len(target.name.encode())} bytes; names must be under {MAX_NAME_BYTES} "
            "(the temporary file beside it adds a few)"
        )
    try:
        _check_output_path(output, target, force, reads, what)
    except OSError as err:
        raise OutputError(f"{output}: cannot be written: {err.strerror or err}") from err


def _check_output_path(output: Path, target: Path, force: bool, reads: list[Path], what: str) -> None:
    for src in reads:
        with contextlib.suppress(OSError):
            if target == Path(os.path.abspath(src)) or (target.exists() and os.path.samefile(target, src)):
                raise OutputError(f"{output}: is {src}, which this run reads; name another {what} file")
            if target.resolve() == src.resolve():
                raise OutputError(
                    f"{output}: resolves to {src}, which this run reads; name another {what} file"
                )
    if target.is_dir():
        raise OutputError(f"{output}: is a directory; name an {what} file")
    refuse_to_overwrite(output, force)
    parent = target.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{output}: {parent} is not a directory")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{target.name[:100]}.", suffix=".probe", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise OutputError(f"{output}: cannot write in {parent}: {err.strerror or err}") from err
