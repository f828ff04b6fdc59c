"""One recording of a fleet, in whichever process runs it: the worker processes' Detector (built once),
their signal handling, and the Ray actor."""

from __future__ import annotations

import os
import time
from dataclasses import replace
from typing import Any

from graspbag.errors import GraspbagError
from graspbag.fleet.manifest import Item
from graspbag.io.files import WriteFailed
from graspbag.io.recordings import short
from graspbag.run.cancel import Cancel
from graspbag.run.status import Status

DETECTOR: Any = None  #: the worker process's Detector, built once by :func:`init_worker`


def _in_worker() -> bool:
    import multiprocessing

    return multiprocessing.parent_process() is not None


WORKER_CANCEL = Cancel()  #: a worker process's own token: its signal handlers set it


def init_worker(spec: Any) -> None:
    """In each worker process: the Detector, built once, and signal handlers that cancel the recording
    in hand (the first signal: finish its output marked incomplete; a second: abort), as the CLI does."""
    global DETECTOR
    import signal

    from graspbag.run.detector import Detector

    def handle(signum: int, frame: Any) -> None:
        if WORKER_CANCEL.cancelled:
            WORKER_CANCEL.abort(f"aborted by a second {signal.Signals(signum).name}")
        else:
            WORKER_CANCEL.cancel(f"interrupted by {signal.Signals(signum).name}")

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handle)
    DETECTOR = Detector(spec)


def process_one(
    item: Item, template: Any, detector: Any, cancel: Cancel | None = None, live: Any = None
) -> dict[str, Any]:
    """Run one recording; never raises: the entry says how it ended. ``live``: the command's live view
    (the local executor only: it lives in this process)."""
    from graspbag.run.pipeline import run

    t0 = time.perf_counter()
    entry: dict[str, Any] = {"recording": item.rel, "input": str(item.input), "output": str(item.output)}
    try:
        item.output.parent.mkdir(parents=True, exist_ok=True)
        summary = run(
            replace(template, input=item.input, output=item.output),
            cancel=cancel,
            detector=detector,
            live=live,
        )
    except GraspbagError as err:
        from graspbag.errors import DamagedInput

        entry.update(
            status=Status.DAMAGED if isinstance(err, DamagedInput) else Status.FAILED,
            error=short(str(err), 400),
        )
        entry.update(frames_in=0, frames_ok=0, frames_failed=0, output=None)
        if isinstance(err, WriteFailed) and err.filesystem_full:
            entry["output_filesystem_full"] = True
    except Exception as err:  # a bug or a resource error on one recording must not stop the fleet
        entry.update(
            status=Status.FAILED,
            error=f"{type(err).__name__}: {short(str(err), 400)}",
            frames_in=0,
            frames_ok=0,
            frames_failed=0,
            output=None,
        )
    else:
        status = Status.INTERRUPTED if summary.status == Status.ABORTED else Status(summary.status)
        entry.update(
            status=status,
            frames_in=summary.frames_in,
            frames_ok=summary.frames_ok,
            frames_failed=summary.frames_failed,
            fps=round(summary.fps, 2),
            latency_ms=summary.latency_ms,
            per_topic=summary.per_topic,
            accuracy=summary.accuracy or None,
            label_problems=summary.label_problems or None,
            error=(summary.errors[0] if summary.errors else summary.stopped) or None,
            output=summary.output or None,
        )
    entry["wall_s"] = round(time.perf_counter() - t0, 3)
    entry["worker_pid"] = os.getpid()
    return entry


def worker_task(item: Item, template: Any) -> dict[str, Any]:
    """A recording in a worker process, with the Detector it built once."""
    return process_one(item, template, DETECTOR, WORKER_CANCEL)


class RayWorker:
    """A Ray actor holding one Detector (built once, on the node Ray places it)."""

    def __init__(self, spec: Any) -> None:
        from graspbag.run.detector import Detector

        self.detector = Detector(spec)

    def process(self, item: Item, template: Any) -> dict[str, Any]:
        return process_one(item, template, self.detector)


def failed_entry(item: Item, why: str) -> dict[str, Any]:
    return {
        "recording": item.rel,
        "input": str(item.input),
        "output": None,
        "status": Status.FAILED,
        "error": why,
        "frames_in": 0,
        "frames_ok": 0,
        "frames_failed": 0,
    }
