"""How a recording's run ended, for ``graspbag run`` and the fleet alike, and the exit code of each."""

from __future__ import annotations

from enum import StrEnum

from graspbag.errors import ExitCode


class Status(StrEnum):
    OK = "ok"  #: every frame processed, the input read to its end
    DAMAGED = "damaged"  #: finished, but some frames failed or the input was damaged
    INTERRUPTED = "interrupted"  #: cancelled: the output is valid and marked incomplete
    ABORTED = "aborted"  #: cancelled twice (or before the output existed): no output file
    FAILED = "failed"  #: a fleet's recording that could not be run at all
    SKIPPED = "skipped"  #: a fleet's recording finished before, left as it was by --resume

    @property
    def exit_code(self) -> ExitCode:
        return _EXIT[self]


_EXIT = {
    Status.OK: ExitCode.OK,
    Status.DAMAGED: ExitCode.DAMAGED,
    Status.INTERRUPTED: ExitCode.INTERRUPTED,
    Status.ABORTED: ExitCode.INTERRUPTED,
    Status.FAILED: ExitCode.ERROR,
    Status.SKIPPED: ExitCode.OK,
}
FINISHED = (Status.OK, Status.DAMAGED)  #: what --resume does not run again
