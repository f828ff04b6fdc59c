"""``graspbag run``: a recording in, batched multi-hypothesis inference, an annotated MCAP out.

Three stages overlap: a reader thread deserialises each message and has it decoded and cropped (on
``io_threads`` stage threads, frames in order); the calling thread runs the network batch by batch; a
writer thread ranks each batch (GMM fits on the CPU, in one chunk per stage thread) and builds the
output messages through the sinks (:mod:`graspbag.run.sinks`, one per output topic; frames in parallel,
written in order) while the network works on the next batch.

What a run promises:

- every input frame is accounted for: ``frames_in = frames_ok + frames_failed``; a per-frame failure
  (corrupt image, unknown encoding, size mismatch, a message that cannot be built) becomes a record on
  ``/graspbag/errors`` and the run goes on;
- damaged input loses only what is damaged: the container skips what it cannot read, and every loss
  (and where reading stopped) is in the summary, the metadata and :attr:`RunSummary.damage`;
- memory is bounded: frames in flight between the stages are counted in bytes against
  ``max_inflight_bytes`` (a frame is released once written), so it stays flat in the frame count;
- the output is written under a temporary name and renamed when finished; a cancelled run (the
  :class:`Cancel` token: Ctrl-C or SIGTERM in the CLI) still finishes a valid file marked incomplete; an
  aborted run (a second signal) or a failed one leaves no file;
- the output is never one of the files the run reads.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import json
import math
import os
import queue
import tempfile
import threading
import time
from collections.abc import Callable, Generator, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch

from graspbag import __version__
from graspbag.core.ranking import RankingConfig
from graspbag.datasets.preprocess import PreprocessConfig, warp_image
from graspbag.errors import (
    ConfigError,
    DamagedInput,
    OutputError,
    RecordingError,
    UndecodableMessage,
    refuse_to_overwrite,
)
from graspbag.io.choices import Compression, Heatmaps, choice
from graspbag.io.images import FrameError, is_image_type, to_frame
from graspbag.io.outputs import STAGES, OutputNames, Sources, run_metadata
from graspbag.io.recordings import Container, RawMessage, Recording, files_read, open_recording, short
from graspbag.model.config import Precision
from graspbag.model.inference import Engine, Predictor, default_batch_size, resolve_device
from graspbag.model.precision import default_precision
from graspbag.run.cancel import Cancel
from graspbag.run.sinks import (
    CPU_STAGES,
    AnnotationsSink,
    Built,
    ErrorsSink,
    FrameResult,
    HeatmapSink,
    HypothesesSink,
    InputCopySink,
    LatencySink,
    Sink,
    attachment_name,
)
from graspbag.run.status import Status

if TYPE_CHECKING:
    from numpy.typing import NDArray

MAX_NAME_BYTES = 200  #: output file names (file systems allow 255, the temporary name adds to it)
MAX_INFLIGHT_BYTES = 512 * 2**20  #: default bound on the frames held between the stages


@dataclass(frozen=True, slots=True)
class RunConfig:
    input: Path
    output: Path
    checkpoint: Path | None = None  #: None: the shipped demo weights
    topics: tuple[str, ...] = ()  #: empty: every image topic
    #: None: :func:`~graspbag.model.inference.default_batch_size` of the device
    batch_size: int | None = None
    device: str = "auto"
    #: None: :func:`~graspbag.model.precision.default_precision` of the device
    precision: Precision | None = None
    roi: tuple[int, int, int] | None = None  #: square crop (x0, y0, side) in image pixels
    copy_input: bool = True
    start_ns: int | None = None
    end_ns: int | None = None
    force: bool = False
    engine: Engine = Engine.FUSED  #: how the forward pass runs (:class:`~graspbag.model.inference.Engine`)
    ranking: RankingConfig = field(default_factory=RankingConfig)
    max_inflight_bytes: int = MAX_INFLIGHT_BYTES
    #: the too-wide gate (pixels at the training crop's scale); None: the checkpoint's
    max_opening_px: float | None = None
    heatmaps: Heatmaps = Heatmaps.ALL
    compression: Compression = Compression.LZ4  #: the output is mostly JPEG bytes: lz4 is the cheap one
    io_threads: int | None = None  #: threads building the output messages; None: the cores the network leaves

    def __post_init__(self) -> None:
        if str(self.output) in ("", "."):
            raise ConfigError("the output path is empty; name an output file with -o")
        if self.batch_size is not None and self.batch_size < 1:
            raise ConfigError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.roi is not None:
            x0, y0, side = self.roi
            if side < 2 or x0 < 0 or y0 < 0:
                raise ConfigError(f"--roi {x0},{y0},{side}: X0 and Y0 must be >= 0 and SIDE >= 2 pixels")
        for name, value in (("--start", self.start_ns), ("--end", self.end_ns)):
            if value is not None and not 0 <= value < 2**63:
                raise ConfigError(f"{name} is outside the range of recording times (0 .. 2**63 ns)")
        if self.start_ns is not None and self.end_ns is not None and self.start_ns >= self.end_ns:
            raise ConfigError(f"--start ({self.start_ns} ns) must be before --end ({self.end_ns} ns)")
        if self.max_inflight_bytes < 1:
            raise ConfigError("the in-flight byte budget must be positive")
        object.__setattr__(self, "heatmaps", choice(Heatmaps, self.heatmaps, "--heatmaps"))
        object.__setattr__(self, "compression", choice(Compression, self.compression, "--compression"))
        if self.io_threads is not None and self.io_threads < 1:
            raise ConfigError(f"--io-threads must be >= 1, got {self.io_threads}")


@dataclass(slots=True)
class RunSummary:
    frames_in: int = 0
    frames_ok: int = 0
    frames_failed: int = 0
    complete: bool = False
    status: str = Status.OK.value
    wall_s: float = 0.0
    fps: float = 0.0
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    per_topic: dict[str, dict[str, int]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)  #: the first few, one line each
    stopped: str | None = None  #: where a damaged input stopped being readable
    damage: list[dict[str, Any]] = field(default_factory=list)  #: stretches of the input skipped as damaged
    output: str = ""  #: the file written; empty when none was (aborted, or cancelled before it existed)
    device: str = ""
    precision: str = ""
    warnings: list[str] = field(default_factory=list)
    inflight_peak_bytes: int = 0  #: the most frame memory held between the stages at once
    cpu_ms_per_frame: dict[str, float] = field(default_factory=dict)  #: thread CPU time outside the network

    @property
    def exit_code(self) -> int:
        return int(Status(self.status).exit_code)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__slots__}


def image_topics(rec: Recording, wanted: tuple[str, ...]) -> list[str]:
    stats = rec.topics()
    images = sorted({s.channel.topic for s in stats if is_image_type(s.channel.msgtype)})
    listing = ", ".join(f"{s.channel.topic} ({short(s.channel.msgtype, 80)})" for s in stats[:50]) or "none"
    if not wanted:
        # graspbag's own heatmaps are images too, but inputs only when asked for by name; every other
        # image topic is processed, one named like an output too (under a de-collided output name).
        own = _own_heatmaps(rec)
        inputs = [t for t in images if t not in own]
        if not inputs:
            if rec.damaged:
                raise DamagedInput(
                    f"{rec.path}: no image message could be read: the input is damaged: "
                    + "; ".join(rec.damage_report()[:3])
                )
            raise RecordingError(
                f"{rec.path}: no image topic; topics here: {listing}. Supported image types: "
                "sensor_msgs Image/CompressedImage, foxglove RawImage/CompressedImage"
            )
        return inputs
    missing = [t for t in wanted if t not in images]
    if missing:
        raise RecordingError(
            f"{rec.path}: --topic {short(missing[0], 200)} is not an image topic of this recording; "
            f"image topics: {', '.join(images) or 'none'}; all topics: {listing}"
        )
    return list(dict.fromkeys(wanted))


def _own_heatmaps(rec: Recording) -> set[str]:
    """The heatmap topics of a graspbag output (from its ``graspbag.run`` metadata; when that cannot be
    read, every ``/graspbag/.../heatmap`` topic); none for any other recording."""
    if rec.container is not Container.MCAP:
        return set()
    fallback = {
        s.channel.topic
        for s in rec.topics()
        if s.channel.topic.startswith("/graspbag/") and s.channel.topic.endswith("/heatmap")
    }
    try:
        meta = run_metadata(rec.path)
        if "graspbag.run" not in meta:
            return set()  # not a graspbag output: every image topic is an input
        prefixes = json.loads(meta["graspbag.run"].get("outputs", "{}")).values()
    except Exception:  # no summary or damaged metadata: go by the names
        return fallback
    return {f"{p}/heatmap" for p in prefixes}


# --- paths checked before anything is loaded ------------------------------------------------------------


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


# --- the stages ------------------------------------------------------------------------------------------


class _ByteBudget:
    """Bytes of frames in flight between the stages; the reader waits when they are over budget (one
    frame larger than the budget is let through alone)."""

    def __init__(self, limit: int) -> None:
        self.limit, self.used, self.peak, self.waiting = limit, 0, 0, False
        self._cond = threading.Condition()

    def acquire(self, n: int, cancel: Cancel) -> bool:
        with self._cond:
            while self.used > 0 and self.used + n > self.limit:
                if cancel.cancelled:
                    return False
                self.waiting = True
                self._cond.wait(0.1)
            self.waiting = False
            self.used += n
            self.peak = max(self.peak, self.used)
            return True

    def release(self, n: int) -> None:
        with self._cond:
            self.used -= n
            self._cond.notify_all()


@dataclass(slots=True)
class _Batch:
    results: list[FrameResult]
    maps: torch.Tensor  #: (B, M, m, m) on the model's device


@dataclass(slots=True)
class _Accounts:
    """What a run keeps of its frames once they are written: counts, stage times, the first errors."""

    frames_in: int = 0
    frames_ok: int = 0
    per_topic: dict[str, dict[str, int]] = field(default_factory=dict)
    times: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGES})
    cpu_ms: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CPU_STAGES, 0.0))
    errors: list[str] = field(default_factory=list)
    decoder_warnings: int = 0  #: frames decoded from damaged data (processed anyway)
    first_decoder_warning: str = ""

    def add(self, r: FrameResult) -> None:
        self.frames_in += 1
        ok = r.frame is not None
        self.frames_ok += ok
        t = self.per_topic.setdefault(
            r.message.channel.topic, {"frames_in": 0, "frames_ok": 0, "frames_failed": 0, "no_grasp": 0}
        )
        t["frames_in"] += 1
        t["frames_ok" if ok else "frames_failed"] += 1
        t["no_grasp"] += ok and not (r.hypotheses and r.hypotheses[0].valid)
        if ok and r.frame is not None and r.frame.warning:
            self.decoder_warnings += 1
            if not self.first_decoder_warning:
                ch = r.message.channel
                self.first_decoder_warning = f"{ch.topic} @ {r.message.log_time_ns} ns: {r.frame.warning}"
        if ok:
            for stage in STAGES:
                if stage in r.times:
                    self.times[stage].append(r.times[stage])
            for stage, ms in r.cpu_ms.items():
                self.cpu_ms[stage] += ms
        elif len(self.errors) < 20 and r.error:
            self.errors.append(r.error)


class _Writer(threading.Thread):
    """Owns the output file: ranks each batch, has every sink build its messages (on ``io_threads``
    threads, frames in parallel: OpenCV and the compressors release the GIL), and writes them in order."""

    def __init__(
        self,
        mcap: Any,
        names: OutputNames,
        config: RunConfig,
        predictor: Predictor,
        budget: _ByteBudget,
        cancel: Cancel,
        io_threads: int,
    ) -> None:
        super().__init__(daemon=True, name="graspbag-writer")
        self.mcap, self.predictor, self.budget, self.cancel = mcap, predictor, budget, cancel
        self.inbox: queue.Queue[FrameResult | _Batch | None] = queue.Queue(maxsize=64)
        self.accounts = _Accounts()
        self.done = 0
        self.failure: BaseException | None = None
        self.copy = InputCopySink(mcap, names) if config.copy_input else None
        self.frame_sinks: list[Sink] = [AnnotationsSink(mcap, names), HypothesesSink(mcap, names)]
        self.heatmap = (
            HeatmapSink(mcap, names, config.heatmaps) if config.heatmaps is not Heatmaps.NONE else None
        )
        self.errors, self.latency = ErrorsSink(mcap, config.copy_input), LatencySink(mcap)
        self.io_threads = io_threads

    def send(self, item: FrameResult | _Batch | None) -> None:
        """Queue work; if this thread died, raise its error instead of blocking forever."""
        while True:
            if self.failure is not None:
                raise self.failure
            if self.cancel.aborted and item is not None:
                return
            try:
                self.inbox.put(item, timeout=0.2)
                return
            except queue.Full:
                continue

    def run(self) -> None:
        pool = ThreadPoolExecutor(self.io_threads - 1, "graspbag-build") if self.io_threads > 1 else None
        try:
            while (item := self.inbox.get()) is not None:
                if self.cancel.aborted:
                    continue  # drain without writing: the output is going to be removed
                results = item.results if isinstance(item, _Batch) else [item]
                if isinstance(item, _Batch):
                    self._rank(item, pool)
                if pool is None or len(results) == 1:
                    for r in results:
                        self._write(r, self._build(r))
                else:
                    # The others build in the pool while this thread builds the first; writes stay in order.
                    later = [pool.submit(self._build, r) for r in results[1:]]
                    self._write(results[0], self._build(results[0]))
                    for r, f in zip(results[1:], later, strict=True):
                        self._write(r, f.result())
        except BaseException as err:  # an I/O error of the output itself: reported by the caller
            self.failure = err
        finally:
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)

    def _rank(self, batch: _Batch, pool: Any) -> None:
        """Rank a batch, in as many chunks of frames as there are stage threads (a map's fit does not
        depend on what it is ranked with), and decode each frame's hypotheses into image pixels."""
        t0 = time.perf_counter()
        results, n = batch.results, len(batch.results)
        try:
            maps = np.ascontiguousarray(batch.maps.cpu().numpy())  # ranked on the CPU, as the heatmaps are
            cuts = np.linspace(0, n, min(self.io_threads, n) + 1).astype(int)  # one part without a pool
            parts = [(results[a:b], maps[a:b]) for a, b in itertools.pairwise(cuts)]
            later = [pool.submit(self._rank_part, *part) for part in parts[1:]]
            cpu = self._rank_part(*parts[0]) + sum(f.result() for f in later)
        except Exception as err:  # a ranking failure loses this batch's frames, not the run
            for r in results:
                self._fail(r, f"ranking failed: {type(err).__name__}: {short(str(err))}")
            return
        per_frame = (time.perf_counter() - t0) * 1e3 / n
        for r in results:
            r.times["ranking"] = per_frame
            r.cpu_ms["ranking"] = cpu / n

    def _rank_part(self, results: list[FrameResult], maps: NDArray[np.float32]) -> float:
        """Rank some frames of a batch (any thread); returns the thread CPU time it took, in ms."""
        c0 = time.thread_time()
        ranked = self.predictor.rank(maps)
        to_image = []
        for r in results:
            assert r.to_map is not None  # every frame of a batch was cropped
            to_image.append(r.to_map.inverse())
        for b, (r, hypotheses) in enumerate(zip(results, ranked.all_hypotheses(to_image), strict=True)):
            r.hypotheses, r.maps = hypotheses, maps[b]
        return (time.thread_time() - c0) * 1e3

    def _fail(self, r: FrameResult, why: str) -> None:
        _fail(r, why)

    def _build(self, r: FrameResult) -> Built:
        """Every sink's messages of one frame (any thread); a failure makes the frame an error record."""
        t0, c0 = time.perf_counter(), time.thread_time()
        built: Built = []
        if r.frame is not None:
            try:
                built = [m for sink in self.frame_sinks for m in sink.build(r)]
                r.cpu_ms["annotations_hypotheses"] = (time.thread_time() - c0) * 1e3
                if self.heatmap is not None:
                    built += self.heatmap.build(r)
            except Exception as err:  # a frame whose messages cannot be built is an error record
                built = []
                self._fail(r, f"cannot build its output messages: {type(err).__name__}: {short(str(err))}")
        if r.frame is None:
            built = self.errors.build(r)
        r.times["write"] = (time.perf_counter() - t0) * 1e3
        return built

    def _write(self, r: FrameResult, built: Built) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        if self.copy is not None:
            for channel, log_time, data in self.copy.build(r):
                self.mcap.write(channel, log_time, data)
            if r.undecodable:  # kept outside every channel: the viewer would fail on these bytes
                self.mcap.attachment(attachment_name(r), r.message.log_time_ns, r.message.data)
            r.cpu_ms["input_copy"] = (time.thread_time() - c0) * 1e3
        c1 = time.thread_time()
        for channel, log_time, data in built:
            self.mcap.write(channel, log_time, data)
        r.times["write"] = r.times.get("write", 0.0) + (time.perf_counter() - t0) * 1e3
        if r.frame is not None:
            for channel, log_time, data in self.latency.build(r):
                self.mcap.write(channel, log_time, data)
            r.cpu_ms["write"] = (time.thread_time() - c1) * 1e3
        self.accounts.add(r)
        self.done += 1
        r.release()
        self.budget.release(r.nbytes)


def _fail(r: FrameResult, why: str) -> None:
    """A frame that was decoded becomes an error record (``why`` after its topic and log time)."""
    if r.frame is not None:
        ch = r.message.channel
        r.error = f"{ch.topic} @ {r.message.log_time_ns} ns: {why}"
        r.frame = None


def _frame_error(message: RawMessage, err: Exception, doing: str) -> str:
    """A frame's error record: graspbag's own errors say what is wrong; anything else is a library
    that choked on the bytes, named with what it was doing."""
    where = f"{message.channel.topic} @ {message.log_time_ns} ns"
    if isinstance(err, UndecodableMessage) and isinstance(err.__cause__, Exception):
        err = err.__cause__  # the record names the topic and time itself: the decoder's own words
    if isinstance(err, (FrameError, RecordingError)):
        return f"{where}: {short(str(err), 400)}"
    return f"{where}: cannot {doing} {short(message.channel.msgtype, 80)}: {type(err).__name__}: {short(str(err))}"


def _deserialise(rec: Recording, r: FrameResult) -> Any:
    """The message's fields (reader thread: deserialisers keep per-schema state); None on failure."""
    message = r.message
    c0 = time.thread_time()
    try:
        return rec.deserialise(message)
    except Exception as err:  # ours, or a deserialiser choking on corrupt bytes
        r.error = _frame_error(message, err, "deserialise")
        r.undecodable = True
    finally:
        r.cpu_ms["decode"] = (time.thread_time() - c0) * 1e3
    return None


def _decode(decoded: Any, r: FrameResult, pre: PreprocessConfig, roi: tuple[int, int, int] | None) -> None:
    """Pixels of the deserialised message, and the network input cropped from them (any thread); a
    failure is recorded on the result, never raised."""
    message = r.message
    t0, c0 = time.perf_counter(), time.thread_time()
    if r.error is None:
        try:
            r.frame = to_frame(message, decoded)
        except Exception as err:  # ours, or a decoder library choking on corrupt bytes
            r.error = _frame_error(message, err, "decode")
            r.undecodable = True
    t1, c1 = time.perf_counter(), time.thread_time()
    r.times["decode"] = (t1 - t0) * 1e3
    r.cpu_ms["decode"] = r.cpu_ms.get("decode", 0.0) + (c1 - c0) * 1e3
    if r.frame is None:
        return
    f = r.frame
    try:
        # the preprocessing of training and evaluation, exactly (graspbag.model.inference.prepare)
        to_input = pre.to_input(f.width_px, f.height_px, roi=roi)
        warped = warp_image(f.rgb, to_input, pre.input_px)
    except Exception as err:  # a frame the crop cannot be made of is an error record, not a lost frame
        r.frame = None
        r.error = f"{message.channel.topic} @ {message.log_time_ns} ns: cannot crop: {type(err).__name__}: {short(str(err))}"
        return
    r.pixels = np.ascontiguousarray(warped.transpose(2, 0, 1))
    r.to_map = pre.to_map(f.width_px, f.height_px, roi=roi)
    r.times["preprocess"] = (time.perf_counter() - t1) * 1e3
    r.cpu_ms["preprocess"] = (time.thread_time() - c1) * 1e3


def _infer(predictor: Predictor, batch: list[FrameResult]) -> _Batch:
    """The network on one batch (calling thread); ranking follows in the writer thread, overlapped."""
    t0 = time.perf_counter()
    pixels = torch.from_numpy(np.stack([r.pixels for r in batch]))  # type: ignore[misc]
    maps = predictor.maps(pixels)
    if maps.is_cuda:
        torch.cuda.synchronize()
    per_frame = (time.perf_counter() - t0) * 1e3 / len(batch)
    for r in batch:
        r.batch = len(batch)
        r.times["inference"] = per_frame
    return _Batch(batch, maps)


# --- the run ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DetectorSpec:
    """What a :class:`Detector` is built from (plain values: it travels to worker processes)."""

    checkpoint: Path | None = None  #: None: the shipped demo model
    device: str = "auto"
    precision: Precision | None = None
    engine: Engine = Engine.FUSED
    ranking: RankingConfig = field(default_factory=RankingConfig)
    max_opening_px: float | None = None
    threads: int | None = None  #: intra-op threads of the forward pass (None: torch's default)

    @staticmethod
    def of(config: RunConfig) -> DetectorSpec:
        return DetectorSpec(
            config.checkpoint,
            config.device,
            config.precision,
            config.engine,
            config.ranking,
            config.max_opening_px,
        )


class Detector:
    """A checkpoint made ready once: the network in its inference engine on its device, the
    preprocessing and the ranking configuration from the checkpoint's typed provenance. Reused for
    every recording of a run, a worker process or a Ray actor."""

    def __init__(self, spec: DetectorSpec) -> None:
        from graspbag.model.checkpoint import load_checkpoint
        from graspbag.model.shipped import demo_checkpoint, label_of

        if spec.threads is not None:
            torch.set_num_threads(spec.threads)
        self.spec = spec
        self.path = spec.checkpoint or demo_checkpoint()
        self.device = resolve_device(spec.device)
        self.ckpt = load_checkpoint(self.path)
        self.ranking = self.ckpt.ranking(spec.ranking, spec.max_opening_px)  # the model's maps and gate
        precision = default_precision(self.device) if spec.precision is None else spec.precision
        self.predictor = Predictor(
            self.ckpt.build_for(precision), self.device, precision, self.ranking, engine=spec.engine
        )
        self.pre = self.ckpt.preprocess()  #: the crop and sizes of training
        self.label = label_of(self.path, self.ckpt.provenance)
        self.predictor.rank(np.zeros((1, 1, 2, 2), np.float32))  # the kernels' library loads now


class _Reader(threading.Thread):
    """The reader stage: messages of the image topics, in file order, deserialised here and decoded
    and cropped ``io_threads`` frames ahead on a pool, handed on in order once the in-flight byte
    budget has room (the mirror of :class:`_Writer`). Never raises: a failure of the container is
    :attr:`failure`, and every frame read is handed on, after a cancel or a failure too."""

    def __init__(
        self,
        rec: Recording,
        topics: list[str],
        sources: Sources,
        names: OutputNames,
        config: RunConfig,
        pre: PreprocessConfig,
        budget: _ByteBudget,
        cancel: Cancel,
        io_threads: int,
        depth: int,
    ) -> None:
        super().__init__(daemon=True, name="graspbag-reader")
        self.rec, self.topics, self.sources, self.names = rec, topics, sources, names
        self.config, self.pre, self.budget, self.cancel, self.io_threads = (
            config,
            pre,
            budget,
            cancel,
            io_threads,
        )
        self.ready: queue.Queue[FrameResult | None] = queue.Queue(maxsize=depth)
        self.failure: str | None = None

    def run(self) -> None:
        decoding: collections.deque[tuple[FrameResult, Any]] = collections.deque()
        pool = ThreadPoolExecutor(self.io_threads, "graspbag-decode") if self.io_threads > 1 else None
        config = self.config
        try:
            for message in self.rec.messages(self.topics, config.start_ns, config.end_ns):
                if self.cancel.cancelled:
                    break
                if not is_image_type(message.channel.msgtype):
                    continue  # another type on an image topic: not a frame
                r = FrameResult(self._route(message))
                fields = _deserialise(self.rec, r)
                if pool is None:
                    _decode(fields, r, self.pre, config.roi)
                    self._admit(r)
                    continue
                decoding.append((r, pool.submit(_decode, fields, r, self.pre, config.roi)))
                if len(decoding) >= self.io_threads:
                    self._admit_decoded(*decoding.popleft())
        except BaseException as err:  # never mistaken for the end of the file
            self.failure = f"the reader failed: {type(err).__name__}: {short(str(err))}"
        finally:
            while decoding:
                self._admit_decoded(*decoding.popleft())
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
            self.ready.put(None)

    def _route(self, message: RawMessage) -> RawMessage:
        """The message under its source name; a source first seen here gets output names."""
        routed = self.sources.route(message)
        if routed is not message and routed.channel.topic not in self.names.prefixes:
            self.names.add(routed.channel.topic)
        return routed

    def _admit(self, r: FrameResult) -> None:
        """Hand a prepared frame on, in order, once the in-flight budget has room for it."""
        message = r.message
        r.nbytes = len(message.data) + sum(
            a.nbytes for a in (r.frame.rgb if r.frame else None, r.pixels) if a is not None
        )
        if not self.budget.acquire(r.nbytes, self.cancel):
            r.frame, r.error = None, f"{message.channel.topic} @ {message.log_time_ns} ns: interrupted"
            r.release()
            r.nbytes = 0
        self.ready.put(r)

    def _admit_decoded(self, r: FrameResult, job: Any) -> None:
        job.result()  # _decode records its failures on the frame; it does not raise
        self._admit(r)

    def drain(self) -> list[FrameResult]:
        """Everything still handed over until the reader stops (it stops soon after a cancel)."""
        items: list[FrameResult] = []
        while self.is_alive() or not self.ready.empty():
            try:
                item = self.ready.get(timeout=0.1)
            except queue.Empty:
                continue
            if item is not None:
                items.append(item)
        return items


def _batches(
    reader: _Reader,
    writer: _Writer,
    predictor: Predictor,
    batch_size: int,
    cancel: Cancel,
    progress: Callable[[int, int | None], None] | None,
    total: int,
    batch: list[FrameResult],
) -> None:
    """Frames from the reader into batches through the network and on to the writer, until the reader
    ends or the run is cancelled; ``batch`` holds the frames of the batch being filled (the caller
    accounts for them after a cancel or an interrupt)."""
    finished = False
    while not finished and not cancel.cancelled:
        try:
            item = reader.ready.get(timeout=0.05)
        except queue.Empty:
            # A partial batch goes now when the reader waits for memory the batch holds.
            if batch and reader.budget.waiting:
                writer.send(_infer(predictor, list(batch)))
                batch.clear()
            continue
        if item is None:
            finished = True
        elif item.frame is None:
            writer.send(item)
        else:
            batch.append(item)
        if batch and (len(batch) >= batch_size or finished):
            writer.send(_infer(predictor, list(batch)))
            batch.clear()
        if progress:
            progress(writer.done, total)


def run(
    config: RunConfig,
    progress: Callable[[int, int | None], None] | None = None,
    cancel: Cancel | None = None,
    detector: Detector | None = None,
) -> RunSummary:
    """Process one recording; see the module docstring. Raises only for unusable inputs or outputs,
    before an output exists; how the run ended is :attr:`RunSummary.status`. ``detector``: one built
    already (a fleet builds it once); else it is built from ``config``."""
    from graspbag.io.mcapwriter import McapOutput
    from graspbag.model.shipped import demo_checkpoint

    cancel = cancel or Cancel()
    ckpt_path = detector.path if detector is not None else config.checkpoint or demo_checkpoint()
    check_output_path(config.output, config.force, [*files_read(config.input), ckpt_path])
    detector = detector or Detector(DetectorSpec.of(config))
    batch_size = default_batch_size(detector.device) if config.batch_size is None else config.batch_size
    summary = RunSummary(device=str(detector.device), precision=str(detector.predictor.precision.value))
    if cancel.cancelled:  # a signal while the model was loading: nothing was written
        summary.status, summary.complete = Status.ABORTED.value, False
        return summary

    with _one_opencv_thread(), open_recording(config.input) as rec:
        topics = image_topics(rec, config.topics)
        total = sum(
            s.count for s in rec.topics() if s.channel.topic in topics and is_image_type(s.channel.msgtype)
        )
        if config.roi is not None:
            summary.warnings += _roi_warnings(rec, topics, config.roi)
        sources = Sources(rec.topics(), topics)
        names = OutputNames(sources.names)
        mcap = McapOutput(
            config.output, force=config.force, keep_partial=True, compression=config.compression
        )
        budget = _ByteBudget(config.max_inflight_bytes)
        io_threads = config.io_threads or default_io_threads(detector.device)
        writer = _Writer(mcap, names, config, detector.predictor, budget, cancel, io_threads)
        reader = _Reader(
            rec, topics, sources, names, config, detector.pre, budget, cancel, io_threads, 4 * batch_size
        )
        writer.start()
        t_start = time.perf_counter()
        reader.start()
        left: list[FrameResult] = []
        try:
            _batches(reader, writer, detector.predictor, batch_size, cancel, progress, total, left)
        except KeyboardInterrupt:  # a library caller without a cancel token: Ctrl-C cancels
            cancel.cancel()
        except BaseException:
            cancel.abort("failed")
            reader.drain()
            with contextlib.suppress(BaseException):
                writer.send(None)
            writer.join(timeout=30)
            mcap.close(keep=False)  # a failed run leaves no half-written file
            raise
        if cancel.cancelled:
            # Frames already read but not processed are accounted for as failed, not dropped.
            for r in left + reader.drain():
                _fail(r, "interrupted")
                writer.send(r)
        writer.send(None)
        writer.join()
        reader.join(timeout=10)
        if writer.failure is not None:
            mcap.close(keep=False)
            if isinstance(writer.failure, OutputError):  # a write that failed names the file already
                raise writer.failure
            raise OutputError(f"{config.output}: writing failed: {writer.failure}") from writer.failure
        if cancel.aborted:
            mcap.close(keep=False)
            summary.status, summary.output = Status.ABORTED.value, ""
            _account(summary, writer.accounts, time.perf_counter() - t_start)
            return summary
        _conclude(summary, writer, reader, rec, cancel, time.perf_counter() - t_start)
        summary.output = str(config.output)
        # At the end: the sources and names found while reading are all known now.
        mcap.metadata(
            "graspbag.run", _run_metadata(config, detector, rec, topics, sources, names, batch_size)
        )
        mcap.metadata("graspbag.overlays", names.overlays())
        mcap.metadata("graspbag.summary", {k: v for k, v in summary.as_dict().items() if v is not None})
        mcap.close(keep=True)
    return summary


def _conclude(
    summary: RunSummary, writer: _Writer, reader: _Reader, rec: Recording, cancel: Cancel, wall_s: float
) -> None:
    """The summary of a run that kept its output: accounts, damage, status."""
    summary.wall_s = wall_s
    summary.inflight_peak_bytes = reader.budget.peak
    _account(summary, writer.accounts, wall_s)
    summary.stopped = rec.stopped or reader.failure
    summary.damage = [loss.as_dict() for loss in rec.losses]
    if cancel.cancelled:
        summary.status = Status.INTERRUPTED.value
    elif summary.frames_failed or summary.stopped or summary.damage:
        summary.status = Status.DAMAGED.value
    summary.complete = summary.status == Status.OK.value


def _run_metadata(
    config: RunConfig,
    detector: Detector,
    rec: Recording,
    topics: list[str],
    sources: Sources,
    names: OutputNames,
    batch_size: int,
) -> dict[str, Any]:
    """The ``graspbag.run`` metadata: how the output was made, and its names."""
    ckpt, pre, predictor = detector.ckpt, detector.pre, detector.predictor
    return {
        "graspbag_version": __version__,
        "input": str(config.input),
        "container": rec.container.value,
        "topics": topics,
        "outputs": names.prefixes,
        "copies": {t: c for t, c in names.copies.items() if config.copy_input},
        "sources": sources.aliases,
        "checkpoint": str(detector.path),
        "checkpoint_sha256": ckpt.sha256,
        "model_config": ckpt.config.as_dict(),
        "model_label": detector.label,
        "ranking": detector.ranking.as_dict(),
        "preprocess": {
            "crop_px_at_480_rows": pre.crop_px,
            "input_px": pre.input_px,
            "map_px": ckpt.config.map_px,
            "roi": list(config.roi) if config.roi else None,
        },
        "device": str(detector.device),
        "precision": predictor.precision.value,
        "batch_size": str(batch_size),
        "engine": predictor.engine.value,
    }


@contextlib.contextmanager
def _one_opencv_thread() -> Iterator[None]:
    """OpenCV's own thread pool off during a run: the stage threads are the run's parallelism, and a
    pool's threads would spend CPU time that the per-stage accounting (thread CPU time) does not see."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _account(summary: RunSummary, acc: _Accounts, wall_s: float) -> None:
    summary.frames_in, summary.frames_ok = acc.frames_in, acc.frames_ok
    summary.frames_failed = acc.frames_in - acc.frames_ok
    summary.per_topic, summary.errors = acc.per_topic, acc.errors
    if acc.decoder_warnings:
        summary.warnings.append(
            f"{acc.decoder_warnings} frame(s) had damaged JPEG data that the decoder recovered from; "
            f"they were processed, but their images may be partly grey (first: {acc.first_decoder_warning})"
        )
    if acc.frames_ok:
        summary.cpu_ms_per_frame = {s: round(ms / acc.frames_ok, 3) for s, ms in acc.cpu_ms.items()}
    summary.fps = summary.frames_ok / wall_s if wall_s > 0 else 0.0
    for stage, values in acc.times.items():
        if values:
            p50, p95, p99 = np.percentile(values, [50, 95, 99])
            summary.latency_ms[stage] = {
                "p50": round(float(p50), 3),
                "p95": round(float(p95), 3),
                "p99": round(float(p99), 3),
            }


def _roi_warnings(rec: Recording, topics: list[str], roi: tuple[int, int, int]) -> list[str]:
    """--roi outside the first image of a topic is legal (the outside reads as black) but suspicious."""
    x0, y0, side = roi
    out: list[str] = []
    seen: set[str] = set()
    messages = rec.messages(topics)
    with contextlib.suppress(Exception):
        for message in messages:
            if message.channel.topic in seen or not is_image_type(message.channel.msgtype):
                continue
            seen.add(message.channel.topic)
            with contextlib.suppress(Exception):
                f = to_frame(message, rec.deserialise(message))
                if x0 + side > f.width_px or y0 + side > f.height_px:
                    out.append(
                        f"--roi {x0},{y0},{side} reaches outside the {f.width_px}x{f.height_px} images of "
                        f"{message.channel.topic}; the part outside is black"
                    )
            if len(seen) == len(topics):
                break
    if isinstance(messages, Generator):
        messages.close()  # now, not when collected: a late close would overwrite the run's loss record
    return out


def percentile_table(summary: RunSummary) -> list[str]:
    rows = [f"{'stage':<11}{'p50 ms':>10}{'p95 ms':>10}{'p99 ms':>10}"]
    for stage, v in summary.latency_ms.items():
        rows.append(f"{stage:<11}{v['p50']:>10.2f}{v['p95']:>10.2f}{v['p99']:>10.2f}")
    return rows


def default_io_threads(device: torch.device) -> int:
    """Threads for the output stages: on CUDA the CPU cores are free of the network (all but one, at
    most 8); on the CPU the network uses them all, so one."""
    cores = os.cpu_count() or 1
    return max(1, min(8, cores - 1)) if device.type == "cuda" else 1


def finite_seconds_to_ns(seconds: float, name: str) -> int:
    """``--start``/``--end`` seconds → ns, refusing NaN, infinities and times no recording has."""
    if not math.isfinite(seconds) or not 0 <= seconds < 2**63 / 1e9:
        raise ConfigError(f"{name} {seconds!r} is not a time in seconds since the epoch (0 .. 9.2e9)")
    return round(seconds * 1e9)
