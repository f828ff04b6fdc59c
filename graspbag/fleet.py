"""Many recordings: discovery by content, one output per recording, a resumable manifest, executors.

A fleet is a list of recordings (files, directories searched recursively, a list file) processed into
``OUT/<relative path>.graspbag.mcap`` (relative paths mirrored, so two ``run1.mcap`` in different
folders do not collide). ``OUT/fleet.json`` is rewritten atomically after each recording: input path,
size, mtime and a content fingerprint, output, status (``ok``, ``damaged``, ``failed``,
``interrupted``, ``skipped``), frame counts, frames/s, latency percentiles, the error line. With
``resume``, a recording whose fingerprint and finished output match the manifest is skipped.

Executors (no scheduler of our own): ``local`` (this process), ``processes`` (a
``concurrent.futures`` pool of worker processes, each building its :class:`~graspbag.pipeline.Detector`
once, CPU threads split between them), ``ray`` (actors on an existing Ray cluster, each holding one
Detector, resources declared so GPU workers land on GPU nodes; inputs and outputs must be on storage
every node sees). One failing recording never stops the others; a worker that dies mid-recording is
retried once, then reported as failed.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from graspbag.cancel import Cancel
from graspbag.errors import ConfigError, GraspbagError, OutputError
from graspbag.files import WriteFailed, write_atomic, write_image
from graspbag.recordings import MCAP_MAGIC, ROS1_MAGIC, short

FLEET_FORMAT = "graspbag-fleet 1"
MANIFEST = "fleet.json"
OUTPUT_SUFFIX = ".graspbag.mcap"
FINISHED = ("ok", "damaged")  #: statuses --resume does not redo


@dataclass(frozen=True, slots=True)
class Item:
    input: Path
    rel: str  #: the recording's path relative to the input it was found under
    output: Path


def _is_recording(path: Path) -> bool:
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    if not path.is_file() or path.name.endswith(OUTPUT_SUFFIX):
        return False
    try:
        with path.open("rb") as f:
            head = f.read(16)
    except OSError:
        return False
    return head.startswith(MCAP_MAGIC) or head.startswith(ROS1_MAGIC)


def discover(inputs: Sequence[Path], list_file: Path | None = None) -> list[tuple[Path, str]]:
    """(recording, relative path) for every recording in ``inputs`` and ``list_file`` (one path per
    line, ``#`` comments): files by content, ROS 2 bag directories as one recording (their files are not
    listed again), other directories searched recursively. graspbag outputs are left out."""
    paths = list(inputs)
    if list_file is not None:
        try:
            lines = list_file.read_text(encoding="utf-8").splitlines()
        except OSError as err:
            raise ConfigError(f"--from {list_file}: cannot read it: {err.strerror or err}") from err
        base = list_file.parent
        for line in lines:
            line = line.split("#", 1)[0].strip()
            if line:
                p = Path(line)
                paths.append(p if p.is_absolute() else base / p)
    found: dict[Path, str] = {}
    for p in paths:
        if not p.exists():
            raise ConfigError(f"{p}: no such file or directory")
        if _is_recording(p) or p.is_file():
            found.setdefault(p.resolve(), p.name)
            continue
        for root, dirs, files in os.walk(p, followlinks=False):
            r = Path(root)
            keep = []
            for d in sorted(dirs):
                if _is_recording(r / d):
                    found.setdefault((r / d).resolve(), str((r / d).relative_to(p)))
                else:
                    keep.append(d)
            dirs[:] = keep
            for name in sorted(files):
                f = r / name
                if _is_recording(f):
                    found.setdefault(f.resolve(), str(f.relative_to(p)))
    return sorted(((path, rel) for path, rel in found.items()), key=lambda x: x[1])


def plan(found: Sequence[tuple[Path, str]], out_dir: Path) -> list[Item]:
    """One output per recording: ``rel`` without ``.mcap``/``.bag`` plus ``.graspbag.mcap``, the suffix
    kept where dropping it would make two outputs collide."""

    def stem(rel: str) -> str:
        return rel.removesuffix(".mcap").removesuffix(".bag")

    counts: dict[str, int] = {}
    for _p, rel in found:
        counts[stem(rel)] = counts.get(stem(rel), 0) + 1
    items: list[Item] = []
    rels: set[str] = set()
    for path, rel in found:
        name = stem(rel) if counts[stem(rel)] == 1 else rel
        while name in rels:  # the same relative path under two inputs
            name = f"{name}~{len(rels)}"
        rels.add(name)
        items.append(Item(path, name, out_dir / f"{name}{OUTPUT_SUFFIX}"))
    return items


def fingerprint(path: Path) -> dict[str, Any]:
    """Size, mtime and a content hash (first and last MiB of every file, with the sizes): cheap on a
    week of logs, and it changes when a recording is rewritten or appended to."""
    from graspbag.recordings import files_read

    h = hashlib.blake2b(digest_size=16)
    size, mtime = 0, 0.0
    for f in files_read(path) if path.is_dir() else [path]:
        st = f.stat()
        size += st.st_size
        mtime = max(mtime, st.st_mtime)
        h.update(f.name.encode() + st.st_size.to_bytes(8, "little"))
        with f.open("rb") as fh:
            h.update(fh.read(1 << 20))
            if st.st_size > 2 << 20:
                fh.seek(-(1 << 20), os.SEEK_END)
                h.update(fh.read(1 << 20))
    return {"size": size, "mtime": round(mtime, 3), "fingerprint": h.hexdigest()}


# --- the manifest ----------------------------------------------------------------------------------------


@dataclass(slots=True)
class Manifest:
    path: Path
    entries: dict[str, dict[str, Any]] = field(default_factory=dict)

    @staticmethod
    def load(out_dir: Path) -> Manifest:
        path = out_dir / MANIFEST
        if not path.exists():
            return Manifest(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise OutputError(
                f"{path}: an unreadable fleet manifest ({err}); move it away to start afresh"
            ) from err
        if doc.get("format") != FLEET_FORMAT:
            raise OutputError(f"{path}: not a graspbag fleet manifest (format {doc.get('format')!r})")
        return Manifest(path, {e["recording"]: e for e in doc["recordings"]})

    def write(self) -> None:
        """Atomically: a temporary file beside it, then a rename; when that fails the last good manifest
        stays in place (:class:`~graspbag.files.WriteFailed`)."""
        doc = {"format": FLEET_FORMAT, "recordings": [self.entries[k] for k in sorted(self.entries)]}
        write_atomic(self.path, json.dumps(doc, indent=1, sort_keys=True) + "\n", "fleet manifest")


# --- one recording, in whichever process runs it ---------------------------------------------------------

_DETECTOR: Any = None  #: the worker process's Detector, built once by :func:`_init_worker`


def _in_worker() -> bool:
    import multiprocessing

    return multiprocessing.parent_process() is not None


_WORKER_CANCEL = Cancel()  #: a worker process's own token: its signal handlers set it


def _init_worker(spec: Any) -> None:
    """In each worker process: the Detector, built once, and signal handlers that cancel the recording
    in hand (the first signal: finish its output marked incomplete; a second: abort), as the CLI does."""
    global _DETECTOR
    import signal

    from graspbag.pipeline import Detector

    def handle(signum: int, frame: Any) -> None:
        if _WORKER_CANCEL.cancelled:
            _WORKER_CANCEL.abort(f"aborted by a second {signal.Signals(signum).name}")
        else:
            _WORKER_CANCEL.cancel(f"interrupted by {signal.Signals(signum).name}")

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handle)
    _DETECTOR = Detector(spec)


def _test_kill(item: Item) -> None:
    """Tests only: ``GRASPBAG_TEST_KILL_WORKER_ON=rel[:other]`` kills the worker that takes recording
    ``rel`` (once the output of recording ``other`` is being written, when named)."""
    rel, _, other = os.environ.get("GRASPBAG_TEST_KILL_WORKER_ON", "").partition(":")
    if rel != item.rel or not _in_worker():
        return
    name, deadline = f"{Path(other).name}{OUTPUT_SUFFIX}", time.monotonic() + 60
    while other and time.monotonic() < deadline and not (item.output.parent / name).exists():
        if any(item.output.parent.glob(f".{name}.*.part")):
            break
        time.sleep(0.01)
    os._exit(9)


def process_one(item: Item, template: Any, detector: Any, cancel: Cancel | None = None) -> dict[str, Any]:
    """Run one recording; never raises: the entry says how it ended."""
    from graspbag.pipeline import run

    _test_kill(item)
    t0 = time.perf_counter()
    entry: dict[str, Any] = {"recording": item.rel, "input": str(item.input), "output": str(item.output)}
    try:
        item.output.parent.mkdir(parents=True, exist_ok=True)
        summary = run(
            replace(template, input=item.input, output=item.output), cancel=cancel, detector=detector
        )
    except GraspbagError as err:
        from graspbag.errors import DamagedInput

        entry.update(
            status="damaged" if isinstance(err, DamagedInput) else "failed", error=short(str(err), 400)
        )
        entry.update(frames_in=0, frames_ok=0, frames_failed=0, output=None)
        if isinstance(err, WriteFailed) and err.filesystem_full:
            entry["output_filesystem_full"] = True
    except Exception as err:  # a bug or a resource error on one recording must not stop the fleet
        entry.update(
            status="failed",
            error=f"{type(err).__name__}: {short(str(err), 400)}",
            frames_in=0,
            frames_ok=0,
            frames_failed=0,
            output=None,
        )
    else:
        status = {"ok": "ok", "damaged": "damaged", "interrupted": "interrupted", "aborted": "interrupted"}[
            summary.status
        ]
        entry.update(
            status=status,
            frames_in=summary.frames_in,
            frames_ok=summary.frames_ok,
            frames_failed=summary.frames_failed,
            fps=round(summary.fps, 2),
            latency_ms=summary.latency_ms,
            per_topic=summary.per_topic,
            error=(summary.errors[0] if summary.errors else summary.stopped) or None,
            output=summary.output or None,
        )
    entry["wall_s"] = round(time.perf_counter() - t0, 3)
    entry["worker_pid"] = os.getpid()
    return entry


def _worker_task(item: Item, template: Any) -> dict[str, Any]:
    return process_one(item, template, _DETECTOR, _WORKER_CANCEL)


class _RayWorker:
    """A Ray actor holding one Detector (built once, on the node Ray places it)."""

    def __init__(self, spec: Any) -> None:
        from graspbag.pipeline import Detector

        self.detector = Detector(spec)

    def process(self, item: Item, template: Any) -> dict[str, Any]:
        return process_one(item, template, self.detector)


# --- the fleet -------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FleetConfig:
    out_dir: Path
    executor: str = "local"  #: local, processes, ray
    workers: int = 1
    ray_address: str | None = None  #: None: a local Ray; "auto": RAY_ADDRESS
    resume: bool = False
    gpus_per_worker: float = 0.0

    def __post_init__(self) -> None:
        if self.executor not in ("local", "processes", "ray"):
            raise ConfigError(f"unknown executor {self.executor!r}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")


@dataclass(slots=True)
class FleetSummary:
    entries: list[dict[str, Any]]
    wall_s: float
    manifest: Path
    #: why the fleet stopped taking recordings, or could not write its manifest or report (exit 1)
    write_failures: list[str] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(e["status"] == status for e in self.entries)

    @property
    def exit_code(self) -> int:
        if self.write_failures:
            return 1
        if self.count("interrupted"):
            return 4
        ran = [e for e in self.entries if e["status"] != "skipped"]
        if ran and all(e["status"] == "failed" for e in ran):
            return 1
        return 3 if self.count("failed") or self.count("damaged") else 0


Progress = Callable[[dict[str, Any], int, int], None]  #: (entry just finished, done, total)


def run_fleet(
    items: Sequence[Item],
    template: Any,
    spec: Any,
    config: FleetConfig,
    cancel: Cancel | None = None,
    progress: Progress | None = None,
) -> FleetSummary:
    """Process ``items`` with ``template`` (a RunConfig: its input and output are replaced per item)."""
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
            and old.get("status") in FINISHED + ("skipped",)
            and old.get("output")
            and Path(old["output"]).exists()
        ):
            entries[item.rel] = {
                **old,
                "status": "skipped",
                "previous_status": old.get("previous_status", old["status"]),
            }
        else:
            todo.append(item)
        entries.setdefault(
            item.rel,
            {
                "recording": item.rel,
                "input": str(item.input),
                "status": "interrupted",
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
        _local(todo, template, spec, cancel, finished)
    elif config.executor == "processes":
        _processes(todo, template, spec, config.workers, cancel, finished)
    else:
        _ray(todo, template, spec, config, cancel, finished)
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


def fingerprint_fields(entry: dict[str, Any]) -> dict[str, Any]:
    return {k: entry[k] for k in ("size", "mtime", "fingerprint") if k in entry}


def _local(
    todo: list[Item], template: Any, spec: Any, cancel: Cancel, finished: Callable[[dict[str, Any]], None]
) -> None:
    from graspbag.pipeline import Detector

    detector = Detector(spec)
    while todo and not cancel.cancelled:
        finished(process_one(todo.pop(0), template, detector, cancel))


def _processes(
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
        return ProcessPoolExecutor(n, mp_context=context, initializer=_init_worker, initargs=(spec,))

    # A broken pool SIGTERMs its other workers, which finish their recording marked incomplete: the
    # rerun replaces that output (the fleet refused outputs that existed before it started).
    again = replace(template, force=True)
    while (queue or suspects) and not cancel.cancelled:
        if suspects:
            item = suspects.pop(0)
            with pool(1) as alone:
                try:
                    finished(alone.submit(_worker_task, item, again).result())
                except BrokenProcessPool:
                    finished(
                        _failed(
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
                        running[many.submit(_worker_task, queue[0], template)] = queue[0]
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


def _failed(item: Item, why: str) -> dict[str, Any]:
    return {
        "recording": item.rel,
        "input": str(item.input),
        "output": None,
        "status": "failed",
        "error": why,
        "frames_in": 0,
        "frames_ok": 0,
        "frames_failed": 0,
    }


def _ray(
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
        )(_RayWorker)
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
                    finished(_failed(item, f"Ray: {type(err).__name__}: {short(str(err), 300)}"))
    finally:
        if started:
            ray.shutdown()


# --- the report ------------------------------------------------------------------------------------------


def write_report(summary: FleetSummary, out_dir: Path) -> Path:
    """``fleet.md``: a row per recording, totals, the slowest and most failing recordings, "no grasp"
    rates per topic, and ``fleet.png``: throughput per recording and the stage latency distributions."""
    rows = summary.entries
    total_in = sum(int(e.get("frames_in") or 0) for e in rows)
    total_ok = sum(int(e.get("frames_ok") or 0) for e in rows)
    lines = [
        "# graspbag fleet",
        "",
        f"{len(rows)} recordings: "
        + ", ".join(
            f"{summary.count(s)} {s}"
            for s in ("ok", "damaged", "failed", "interrupted", "skipped")
            if summary.count(s)
        )
        + f"; {total_ok} of {total_in} frames ok; {summary.wall_s:.1f} s.",
        "",
        "| recording | status | frames in | ok | failed | frames/s | p50 inference ms | error |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in rows:
        p50 = (e.get("latency_ms") or {}).get("inference", {}).get("p50", "")
        lines.append(
            f"| {e['recording']} | {e['status']} | {e.get('frames_in', '')} | {e.get('frames_ok', '')} | {e.get('frames_failed', '')} | {e.get('fps', '')} | {p50} | {(e.get('error') or '')[:120]} |"
        )
    ran = [e for e in rows if e.get("fps")]
    if ran:
        slow = sorted(ran, key=lambda e: e["fps"])[:3]
        lines += ["", "Slowest: " + ", ".join(f"{e['recording']} ({e['fps']} frames/s)" for e in slow)]
    failing = sorted((e for e in rows if e.get("frames_failed")), key=lambda e: -int(e["frames_failed"]))[:3]
    if failing:
        lines.append(
            "Most failing: " + ", ".join(f"{e['recording']} ({e['frames_failed']} frames)" for e in failing)
        )
    topics: dict[str, list[int]] = {}
    for e in rows:
        for topic, t in (e.get("per_topic") or {}).items():
            acc = topics.setdefault(topic, [0, 0])
            acc[0] += int(t.get("no_grasp", 0))
            acc[1] += int(t.get("frames_ok", 0))
    if topics:
        lines += ["", "| topic | frames ok | no grasp |", "|---|---|---|"]
        for topic, (none, ok) in sorted(topics.items()):
            lines.append(f"| {topic} | {ok} | {100 * none / ok:.1f} % |" if ok else f"| {topic} | 0 | |")
    png = _chart(rows, out_dir / "fleet.png")
    if png is not None:
        lines += ["", f"![throughput and stage latency]({png.name})"]
    path = out_dir / "fleet.md"
    write_atomic(path, "\n".join(lines) + "\n", "fleet report")
    return path


def _chart(rows: list[dict[str, Any]], path: Path) -> Path | None:
    """Two panels drawn with OpenCV: frames/s per recording, and p50/p95 per stage over recordings."""
    import cv2
    import numpy as np

    ran = [e for e in rows if e.get("fps")]
    if not ran:
        return None
    w, h = 900, 260 + 24 * len(ran)
    img = np.full((h, w, 3), 255, np.uint8)
    top = max(e["fps"] for e in ran)
    cv2.putText(
        img, "frames/s per recording", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA
    )
    for i, e in enumerate(ran):
        y = 32 + 24 * i
        bar = int(560 * e["fps"] / top)
        cv2.rectangle(img, (300, y), (300 + bar, y + 16), (200, 120, 40), -1)
        cv2.putText(
            img,
            f"{e['recording'][:38]}",
            (10, y + 13),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        cv2.putText(
            img,
            f"{e['fps']:.1f}",
            (305 + bar, y + 13),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    y0 = 50 + 24 * len(ran)
    cv2.putText(
        img,
        "stage latency over recordings, ms (p50 dark, p95 light)",
        (10, y0),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    stages = sorted({s for e in ran for s in (e.get("latency_ms") or {})})
    worst = max((v.get("p95", 0) for e in ran for v in (e.get("latency_ms") or {}).values()), default=1) or 1
    for k, stage in enumerate(stages):
        x = 20 + k * (w - 40) // max(1, len(stages))
        p50 = [e["latency_ms"][stage]["p50"] for e in ran if stage in (e.get("latency_ms") or {})]
        p95 = [e["latency_ms"][stage]["p95"] for e in ran if stage in (e.get("latency_ms") or {})]
        base = h - 30
        for values, colour, dx in ((p95, (240, 200, 160), 0), (p50, (160, 80, 20), 14)):
            for v in values:
                y = base - int(150 * v / worst)
                cv2.circle(img, (x + 30 + dx, y), 3, colour, -1, cv2.LINE_AA)
        cv2.putText(img, stage, (x, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    write_image(path, img, "fleet chart")
    return path
