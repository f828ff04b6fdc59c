"""Where a fleet's recordings run, behind one call shape ``(todo, template, spec, ..., cancel, finished)``:
this process, a pool of worker processes (a worker that dies is retried alone), or Ray actors."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from graspbag.errors import ConfigError
from graspbag.fleet import worker
from graspbag.fleet.manifest import FleetConfig, Item
from graspbag.fleet.worker import RayWorker, failed_entry, process_one
from graspbag.io.recordings import short
from graspbag.run.cancel import Cancel


def local(
    todo: list[Item],
    template: Any,
    spec: Any,
    cancel: Cancel,
    finished: Callable[[dict[str, Any]], None],
    live: Any = None,
) -> None:
    """In this process, one recording after another (``live``: one server serves them all in turn)."""
    from graspbag.run.detector import Detector

    detector = Detector(spec)
    while todo and not cancel.cancelled:
        finished(process_one(todo.pop(0), template, detector, cancel, live))


def processes(
    todo: list[Item],
    template: Any,
    spec: Any,
    workers: int,
    cancel: Cancel,
    finished: Callable[[dict[str, Any]], None],
) -> None:
    """A pool of ``workers`` processes, one recording each at a time. When a worker dies, the pool
    breaks and every recording in flight fails with it: those are then run again one at a time, each in
    a fresh process, so only the recording that kills its worker is reported as failed."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    spec = replace(spec, threads=max(1, (os.cpu_count() or 1) // workers))  # N x threads <= cores
    context = multiprocessing.get_context("spawn")
    queue, suspects = todo, list[Item]()  # the fleet empties todo to stop taking recordings

    def pool(n: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(n, mp_context=context, initializer=worker.init_worker, initargs=(spec,))

    # A broken pool SIGTERMs its other workers, which finish their recording marked incomplete: the
    # rerun replaces that output (the fleet refused outputs that existed before it started).
    again = replace(template, force=True)
    while (queue or suspects) and not cancel.cancelled:
        if suspects:
            item = suspects.pop(0)
            with pool(1) as alone:
                try:
                    finished(alone.submit(worker.worker_task, item, again).result())
                except BrokenProcessPool:
                    finished(
                        failed_entry(
                            item,
                            "the worker process died while processing it (twice: once with others, once alone)",
                        )
                    )
            continue
        with pool(workers) as many:
            forwarded = False
            running: dict[Future[dict[str, Any]], Item] = {}
            while queue or running:
                broken = False
                while queue and len(running) < workers and not cancel.cancelled:
                    try:
                        running[many.submit(worker.worker_task, queue[0], template)] = queue[0]
                    except BrokenProcessPool:  # a worker died since the last wait: the pool takes no more
                        broken = True
                        if not running:  # nothing of ours is in flight to blame: this one goes alone
                            suspects.append(queue.pop(0))
                        break
                    queue.pop(0)
                if not running:
                    break
                if cancel.cancelled and not forwarded:
                    forwarded = True
                    _forward(many, cancel)
                # A broken pool fails everything in flight at once: wait for all of it then.
                done, _ = (
                    wait(running, timeout=60)
                    if broken
                    else wait(running, timeout=0.5, return_when=FIRST_COMPLETED)
                )
                for f in done:
                    item = running.pop(f)
                    try:
                        finished(f.result())
                    except BrokenProcessPool:
                        broken = True
                        suspects.append(item)
                if broken:
                    suspects += list(running.values())
                    break


def _forward(pool: Any, cancel: Cancel) -> None:
    """Pass a cancel on to the workers. A Ctrl-C in a terminal reaches them already (the whole process
    group gets it); a SIGTERM to this process does not, so it is sent on as SIGTERM."""
    import signal

    if "SIGINT" in cancel.reason:
        return
    for pid in list(getattr(pool, "_processes", {}) or {}):  # concurrent.futures keeps them by pid
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGTERM)


def ray_actors(
    todo: list[Item],
    template: Any,
    spec: Any,
    config: FleetConfig,
    cancel: Cancel,
    finished: Callable[[dict[str, Any]], None],
) -> None:
    try:
        import ray
    except ImportError as err:
        raise ConfigError("--ray needs Ray: pip install -e '.[ray]' (or pip install ray)") from err
    address = os.environ.get("RAY_ADDRESS") if config.ray_address == "auto" else config.ray_address
    started = not ray.is_initialized()
    if started:
        ray.init(
            address=address or None, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True
        )
    try:
        cpus = (
            max(1.0, float(ray.cluster_resources().get("CPU", 1)) / config.workers)
            if config.gpus_per_worker == 0
            else 1.0
        )
        worker = ray.remote(
            num_cpus=cpus, num_gpus=config.gpus_per_worker, max_restarts=1, max_task_retries=1
        )(RayWorker)
        spec = replace(spec, threads=max(1, int(cpus)))
        actors: list[Any] = [worker.remote(spec) for _ in range(config.workers)]
        pending = todo  # the fleet empties it to stop taking recordings
        running: dict[Any, tuple[Item, Any]] = {}
        idle = list(actors)
        while (pending or running) and not (cancel.cancelled and not running):
            while idle and pending and not cancel.cancelled:
                actor, item = idle.pop(), pending.pop(0)
                running[actor.process.remote(item, template)] = (item, actor)
            ready, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
            for ref in ready:
                item, actor = running.pop(ref)
                idle.append(actor)
                try:
                    finished(ray.get(ref))
                except Exception as err:  # the actor died beyond its restart, or the task raised
                    finished(failed_entry(item, f"Ray: {type(err).__name__}: {short(str(err), 300)}"))
    finally:
        if started:
            ray.shutdown()
