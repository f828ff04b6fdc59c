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
import concurrent.futures
import contextlib
import os
import queue
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from graspbag import __version__
from graspbag.errors import ConfigError, Interrupted, OutputError
from graspbag.io.choices import Copy
from graspbag.io.images import is_image_type
from graspbag.io.labels import LabelIndex
from graspbag.io.outputs import OutputNames, Sources, copy_schema, schema_notes
from graspbag.io.recordings import RawMessage, Recording, files_read, open_recording
from graspbag.model.inference import Predictor
from graspbag.run.cancel import Cancel
from graspbag.run.config import RunConfig, RunSummary
from graspbag.run.depth import DepthPairs
from graspbag.run.detector import Batch, Detector, DetectorSpec, infer, inference_record
from graspbag.run.inputs import check_depth, depth_topic_of, image_topics, read_labels, roi_warnings
from graspbag.run.live import LiveView
from graspbag.run.paths import check_output_path
from graspbag.run.reader import ByteBudget, Reader
from graspbag.run.sinks import FrameResult
from graspbag.run.status import Status
from graspbag.run.writer import Accounts, Writer, fail


class _InFlight:
    """Batches through the network, up to ``predictor.in_flight`` at once (each from its own thread,
    an OpenVINO stream each), handed to the writer in the order they were read, frames that failed
    before the network among them; one at a time, the network runs on the calling thread."""

    def __init__(self, predictor: Predictor, writer: Writer) -> None:
        self.predictor, self.writer = predictor, writer
        self.limit = predictor.in_flight
        self.pool = (
            concurrent.futures.ThreadPoolExecutor(self.limit, thread_name_prefix="graspbag-network")
            if self.limit > 1
            else None
        )
        self.queued: collections.deque[concurrent.futures.Future[FrameResult | Batch]] = collections.deque()

    def send(self, batch: list[FrameResult]) -> None:
        if self.pool is None:
            self.writer.send(infer(self.predictor, batch))
            return
        while sum(not f.done() for f in self.queued) >= self.limit:
            self._hand_on_first()
        self.queued.append(self.pool.submit(infer, self.predictor, batch))

    def send_failed(self, item: FrameResult) -> None:
        """A frame that failed before the network: after the batches read before it."""
        if not self.queued:
            self.writer.send(item)
            return
        done: concurrent.futures.Future[FrameResult | Batch] = concurrent.futures.Future()
        done.set_result(item)
        self.queued.append(done)

    def collect(self, wait: bool = False) -> None:
        """Hand on what is done, in order (everything, waiting for the network, with ``wait``)."""
        while self.queued and (wait or self.queued[0].done()):
            self._hand_on_first()

    def _hand_on_first(self) -> None:
        item = self.queued[0].result()  # taken off only once it has come through (an interrupt keeps it)
        self.queued.popleft()
        self.writer.send(item)

    def close(self) -> None:
        """Wait for the batches still in the network (an interrupt or a failure left them) and hand on
        those that came through: every frame read reaches the writer, to be written or accounted for."""
        if self.pool is None:
            return
        self.pool.shutdown(wait=True)
        for done in self.queued:
            if done.exception() is None:
                self.writer.send(done.result())
        self.queued.clear()


def _batches(
    reader: Reader,
    writer: Writer,
    predictor: Predictor,
    batch_size: int,
    cancel: Cancel,
    progress: Callable[[int, int | None], None] | None,
    total: int,
    batch: list[FrameResult],
) -> None:
    """Frames from the reader into batches through the network and on to the writer, until the reader
    ends or the run is cancelled; ``batch`` holds the frames of the batch being filled (the caller
    accounts for them after a cancel or an interrupt; batches already in the network reach the writer)."""
    network = _InFlight(predictor, writer)
    finished = False
    try:
        while not finished and not cancel.cancelled:
            network.collect()
            try:
                item = reader.ready.get(timeout=0.05)
            except queue.Empty:
                # A partial batch goes now when the reader waits for memory the batches hold.
                if reader.budget.waiting:
                    network.collect(wait=True)
                    if batch:
                        network.send(list(batch))
                        batch.clear()
                continue
            if item is None:
                finished = True
            elif item.frame is None:
                network.send_failed(item)
            else:
                batch.append(item)
            if batch and (len(batch) >= batch_size or finished):
                network.send(list(batch))
                batch.clear()
            if progress:
                progress(writer.done, total)
        network.collect(wait=True)
    finally:
        network.close()


def run(
    config: RunConfig,
    progress: Callable[[int, int | None], None] | None = None,
    cancel: Cancel | None = None,
    detector: Detector | None = None,
    live: LiveView | None = None,
) -> RunSummary:
    """Process one recording; see the module docstring. Raises only for unusable inputs or outputs,
    before an output exists; how the run ended is :attr:`RunSummary.status`. ``detector``: one built
    already (a fleet builds it once); else it is built from ``config``. ``live``: a server that
    publishes everything written as it is written (``--live``)."""
    from graspbag.model.shipped import demo_checkpoint

    cancel = cancel or Cancel()
    ckpt_path = detector.path if detector is not None else config.checkpoint or demo_checkpoint()
    check_output_path(config.output, config.force, [*files_read(config.input), ckpt_path])
    detector = detector or Detector(DetectorSpec.of(config))
    check_depth(config, detector)
    batch_size = detector.batch_size if config.batch_size is None else config.batch_size
    summary = RunSummary(
        device=str(detector.device),
        precision=str(detector.predictor.precision.value),
        tta=detector.tta,
        tta_pooling=detector.pooling,
        refit_no_grasp=bool(detector.ranking.refit_no_grasp),
        in_flight=detector.in_flight,
    )
    if detector.engine_choice is not None:  # --engine auto: what it chose and why
        summary.engine_choice = detector.engine_choice.as_dict()
    if cancel.cancelled:  # a signal while the model was loading: nothing was written
        summary.status, summary.complete = Status.ABORTED.value, False
        return summary

    if live is not None:
        live.before_reading(str(config.input))
    with _one_opencv_thread(), contextlib.ExitStack() as opened:
        copy_notes: dict[str, str] = {}  #: copied topics whose schema the viewer would refuse
        try:  # the pre-passes: a cancel here ends the run with no output, as one during start-up does
            rec = opened.enter_context(open_recording(config.input, cancel))
            plan = pre_passes(rec, config, summary)
            mcap = _open_output(rec, config, plan, cancel, live, summary, copy_notes)
        except Interrupted:
            summary.status, summary.complete = Status.ABORTED.value, False
            return summary
        topics, sources, names, labels = plan.topics, plan.sources, plan.names, plan.labels
        budget = ByteBudget(config.max_inflight_bytes)
        io_threads = config.io_threads or default_io_threads(detector.device)
        pairs = (
            None if config.depth_topic is None else DepthPairs(config.depth_topic, config.depth_tolerance_ns)
        )
        writer = Writer(mcap, names, config, detector.predictor, budget, cancel, io_threads)
        reader = Reader(
            rec,
            topics,
            sources,
            names,
            config,
            detector.pre,
            budget,
            cancel,
            io_threads,
            4 * batch_size,
            tta=detector.tta,
            labels=labels if len(labels) else None,
            pairs=pairs,
        )
        writer.start()
        t_start = time.perf_counter()
        reader.start()
        left: list[FrameResult] = []
        try:
            _batches(reader, writer, detector.predictor, batch_size, cancel, progress, plan.total, left)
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
                fail(r, "interrupted")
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
        if pairs is not None:
            summary.depth = pairs.record()
        labels.finish()
        if writer.copy is not None:
            copy_notes.update(writer.copy.schema_notes)
        summary.warnings += schema_notes(copy_notes)
        summary.label_topics, summary.label_problems = labels.topics, labels.problems.as_dict()
        summary.output = str(config.output)
        # At the end: the sources and names found while reading are all known now.
        mcap.metadata(
            "graspbag.run", _run_metadata(config, detector, rec, topics, sources, names, batch_size)
        )
        mcap.metadata("graspbag.overlays", names.overlays())
        mcap.metadata("graspbag.summary", {k: v for k, v in summary.as_dict().items() if v is not None})
        mcap.close(keep=True)
    if live is not None:  # after the file is closed: the output is the same with and without --live
        live.status(state=f"finished: {summary.frames_ok} of {summary.frames_in} frames ok")
        summary.live = live.record()
    return summary


@dataclass(slots=True)
class RunPlan:
    """What the pre-passes found: the image topics, their frame count, the ground truth, the names."""

    topics: list[str]
    total: int
    labels: LabelIndex
    label_messages: list[RawMessage]
    sources: Sources
    names: OutputNames


def pre_passes(rec: Recording, config: RunConfig, summary: RunSummary) -> RunPlan:
    """The passes over the input before the output exists (each bounded and cancellable: the reader's):
    the image topics (graspbag's own heatmaps left out), the frame count, the ROI check, the labels."""
    topics = [t for t in image_topics(rec, config.topics) if t != config.depth_topic]
    if config.depth_topic is not None:
        depth_topic_of(rec, config.depth_topic)
        if not topics:
            raise ConfigError(
                f"--depth-topic {config.depth_topic} is the only image topic chosen: name the colour camera's "
                "topic with --topic (the depth images are paired with its frames)"
            )
    total = sum(
        s.count for s in rec.topics() if s.channel.topic in topics and is_image_type(s.channel.msgtype)
    )
    if config.roi is not None:
        summary.warnings += roi_warnings(rec, topics, config.roi)
    labels, label_messages = read_labels(rec, topics)
    sources = Sources(rec.topics(), topics)
    return RunPlan(topics, total, labels, label_messages, sources, OutputNames(sources.names))


def _open_output(
    rec: Recording,
    config: RunConfig,
    plan: RunPlan,
    cancel: Cancel,
    live: LiveView | None,
    summary: RunSummary,
    copy_notes: dict[str, str],
) -> Any:
    """The output, opened under its temporary name, with the copies that go before the frames: the
    label messages and, with ``--copy all``, every other topic (a failure leaves no file)."""
    from graspbag.io.mcapwriter import McapOutput

    mcap = McapOutput(
        config.output, force=config.force, keep_partial=True, compression=config.compression, mirror=live
    )
    try:
        if config.copy_input:  # the ground truth goes with the images it labels
            _copy_raw(mcap, plan.label_messages, copy_notes)
        if config.copy is Copy.ALL:
            summary.copied_topics = _copy_the_rest(
                rec, mcap, plan.topics, plan.labels.topics, config, cancel, copy_notes
            )
    except BaseException:
        mcap.close(keep=False)  # a failed or interrupted copy (disk full, say) leaves no file
        raise
    return mcap


def _copy_raw(mcap: Any, messages: Iterable[RawMessage], notes: dict[str, str]) -> None:
    """Input messages byte for byte on channels of their own topic, schema and encoding (a schema the
    viewer refuses replaced where graspbag knows the type's: :func:`copy_schema`, noted in ``notes``)."""
    for m in messages:
        ch = m.channel
        schema, note = copy_schema(ch)
        if note is not None:
            notes[ch.topic] = note
        channel = mcap.raw_channel(ch.topic, ch.encoding, ch.written_schema_name, ch.schema_encoding, schema)
        mcap.write(channel, m.log_time_ns, m.data)


def _copy_the_rest(
    rec: Recording,
    mcap: Any,
    images: list[str],
    labels: list[str],
    config: RunConfig,
    cancel: Cancel,
    notes: dict[str, str],
) -> list[str]:
    """``--copy all``: every input topic but the images and labels (copied with the frames) and
    graspbag's own namespace (an output run again would collide with the new one), in the run's time
    range, before the frames; the topics copied. A cancel raises :class:`Interrupted` (the scan's)."""
    skip = set(images) | set(labels)
    rest = sorted(
        {
            s.channel.topic
            for s in rec.topics()
            if s.channel.topic not in skip and not s.channel.topic.startswith("/graspbag")
        }
    )

    if not rest:
        return rest
    messages = rec.messages(rest, config.start_ns, config.end_ns)
    try:
        _copy_raw(mcap, messages, notes)
    finally:
        if isinstance(messages, Generator):  # now: a late close would overwrite the main pass's loss record
            messages.close()
    return rest


def _conclude(
    summary: RunSummary, writer: Writer, reader: Reader, rec: Recording, cancel: Cancel, wall_s: float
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
        "model": detector.model_record(),
        "ranking": detector.ranking.as_dict(),
        "preprocess": {
            "crop_px_at_480_rows": pre.crop_px,
            "input_px": pre.input_px,
            "map_px": ckpt.config.map_px,
            "roi": list(config.roi) if config.roi else None,
            # a JPEG frame is decoded at the largest of 1/8, 1/4, 1/2 that divides its sides and keeps the
            # crop at least input_px on a side (libjpeg-turbo's DCT scaling), unless --full-decode
            "jpeg_decode": "full" if config.full_decode else "reduced where the crop allows",
        },
        "device": str(detector.device),
        "precision": predictor.precision.value,
        "batch_size": str(batch_size),
        "engine": predictor.engine.value,
        **({"engine_choice": detector.engine_choice.as_dict()} if detector.engine_choice else {}),
        "inference": inference_record(detector),
        "batches_in_flight": {"n": detector.in_flight, "why": detector.in_flight_why},
        **(
            {"depth": {"topic": config.depth_topic, "tolerance_ms": config.depth_tolerance_ns / 1e6}}
            if config.depth_topic
            else {}
        ),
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


def _account(summary: RunSummary, acc: Accounts, wall_s: float) -> None:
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
    summary.image_sizes = acc.image_sizes
    if acc.accuracy.frames:
        summary.accuracy = acc.accuracy.as_dict()
        summary.accuracy_per_topic = {t: a.as_dict() for t, a in acc.accuracy_per_topic.items()}
    for stage, values in acc.times.items():
        if values:
            p50, p95, p99 = np.percentile(values, [50, 95, 99])
            summary.latency_ms[stage] = {
                "p50": round(float(p50), 3),
                "p95": round(float(p95), 3),
                "p99": round(float(p99), 3),
            }


def default_io_threads(device: torch.device) -> int:
    """Threads for the output stages: on CUDA the CPU cores are free of the network (all but one, at
    most 8); on the CPU the network uses them all, so one."""
    cores = os.cpu_count() or 1
    return max(1, min(8, cores - 1)) if device.type == "cuda" else 1
