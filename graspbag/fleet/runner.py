"""Many recordings: discovery by content, one output per recording, a resumable manifest, executors.

A fleet is a list of recordings (files, directories searched recursively, a list file) processed into
``OUT/<relative path>.graspbag.mcap`` (relative paths mirrored, so two ``run1.mcap`` in different
folders do not collide). ``OUT/fleet.json`` is rewritten atomically after each recording: input path,
size, mtime and a content fingerprint, output, status (``ok``, ``damaged``, ``failed``,
``interrupted``, ``skipped``), frame counts, frames/s, latency percentiles, the error line. With
``resume``, a recording whose fingerprint and finished output match the manifest is skipped.

Executors (no scheduler of our own): ``local`` (this process), ``processes`` (a
``concurrent.futures`` pool of worker processes, each building its :class:`~graspbag.run.pipeline.Detector`
once, CPU threads split between them), ``ray`` (actors on an existing Ray cluster, each holding one
Detector, resources declared so GPU workers land on GPU nodes; inputs and outputs must be on storage
every node sees). One failing recording never stops the others; a worker that dies mid-recording is
retried once, then reported as failed.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from graspbag.errors import ConfigError
from graspbag.fleet import executors
from graspbag.fleet.manifest import (
    FleetConfig,
    FleetSummary,
    Item,
    Manifest,
    Progress,
    fingerprint,
    fingerprint_fields,
)
from graspbag.fleet.report import write_report
from graspbag.io.files import WriteFailed
from graspbag.run.cancel import Cancel
from graspbag.run.status import FINISHED, Status


def run_fleet(
    items: Sequence[Item],
    template: Any,
    spec: Any,
    config: FleetConfig,
    cancel: Cancel | None = None,
    progress: Progress | None = None,
    live: Any = None,
) -> FleetSummary:
    """Process ``items`` with ``template`` (a RunConfig: its input and output are replaced per item);
    ``live`` (``--live``, the local executor only) publishes every recording's output in turn."""
    if live is not None and config.executor != "local":
        raise ConfigError(
            f"--live serves from this process; with the {config.executor} executor the recordings are "
            "written in other processes: run without --workers/--ray to watch them live"
        )
    cancel = cancel or Cancel()
    t0 = time.perf_counter()
    manifest = Manifest.load(config.out_dir)
    todo: list[Item] = []
    entries: dict[str, dict[str, Any]] = {}
    for item in items:
        fp = fingerprint(item.input)
        old = manifest.entries.get(item.rel)
        if (
            config.resume
            and old
            and old.get("fingerprint") == fp["fingerprint"]
            and old.get("status") in (*FINISHED, Status.SKIPPED)
            and old.get("output")
            and Path(old["output"]).exists()
        ):
            entries[item.rel] = {
                **old,
                "status": Status.SKIPPED,
                "previous_status": old.get("previous_status", old["status"]),
            }
        else:
            todo.append(item)
        entries.setdefault(
            item.rel,
            {
                "recording": item.rel,
                "input": str(item.input),
                "status": Status.INTERRUPTED,
                "error": "not started",
            },
        )
        entries[item.rel].update(fp)
    fingerprints = {item.rel: fingerprint_fields(entries[item.rel]) for item in items}

    done = [len(items) - len(todo)]
    failures: list[str] = []

    def stop_taking(why: str) -> None:
        """No new recordings (the executors take from ``todo``); those left stay "not started", so a
        --resume after the cause is fixed runs them."""
        failures.append(why)
        for item in todo:
            entries[item.rel]["error"] = f"not started: {why}"
        todo.clear()

    def finished(entry: dict[str, Any]) -> None:
        entry.update(fingerprints[entry["recording"]])
        entries[entry["recording"]] = entry
        manifest.entries[entry["recording"]] = entry
        if entry.pop("output_filesystem_full", False) and not failures:
            stop_taking(f"the output file system is full: {entry['error']}")
        try:
            manifest.write()
        except WriteFailed as err:  # the last manifest written stays in place: --resume reads it
            if not failures:
                stop_taking(str(err))
        done[0] += 1
        if progress:
            progress(entry, done[0], len(items))

    for rel, e in entries.items():
        manifest.entries[rel] = e
    manifest.write()
    if config.executor == "local":
        executors.local(todo, template, spec, cancel, finished, live)
    elif config.executor == "processes":
        executors.processes(todo, template, spec, config.workers, cancel, finished)
    else:
        executors.ray_actors(todo, template, spec, config, cancel, finished)
    for item in items:  # a worker killed mid-write leaves its temporary output; no worker runs now
        for part in item.output.parent.glob(f".{item.output.name[:200]}.*.part"):
            with contextlib.suppress(OSError):
                part.unlink()
    summary = FleetSummary([entries[i.rel] for i in items], time.perf_counter() - t0, manifest.path, failures)
    try:
        write_report(summary, config.out_dir)
    except WriteFailed as err:
        summary.write_failures.append(str(err))
    return summary
