"""Writing a file so that a failure leaves nothing behind: a temporary name beside the target, renamed
into place when complete; an ``OSError`` on the way (disk full, quota, file too large, I/O error,
read-only) removes the temporary file and becomes one :class:`WriteFailed` naming the file."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

from graspbag.errors import OutputError

#: errors after which every next file on the same file system would fail too
_FILESYSTEM_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}


class WriteFailed(OutputError):
    """An output could not be written; nothing of it was left behind."""

    def __init__(self, path: str | Path, err: OSError, what: str = "") -> None:
        self.path = Path(path)
        self.errno = err.errno
        code = errno.errorcode.get(err.errno or 0, "")
        reason = err.strerror or str(err)
        super().__init__(
            f"{path}: cannot write{' the ' + what if what else ''}: {reason}" + (f" ({code})" if code else "")
        )

    @property
    def filesystem_full(self) -> bool:
        """No space, no quota or read-only: the next file on that file system would fail as well."""
        return self.errno in _FILESYSTEM_FULL


def part_path(path: Path) -> tuple[int, Path]:
    """A new private temporary file beside ``path`` (``.NAME.<random>.part``), open for writing."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:200]}.", suffix=".part", dir=path.parent)
    return fd, Path(tmp)


def publish(tmp: Path, path: Path) -> None:
    """Give the finished temporary file the permissions of a new file (mkstemp made it private) and
    rename it to ``path``."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def write_atomic(path: str | Path, data: str | bytes, what: str = "") -> Path:
    """``data`` under ``path``, complete or not at all (an existing file stays as it was on failure)."""
    path = Path(path)
    raw = data.encode("utf-8") if isinstance(data, str) else data
    tmp: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = part_path(path)
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
        publish(tmp, path)
    except OSError as err:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise WriteFailed(path, err, what) from err
    return path


def write_image(path: str | Path, bgr: object, what: str = "image") -> Path:
    """An OpenCV BGR image encoded by ``path``'s suffix and written with :func:`write_atomic`."""
    import cv2

    path = Path(path)
    ok, data = cv2.imencode(path.suffix or ".png", bgr)  # type: ignore[call-overload]
    if not ok:
        raise OutputError(f"{path}: the {what} does not encode as {path.suffix}")
    return write_atomic(path, data.tobytes(), what)
