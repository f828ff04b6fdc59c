"""The cancel token of a run (no heavy imports: the CLI installs its signal handlers with it before
torch is imported)."""

from __future__ import annotations

import threading


class Cancel:
    """:meth:`cancel` asks a run to stop and finish its output; :meth:`abort` asks it to stop at once
    and leave no output. Safe to call from a signal handler or any thread."""

    def __init__(self) -> None:
        self._cancel = threading.Event()
        self._abort = threading.Event()
        self.reason = ""

    def cancel(self, reason: str = "interrupted") -> None:
        self.reason = self.reason or reason
        self._cancel.set()

    def abort(self, reason: str = "aborted") -> None:
        self.cancel(reason)
        self._abort.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    @property
    def aborted(self) -> bool:
        return self._abort.is_set()
