"""The reader stage: messages deserialised, decoded and cropped ahead of the network, handed on in
order within the in-flight byte budget (:class:`ByteBudget`)."""

from __future__ import annotations

import collections
import functools
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from numpy.typing import NDArray

from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.errors import Interrupted, RecordingError, UndecodableMessage
from graspbag.io.images import FrameError, fields_of, is_image_type, to_depth_frame, to_frame
from graspbag.io.labels import LabelIndex, inside
from graspbag.io.outputs import OutputNames, Sources
from graspbag.io.recordings import RawMessage, Recording, short
from graspbag.model.inference import tta_views, view_pixels, with_depth
from graspbag.run.cancel import Cancel
from graspbag.run.config import RunConfig
from graspbag.run.depth import DepthPairs
from graspbag.run.sinks import FrameResult


def _stamp(message: RawMessage, fields: Any) -> int:
    """A frame's stamp for pairing (the header's; the log time when it has none or does not decode)."""
    if fields is not None:
        try:
            stamp = fields_of(message, fields).stamp_ns
        except FrameError:
            return message.log_time_ns
        if stamp > 0:
            return stamp
    return message.log_time_ns


class ByteBudget:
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


def _frame_error(message: RawMessage, err: Exception, doing: str) -> str:
    """A frame's error record: graspbag's own errors say what is wrong; anything else is a library
    that choked on the bytes, named with what it was doing."""
    where = f"{message.channel.topic} @ {message.log_time_ns} ns"
    if isinstance(err, UndecodableMessage) and isinstance(err.__cause__, Exception):
        err = err.__cause__  # the record names the topic and time itself: the decoder's own words
    if isinstance(err, (FrameError, RecordingError)):
        return f"{where}: {short(str(err), 400)}"
    return f"{where}: cannot {doing} {short(message.channel.msgtype, 80)}: {type(err).__name__}: {short(str(err))}"


def deserialise_frame(rec: Recording, r: FrameResult) -> Any:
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


def decode_frame(
    decoded: Any,
    r: FrameResult,
    pre: PreprocessConfig,
    roi: tuple[int, int, int] | None,
    tta: int,
    reduce: bool = True,
) -> None:
    """Pixels of the deserialised message, and the network input cropped from them (any thread); a
    JPEG decoded at the reduced scale its crop allows (``reduce``; :meth:`PreprocessConfig.decode_scale`);
    a failure is recorded on the result, never raised."""
    message = r.message
    t0, c0 = time.perf_counter(), time.thread_time()
    if r.error is None:
        try:
            r.frame = to_frame(
                message, decoded, functools.partial(pre.decode_scale, roi=roi) if reduce else None
            )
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
        # the preprocessing of training and evaluation (graspbag.model.inference.prepare), exactly for a
        # frame decoded at full size; a reduced JPEG decode is warped through its pixels' place in the image
        views = tta_views(pre, f.width_px, f.height_px, tta, roi)
        pixels: NDArray[Any] = view_pixels(f.rgb, views, pre.input_px, f.to_image if f.scale > 1 else None)
    except Exception as err:  # a frame the crop cannot be made of is an error record, not a lost frame
        r.frame = None
        r.error = f"{message.channel.topic} @ {message.log_time_ns} ns: cannot crop: {type(err).__name__}: {short(str(err))}"
        return
    if r.depth is not None:  # a model that sees depth: depth (metres) then the RGB, float32
        try:
            size = (f.height_px, f.width_px)
            pixels = with_depth(r.depth, size, pixels, [v.to_input for v in views], pre.input_px)
            r.depth = None  # in the network input now
        except FrameError as err:
            r.frame, r.error = None, f"{message.channel.topic} @ {message.log_time_ns} ns: {err}"
            return
    r.pixels, r.views, r.to_map = pixels, views, views[0].to_map
    r.times["preprocess"] = (time.perf_counter() - t1) * 1e3
    r.cpu_ms["preprocess"] = (time.thread_time() - c1) * 1e3


class Reader(threading.Thread):
    """The reader stage: messages of the image topics, in file order, deserialised here and decoded
    and cropped ``io_threads`` frames ahead on a pool, handed on in order once the in-flight byte
    budget has room (the mirror of :class:`Writer`). Never raises: a failure of the container is
    :attr:`failure`, and every frame read is handed on, after a cancel or a failure too."""

    def __init__(
        self,
        rec: Recording,
        topics: list[str],
        sources: Sources,
        names: OutputNames,
        config: RunConfig,
        pre: PreprocessConfig,
        budget: ByteBudget,
        cancel: Cancel,
        io_threads: int,
        depth: int,
        tta: int = 1,
        labels: LabelIndex | None = None,
        pairs: DepthPairs | None = None,
    ) -> None:
        super().__init__(daemon=True, name="graspbag-reader")
        self.pairs = pairs  #: ``--depth-topic``: the depth images paired with the frames
        self.labels = labels  #: the recording's ground truth, handed to the frames it labels
        self.tta = tta  #: views of each frame (the detector's test-time transforms)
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
        self._decoding: collections.deque[tuple[FrameResult, Any]] = collections.deque()
        self._pool = ThreadPoolExecutor(self.io_threads, "graspbag-decode") if self.io_threads > 1 else None
        config, pairs = self.config, self.pairs
        topics = self.topics if pairs is None else [*self.topics, pairs.topic]
        try:
            for message in self.rec.messages(topics, config.start_ns, config.end_ns):
                if self.cancel.cancelled:
                    break
                if not is_image_type(message.channel.msgtype):
                    continue  # another type on an image topic: not a frame
                if pairs is not None and message.channel.topic == pairs.topic:
                    self._depth_image(pairs, message)
                    continue
                r = FrameResult(self._route(message))
                fields = deserialise_frame(self.rec, r)
                if pairs is None:
                    self._submit(r, fields)
                    continue
                pairs.wait(r, fields, _stamp(message, fields))
                for ready in pairs.ready():
                    self._submit(*ready)
        except Interrupted:
            pass  # the scan saw the run's cancel: what was read is handed on, as after any cancel
        except BaseException as err:  # never mistaken for the end of the file
            self.failure = f"the reader failed: {type(err).__name__}: {short(str(err))}"
        finally:
            if pairs is not None:  # the frames still waiting: paired with what came, or error records
                for ready in pairs.ready(finished=True):
                    self._submit(*ready)
            while self._decoding:
                self._admit_decoded(*self._decoding.popleft())
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
            self.ready.put(None)

    def _submit(self, r: FrameResult, fields: Any) -> None:
        """Decode and crop a frame here or on the pool (``io_threads`` ahead), handed on in order."""
        args = (fields, r, self.pre, self.config.roi, self.tta, not self.config.full_decode)
        if self._pool is None:
            decode_frame(*args)
            self._admit(r)
            return
        self._decoding.append((r, self._pool.submit(decode_frame, *args)))
        if len(self._decoding) >= self.io_threads:
            self._admit_decoded(*self._decoding.popleft())

    def _depth_image(self, pairs: DepthPairs, message: RawMessage) -> None:
        """A depth message: decoded and kept for pairing (one that does not decode is counted, and the
        frames it would have paired with become error records saying how far the nearest was)."""
        pairs.messages += 1
        try:
            pairs.add_depth(to_depth_frame(message, self.rec.deserialise(message)))
        except Exception as err:  # corrupt bytes or an unsupported encoding
            pairs.undecodable += 1
            pairs.first_error = pairs.first_error or _frame_error(message, err, "decode the depth image")
        for ready in pairs.ready():
            self._submit(*ready)

    def _route(self, message: RawMessage) -> RawMessage:
        """The message under its source name; a source first seen here gets output names."""
        routed = self.sources.route(message)
        if routed is not message and routed.channel.topic not in self.names.prefixes:
            self.names.add(routed.channel.topic)
        return routed

    def _admit(self, r: FrameResult) -> None:
        """Hand a prepared frame on, in order, once the in-flight budget has room for it (with its
        labels, when it has some: taken here, in this one thread, in order)."""
        message = r.message
        f = r.frame
        if self.labels is not None and f is not None:
            r.labels = self.labels.take(f.topic, f.stamp_ns)
            if r.labels is not None:
                r.truths = inside(r.labels, f.width_px, f.height_px, self.labels.problems)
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
