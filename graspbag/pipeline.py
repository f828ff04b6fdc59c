"""``graspbag run``: a recording in, batched multi-hypothesis inference, an annotated MCAP out.

Three stages overlap: a reader thread deserialises, decodes and crops frames; the calling thread runs
the network batch by batch; a writer thread ranks each batch (GMM fits, on the model's device) and builds
and writes the Foxglove messages while the network works on the next batch.
Every input frame is accounted for: ``frames_in = frames_ok + frames_failed``. A per-frame failure
becomes a record on ``/graspbag/errors`` and the run goes on. The output is written under a temporary
name and renamed when finished; an interrupted run (Ctrl-C) still finishes a valid file, marked
incomplete in its metadata and summary.

Output topics, per input image topic ``T`` (part of graspbag's interface):

- ``T``: the input image messages, copied byte for byte (``--copy-input``, the default);
- ``/graspbag{T}/annotations``: ``foxglove.ImageAnnotations``: the top-ranked rectangle (thick), the other
  valid hypotheses (thin), plate centres and score labels, stamped with the image's own timestamp;
- ``/graspbag{T}/heatmap``: ``foxglove.CompressedImage``: the belief maps coloured and blended over the
  image, at the image's size, same timestamp and frame id;
- ``/graspbag{T}/hypotheses``: ``graspbag.Hypotheses`` JSON: all M hypotheses with rank, score, validity,
  reason and rectangle in image pixels;
- ``/graspbag/latency``: ``graspbag.Latency`` JSON per frame; ``/graspbag/errors``: ``graspbag.FrameError``.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from graspbag import __version__
from graspbag.errors import RecordingError
from graspbag.images import Frame, FrameError, is_image_type, to_frame
from graspbag.inference import (
    Engine,
    Precision,
    Predictor,
    default_batch_size,
    default_precision,
    resolve_device,
)
from graspbag.ranking import Hypothesis, RankingConfig
from graspbag.recordings import RawMessage, Recording, open_recording
from graspbag.transforms import Affine

STAGES = ("decode", "preprocess", "inference", "ranking", "write")
REFERENCE_HEIGHT_PX = 480  #: the crop is given for 480-row images (Cornell) and scales with the image


@dataclass(frozen=True, slots=True)
class RunConfig:
    input: Path
    output: Path
    checkpoint: Path | None = None  #: None: the shipped demo weights
    topics: tuple[str, ...] = ()  #: empty: every image topic
    batch_size: int | None = None  #: None: :func:`~graspbag.inference.default_batch_size` of the device
    device: str = "auto"
    precision: Precision | None = None  #: None: :func:`~graspbag.inference.default_precision` of the device
    roi: tuple[int, int, int] | None = None  #: square crop (x0, y0, side) in image pixels
    copy_input: bool = True
    start_ns: int | None = None
    end_ns: int | None = None
    force: bool = False
    engine: Engine = Engine.FUSED  #: how the forward pass runs (see :class:`~graspbag.inference.Engine`)
    ranking: RankingConfig = field(default_factory=RankingConfig)


@dataclass(slots=True)
class RunSummary:
    frames_in: int = 0
    frames_ok: int = 0
    frames_failed: int = 0
    complete: bool = False
    wall_s: float = 0.0
    fps: float = 0.0
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    per_topic: dict[str, dict[str, int]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)  #: the first few, one line each
    stopped: str | None = None  #: where a damaged input stopped being readable
    output: str = ""
    device: str = ""
    precision: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__slots__}


@dataclass(slots=True)
class _Work:
    message: RawMessage
    frame: Frame | None = None
    pixels: NDArray[np.uint8] | None = None
    to_map: Affine | None = None
    error: str | None = None
    times: dict[str, float] = field(default_factory=dict)
    hypotheses: list[Hypothesis] = field(default_factory=list)
    maps: NDArray[np.float32] | None = None
    batch: int = 0


def crop_for(
    width: int, height: int, crop_px: int, input_px: int, roi: tuple[int, int, int] | None
) -> Affine:
    """Image → network input: the ROI, or the training crop scaled to the image and centred."""
    if roi is not None:
        x0, y0, side = roi
        return Affine.crop_resize(x0, y0, side, input_px)
    side = min(round(crop_px * height / REFERENCE_HEIGHT_PX), width, height)
    return Affine.crop_resize((width - side) / 2, (height - side) / 2, side, input_px)


def image_topics(rec: Recording, wanted: tuple[str, ...]) -> list[str]:
    stats = rec.topics()
    images = [s.channel.topic for s in stats if is_image_type(s.channel.msgtype)]
    listing = ", ".join(f"{s.channel.topic} ({s.channel.msgtype})" for s in stats) or "none"
    if not wanted:
        # graspbag's own heatmaps are images too, but inputs only when asked for by name.
        inputs = [t for t in images if not t.startswith("/graspbag/")]
        if not inputs:
            raise RecordingError(
                f"{rec.path}: no image topic; topics here: {listing}. Supported image types: "
                "sensor_msgs Image/CompressedImage, foxglove RawImage/CompressedImage"
            )
        return inputs
    missing = [t for t in wanted if t not in images]
    if missing:
        raise RecordingError(
            f"{rec.path}: --topic {missing[0]} is not an image topic of this recording; "
            f"image topics: {', '.join(images) or 'none'}; all topics: {listing}"
        )
    return list(wanted)


def heatmap_image(frame: Frame, maps: NDArray[np.float32], hyps: list[Hypothesis], to_map: Affine) -> bytes:
    """The valid hypotheses' maps (max), coloured, warped to the image and blended over it, as JPEG."""
    valid = [h.index for h in hyps if h.valid] or [h.index for h in hyps]
    m = np.clip(maps[valid].max(axis=0), 0, None)
    m = m / max(float(m.max()), 1e-6)
    coloured = cv2.applyColorMap((m * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    size = (frame.width_px, frame.height_px)
    back = to_map.inverse().matrix
    warped = cv2.warpAffine(coloured, back, size, flags=cv2.INTER_LINEAR)
    # The blend weight is made at map size and warped like the colours: a 25 % tint, 85 % on a blob.
    alpha = cv2.warpAffine(
        (0.25 + 0.6 * m).astype(np.float32),
        back,
        size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.25,
    )
    blend = cv2.blendLinear(warped, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), alpha, 1 - alpha)
    ok, data = cv2.imencode(".jpg", blend, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return data.tobytes() if ok else b""


class _Writer(threading.Thread):
    """Owns the output file: every write goes through this thread."""

    def __init__(self, mcap: Any, copy_input: bool, predictor: Predictor) -> None:
        super().__init__(daemon=True, name="graspbag-writer")
        self.mcap, self.copy_input, self.predictor = mcap, copy_input, predictor
        self.inbox: queue.Queue[_Work | _Batch | None] = queue.Queue(maxsize=64)
        self.done: list[_Work] = []
        self.failure: BaseException | None = None
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

        self._ann_type, self._img_type = ImageAnnotations, CompressedImage
        self._latency = mcap.json_channel("/graspbag/latency", "latency")
        self._errors = mcap.json_channel("/graspbag/errors", "frame_error")

    def send(self, item: _Work | _Batch | None) -> None:
        """Queue work; if this thread died, raise its error instead of blocking forever."""
        while True:
            if self.failure is not None:
                raise self.failure
            try:
                self.inbox.put(item, timeout=0.5)
                return
            except queue.Full:
                continue

    def run(self) -> None:
        # One intra-op thread here (the setting is per thread): the network keeps the others, and the
        # fits run beside it instead of fighting it for every core.
        torch.set_num_threads(1)
        try:
            while (item := self.inbox.get()) is not None:
                if isinstance(item, _Batch):
                    _rank(self.predictor, item)
                    works = item.works
                else:
                    works = [item]
                for work in works:
                    t0 = time.perf_counter()
                    self._write(work)
                    work.times["write"] = (time.perf_counter() - t0) * 1e3
                    if work.frame is not None:
                        self.mcap.write_json(
                            self._latency, work.message.log_time_ns, self._latency_record(work)
                        )
                    self.done.append(work)
        except BaseException as err:  # reported by the caller after join()
            self.failure = err

    def _latency_record(self, w: _Work) -> dict[str, Any]:
        rec: dict[str, Any] = {f"{s}_ms": round(w.times.get(s, 0.0), 4) for s in STAGES}
        rec.update(
            stamp_ns=w.frame.stamp_ns if w.frame else 0,
            source_topic=w.message.channel.topic,
            batch_size=w.batch,
            total_ms=round(sum(w.times.get(s, 0.0) for s in STAGES), 4),
        )
        return rec

    def _write(self, w: _Work) -> None:
        from graspbag.annotate import CYAN, YELLOW, compressed_image, line_loop, points, text
        from graspbag.evaluation import hypothesis_record

        ch = w.message.channel
        t = w.message.log_time_ns
        if self.copy_input:
            raw = self.mcap.raw_channel(ch.topic, ch.encoding, ch.msgtype, ch.schema_encoding, ch.schema_data)
            self.mcap.write(raw, t, w.message.data)
        if w.frame is None:
            self.mcap.write_json(
                self._errors,
                t,
                {
                    "source_topic": ch.topic,
                    "log_time_ns": t,
                    "msgtype": ch.msgtype,
                    "error": w.error or "unknown",
                },
            )
            return
        f = w.frame
        prefix = f"/graspbag{ch.topic if ch.topic.startswith('/') else '/' + ch.topic}"
        ann, pts, texts = [], [], []
        for k, h in enumerate(w.hypotheses):
            if h.grasp is None:
                continue
            top = k == 0
            ann.append(line_loop(h.grasp.corners(), CYAN if top else YELLOW, f.stamp_ns, 3.0 if top else 1.0))
            pts.append(
                points(
                    [tuple(c) for c in h.grasp.plate_centres()],
                    CYAN if top else YELLOW,
                    f.stamp_ns,
                    6.0 if top else 3.0,
                )
            )
            x, y = h.grasp.corners().min(axis=0)
            texts.append(
                text(
                    float(x),
                    float(y) - 14,
                    f"#{h.rank} h{h.index} misfit {h.template:.2f}",
                    f.stamp_ns,
                    size=11.0 if top else 9.0,
                )
            )
        n_valid = sum(h.valid for h in w.hypotheses)
        status = f"graspbag: {n_valid}/{len(w.hypotheses)} hypotheses valid"
        if not n_valid and w.hypotheses:
            status += f" (no grasp: {w.hypotheses[0].reason.label})"
        texts.append(text(4.0, 4.0, status, f.stamp_ns, size=10.0))
        msg = self._ann_type(points=ann + pts, texts=texts)
        self.mcap.write_proto(self.mcap.protobuf_channel(f"{prefix}/annotations", self._ann_type), t, msg)
        if w.maps is not None and w.to_map is not None:
            heat = compressed_image(
                heatmap_image(f, w.maps, w.hypotheses, w.to_map), "jpeg", f.stamp_ns, f.frame_id
            )
            self.mcap.write_proto(self.mcap.protobuf_channel(f"{prefix}/heatmap", self._img_type), t, heat)
        valid_top = w.hypotheses[0].index if w.hypotheses and w.hypotheses[0].valid else None
        self.mcap.write_json(
            self.mcap.json_channel(f"{prefix}/hypotheses", "hypotheses"),
            t,
            {
                "stamp_ns": f.stamp_ns,
                "source_topic": ch.topic,
                "frame_id": f.frame_id,
                "top": valid_top,
                "hypotheses": [hypothesis_record(h) for h in w.hypotheses],
            },
        )


def run(config: RunConfig, progress: Callable[[int, int | None], None] | None = None) -> RunSummary:
    """Process one recording; see the module docstring. Raises only for unusable inputs or outputs."""
    from graspbag.checkpoint import load_checkpoint
    from graspbag.mcapwriter import McapOutput
    from graspbag.models import DEMO_LABEL, demo_checkpoint

    device = resolve_device(config.device)
    batch_size = default_batch_size(device) if config.batch_size is None else config.batch_size
    if batch_size < 1:
        from graspbag.errors import ConfigError

        raise ConfigError(f"--batch-size must be >= 1, got {batch_size}")
    ckpt_path = config.checkpoint or demo_checkpoint()
    ckpt = load_checkpoint(ckpt_path)
    sigma = float(
        ckpt.provenance.get("preprocess", {}).get("sigma_across_px", config.ranking.template_sigma_across_px)
    )
    ranking = replace(config.ranking, template_sigma_across_px=sigma)  # the model's own belief maps
    precision = default_precision(device) if config.precision is None else config.precision
    predictor = Predictor(ckpt.build(), device, precision, ranking, engine=config.engine)
    crop_px = int(ckpt.provenance.get("preprocess", {}).get("crop_px", 350))
    input_px = ckpt.config.input_px
    summary = RunSummary(
        output=str(config.output), device=str(device), precision=str(predictor.precision.value)
    )

    with open_recording(config.input) as rec:
        topics = image_topics(rec, config.topics)
        total = sum(s.count for s in rec.topics() if s.channel.topic in topics)
        mcap = McapOutput(config.output, force=config.force, keep_partial=True)
        writer = _Writer(mcap, config.copy_input, predictor)
        mcap.metadata(
            "graspbag.run",
            {
                "graspbag_version": __version__,
                "input": str(config.input),
                "container": rec.container.value,
                "topics": topics,
                "checkpoint": str(ckpt_path),
                "checkpoint_sha256": ckpt.sha256,
                "model_config": ckpt.config.as_dict(),
                "model_label": DEMO_LABEL
                if config.checkpoint is None
                else str(ckpt.provenance.get("data", "")),
                "ranking": ranking.as_dict(),
                "preprocess": {
                    "crop_px_at_480_rows": crop_px,
                    "input_px": input_px,
                    "map_px": ckpt.config.map_px,
                    "roi": list(config.roi) if config.roi else None,
                },
                "device": str(device),
                "precision": predictor.precision.value,
                "batch_size": str(batch_size),
                "engine": predictor.engine.value,
            },
        )
        writer.start()
        ready: queue.Queue[_Work | None] = queue.Queue(maxsize=4 * batch_size)
        stop = threading.Event()

        def read() -> None:
            try:
                for message in rec.messages(topics, config.start_ns, config.end_ns):
                    if stop.is_set():
                        break
                    work = _Work(message)
                    t0 = time.perf_counter()
                    try:
                        work.frame = to_frame(message, rec.deserialise(message))
                    except (FrameError, RecordingError) as err:
                        work.error = f"{message.channel.topic} @ {message.log_time_ns} ns: {err}"
                    except Exception as err:  # a decoder library choking on corrupt bytes
                        work.error = (
                            f"{message.channel.topic} @ {message.log_time_ns} ns: cannot deserialise "
                            f"{message.channel.msgtype}: {type(err).__name__}: {err}"
                        )
                    t1 = time.perf_counter()
                    work.times["decode"] = (t1 - t0) * 1e3
                    if work.frame is not None:
                        f = work.frame
                        to_input = crop_for(f.width_px, f.height_px, crop_px, input_px, config.roi)
                        warped = cv2.warpAffine(
                            f.rgb, to_input.matrix, (input_px, input_px), flags=cv2.INTER_LINEAR
                        )
                        work.pixels = np.ascontiguousarray(warped.transpose(2, 0, 1))
                        work.to_map = to_input.then(Affine.crop_resize(0, 0, input_px, input_px // 2))
                        work.times["preprocess"] = (time.perf_counter() - t1) * 1e3
                    ready.put(work)
            finally:
                ready.put(None)

        reader = threading.Thread(target=read, daemon=True, name="graspbag-reader")
        t_start = time.perf_counter()
        reader.start()
        interrupted = False
        batch: list[_Work] = []
        try:
            finished = False
            while not finished:
                while len(batch) < batch_size:
                    item = ready.get()
                    if item is None:
                        finished = True
                        break
                    if item.frame is None:
                        writer.send(item)
                    else:
                        batch.append(item)
                if batch:
                    writer.send(_infer(predictor, batch))
                    batch = []
                if progress:
                    progress(len(writer.done), total)
        except KeyboardInterrupt:
            interrupted = True
            stop.set()
            # Frames already read but not processed are accounted for as failed, not dropped.
            for w in batch + _drain(ready, reader):
                w.frame, w.error = (
                    None,
                    f"{w.message.channel.topic} @ {w.message.log_time_ns} ns: interrupted",
                )
                writer.send(w)
        except BaseException:
            stop.set()
            _drain(ready, reader)
            with contextlib.suppress(BaseException):
                writer.send(None)
            writer.join()
            mcap.close(keep=False)  # a failed run leaves no half-written file
            raise
        finally:
            if writer.is_alive():
                writer.send(None)
                writer.join()
            reader.join(timeout=10)
        summary.wall_s = time.perf_counter() - t_start
        summary.stopped = rec.stopped
        done = writer.done
        summary.frames_in = len(done)
        summary.frames_ok = sum(w.frame is not None for w in done)
        summary.frames_failed = summary.frames_in - summary.frames_ok
        summary.complete = not interrupted and writer.failure is None and rec.stopped is None
        summary.fps = summary.frames_ok / summary.wall_s if summary.wall_s > 0 else 0.0
        summary.errors = [w.error for w in done if w.error][:20]
        for w in done:
            t = summary.per_topic.setdefault(
                w.message.channel.topic, {"frames_in": 0, "frames_ok": 0, "frames_failed": 0}
            )
            t["frames_in"] += 1
            t["frames_ok" if w.frame is not None else "frames_failed"] += 1
        for stage in STAGES:
            values = [w.times[stage] for w in done if w.frame is not None and stage in w.times]
            if values:
                p50, p95, p99 = np.percentile(values, [50, 95, 99])
                summary.latency_ms[stage] = {
                    "p50": round(float(p50), 3),
                    "p95": round(float(p95), 3),
                    "p99": round(float(p99), 3),
                }
        mcap.metadata("graspbag.summary", {k: v for k, v in summary.as_dict().items() if v is not None})
        mcap.close(keep=True)
        if writer.failure is not None:
            raise writer.failure
        if interrupted:
            raise KeyboardInterrupt
    return summary


@dataclass(slots=True)
class _Batch:
    works: list[_Work]
    maps: torch.Tensor  #: (B, M, m, m) on the model's device


def _infer(predictor: Predictor, batch: list[_Work]) -> _Batch:
    """The network on one batch (calling thread); ranking follows in the writer thread, overlapped."""
    t0 = time.perf_counter()
    pixels = torch.from_numpy(np.stack([w.pixels for w in batch]))  # type: ignore[misc]
    maps = predictor.maps(pixels)
    if maps.is_cuda:
        torch.cuda.synchronize()
    per_frame = (time.perf_counter() - t0) * 1e3 / len(batch)
    for w in batch:
        w.batch = len(batch)
        w.times["inference"] = per_frame
    return _Batch(batch, maps)


def _drain(ready: queue.Queue[_Work | None], reader: threading.Thread) -> list[_Work]:
    """Everything the reader still hands over until it stops (it stops soon after ``stop`` is set)."""
    items: list[_Work] = []
    while reader.is_alive() or not ready.empty():
        try:
            item = ready.get(timeout=0.1)
        except queue.Empty:
            continue
        if item is not None:
            items.append(item)
    return items


def _rank(predictor: Predictor, batch: _Batch) -> None:
    t0 = time.perf_counter()
    result = predictor.rank(batch.maps)
    per_frame = (time.perf_counter() - t0) * 1e3 / len(batch.works)
    maps_np = batch.maps.cpu().numpy()
    for b, w in enumerate(batch.works):
        assert w.to_map is not None
        w.hypotheses = result.hypotheses(b, w.to_map.inverse())
        w.maps = maps_np[b]
        w.times["ranking"] = per_frame


def percentile_table(summary: RunSummary) -> list[str]:
    rows = [f"{'stage':<11}{'p50 ms':>10}{'p95 ms':>10}{'p99 ms':>10}"]
    for stage, v in summary.latency_ms.items():
        rows.append(f"{stage:<11}{v['p50']:>10.2f}{v['p95']:>10.2f}{v['p99']:>10.2f}")
    return rows
