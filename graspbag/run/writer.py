"""The writer stage: each batch ranked, every sink's messages built (frames in parallel) and written in
order, and the accounts of what was written."""

from __future__ import annotations

import itertools
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from graspbag.core.metric import Accuracy, score_frame
from graspbag.io.choices import Heatmaps
from graspbag.io.outputs import STAGES, OutputNames
from graspbag.io.recordings import short
from graspbag.model.inference import Predictor
from graspbag.run.cancel import Cancel
from graspbag.run.config import RunConfig
from graspbag.run.detector import Batch
from graspbag.run.reader import ByteBudget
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

if TYPE_CHECKING:
    from numpy.typing import NDArray


@dataclass(slots=True)
class Accounts:
    """What a run keeps of its frames once they are written: counts, stage times, the first errors."""

    frames_in: int = 0
    frames_ok: int = 0
    per_topic: dict[str, dict[str, int]] = field(default_factory=dict)
    times: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGES})
    cpu_ms: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CPU_STAGES, 0.0))
    errors: list[str] = field(default_factory=list)
    decoder_warnings: int = 0  #: frames decoded from damaged data (processed anyway)
    first_decoder_warning: str = ""
    accuracy: Accuracy = field(default_factory=Accuracy)  #: over the labelled frames
    accuracy_per_topic: dict[str, Accuracy] = field(default_factory=dict)
    image_sizes: dict[str, list[int]] = field(default_factory=dict)  #: each topic's first frame (w, h)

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
        if ok and r.frame is not None:
            self.image_sizes.setdefault(r.frame.topic, [r.frame.width_px, r.frame.height_px])
        if r.score is not None:
            self.accuracy.add(r.score)
            self.accuracy_per_topic.setdefault(r.message.channel.topic, Accuracy()).add(r.score)
        if ok:
            for stage in STAGES:
                if stage in r.times:
                    self.times[stage].append(r.times[stage])
            for stage, ms in r.cpu_ms.items():
                self.cpu_ms[stage] += ms
        elif len(self.errors) < 20 and r.error:
            self.errors.append(r.error)


class Writer(threading.Thread):
    """Owns the output file: ranks each batch, has every sink build its messages (on ``io_threads``
    threads, frames in parallel: OpenCV and the compressors release the GIL), and writes them in order."""

    def __init__(
        self,
        mcap: Any,
        names: OutputNames,
        config: RunConfig,
        predictor: Predictor,
        budget: ByteBudget,
        cancel: Cancel,
        io_threads: int,
    ) -> None:
        super().__init__(daemon=True, name="graspbag-writer")
        self.mcap, self.predictor, self.budget, self.cancel = mcap, predictor, budget, cancel
        self.inbox: queue.Queue[FrameResult | Batch | None] = queue.Queue(maxsize=64)
        self.accounts = Accounts()
        self.done = 0
        self.failure: BaseException | None = None
        self.copy = InputCopySink(mcap, names) if config.copy_input else None
        self.frame_sinks: list[Sink] = [
            AnnotationsSink(mcap, names, config.labels),
            HypothesesSink(mcap, names),
        ]
        self.heatmap = (
            HeatmapSink(mcap, names, config.heatmaps) if config.heatmaps is not Heatmaps.NONE else None
        )
        self.errors, self.latency = ErrorsSink(mcap, config.copy_input), LatencySink(mcap)
        self.io_threads = io_threads

    def send(self, item: FrameResult | Batch | None) -> None:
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
                results = item.results if isinstance(item, Batch) else [item]
                if isinstance(item, Batch):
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

    def _rank(self, batch: Batch, pool: Any) -> None:
        """Rank a batch, in as many chunks of frames as there are stage threads (a map's fit does not
        depend on what it is ranked with), and decode each frame's hypotheses into image pixels."""
        t0 = time.perf_counter()
        results, n = batch.results, len(batch.results)
        try:
            maps = np.ascontiguousarray(batch.maps.cpu().numpy())  # ranked on the CPU, as the heatmaps are
            maps = maps.reshape(n, batch.views, *maps.shape[1:])  # (B, N, M, m, m): each frame's views
            cuts = np.linspace(0, n, min(self.io_threads, n) + 1).astype(int)  # one part without a pool
            parts = [(results[a:b], maps[a:b]) for a, b in itertools.pairwise(cuts)]
            later = [pool.submit(self._rank_part, *part) for part in parts[1:]]
            cpu = self._rank_part(*parts[0]) + sum(f.result() for f in later)
        except Exception as err:  # a ranking failure loses this batch's frames, not the run
            for r in results:
                fail(r, f"ranking failed: {type(err).__name__}: {short(str(err))}")
            return
        per_frame = (time.perf_counter() - t0) * 1e3 / n
        for r in results:
            r.times["ranking"] = per_frame
            r.cpu_ms["ranking"] = cpu / n

    def _rank_part(self, results: list[FrameResult], maps: NDArray[np.float32]) -> float:
        """Rank some frames of a batch (any thread), each frame's views mapped back and pooled first;
        returns the thread CPU time it took, in ms."""
        c0 = time.thread_time()
        pooled = self.predictor.pool_batch(maps, [r.views for r in results], maps.shape[-1])
        ranked = self.predictor.rank(pooled)
        to_image = []
        for r in results:
            assert r.to_map is not None  # every frame of a batch was cropped
            to_image.append(r.to_map.inverse())
        for b, (r, hypotheses) in enumerate(zip(results, ranked.all_hypotheses(to_image), strict=True)):
            # a quality-map model's heatmap is its quality map, one for every hypothesis
            r.hypotheses, r.maps = hypotheses, pooled[b, :1] if self.predictor.one_heatmap else pooled[b]
            r.per_view = not self.predictor.averages_views
            if r.truths is not None:  # a labelled frame: judged as evaluate judges it
                r.score = score_frame([h.grasp for h in hypotheses], list(r.truths))
        return (time.thread_time() - c0) * 1e3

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
                fail(r, f"cannot build its output messages: {type(err).__name__}: {short(str(err))}")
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


def fail(r: FrameResult, why: str) -> None:
    """A frame that was decoded becomes an error record (``why`` after its topic and log time)."""
    if r.frame is not None:
        ch = r.message.channel
        r.error = f"{ch.topic} @ {r.message.log_time_ns} ns: {why}"
        r.frame = None
