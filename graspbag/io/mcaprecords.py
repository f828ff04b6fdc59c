"""MCAP's record layer, shared by the data scan (:mod:`graspbag.io.mcapscan`) and the summary reader
(:mod:`graspbag.io.mcapsummary`): records laid end to end and walked within their section's bounds,
the names the specification gives them, the damage a record can be, and the cancel token every reading
loop looks at."""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Protocol

from mcap.opcode import Opcode

from graspbag.errors import Interrupted

MAGIC = b"\x89MCAP0\r\n"
KNOWN = {int(op) for op in Opcode}
IN_CHUNKS = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)  #: the records a chunk may hold
FOOTER_BYTES = 9 + 20 + len(MAGIC)  #: the Footer record and the closing magic


class CancelToken(Protocol):
    """What a reader asks of a cancel token (``graspbag.run.cancel.Cancel`` is one): every reading
    loop looks at it and raises :class:`~graspbag.errors.Interrupted` once it is set."""

    @property
    def cancelled(self) -> bool: ...


class Damaged(Exception):
    """A record (or chunk) that cannot be read as it stands; the scan records it as a loss."""


def check(cancel: CancelToken | None, path: Path) -> None:
    """Raise :class:`Interrupted` when ``cancel`` is set: called in every reading loop."""
    if cancel is not None and cancel.cancelled:
        raise Interrupted(f"{path}: interrupted while reading")


def record_name(opcode: int) -> str:
    """``MessageIndex`` for :attr:`Opcode.MESSAGE_INDEX`: the record names of the MCAP specification."""
    return "".join(part.title() for part in Opcode(opcode).name.split("_"))


def in_chunk(opcode: int) -> str:
    return f"a {record_name(opcode)} record" if opcode in KNOWN else f"a record of opcode 0x{opcode:02x}"


def walk_records(
    view: memoryview, start: int, end: int, cancel: Callable[[], None]
) -> Iterator[tuple[int, int, memoryview]]:
    """(opcode, offset, body) of the records laid end to end in ``view[start:end]``; :class:`Damaged`
    where one runs past ``end``."""
    pos, n = start, 0
    while pos < end:
        if pos + 9 > end:
            raise Damaged("a record header runs past the end of its section")
        opcode = view[pos]
        (length,) = struct.unpack_from("<Q", view, pos + 1)
        stop = pos + 9 + length
        if stop > end:
            raise Damaged(f"{in_chunk(opcode)} at byte {pos} runs past the end of its section")
        yield opcode, pos, view[pos + 9 : stop]
        pos = stop
        n += 1
        if not n % 4096:
            cancel()
