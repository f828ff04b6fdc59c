"""Output sinks of ``graspbag run``: one small class per output topic; the writer only iterates them.

A sink turns one processed frame (:class:`FrameResult`) into zero or more output messages. Sinks build
bytes and never write: the writer collects every sink's messages for a frame first and writes them
only when all were built, so a frame that fails while its messages are being built becomes one error
record instead of a half-written frame.

Output names and sources: :mod:`graspbag.io.outputs`.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from graspbag.core.ranking import Hypothesis
from graspbag.core.transforms import Affine
from graspbag.io.choices import Heatmaps
from graspbag.io.images import Frame
from graspbag.io.outputs import (
    ERRORS_TOPIC,
    LATENCY_TOPIC,
    STAGES,
    OutputNames,
    copy_schema,
    hypothesis_record,
    stamp_record,
)
from graspbag.io.recordings import RawMessage

if TYPE_CHECKING:
    from graspbag.core.metric import FrameScore
    from graspbag.io.labels import FrameLabels
    from graspbag.model.inference import View

#: where the CPU time outside the network goes, per frame (``graspbag bench pipeline``)
CPU_STAGES = (
    "decode",
    "preprocess",
    "ranking",
    "heatmap_render",
    "heatmap_encode",
    "annotations_hypotheses",
    "write",
    "input_copy",
)


@dataclass(slots=True)
class FrameResult:
    """One input image message on its way through the run."""

    message: RawMessage
    frame: Frame | None = None
    #: the network inputs, one per view: (N, 3, S, S) uint8 RGB, or (N, 4, S, S) float32 depth then RGB
    pixels: NDArray[Any] | None = None
    to_map: Affine | None = None  #: image → belief map (the plain crop's)
    #: the test-time views of the frame, the plain crop first (one: the single pass); the maps of the
    #: others are mapped back into the plain crop's map frame and ranked with its own
    views: list[View] = field(default_factory=list)
    #: the hypotheses are the views' side by side (view-major), not of the views' maps averaged (a
    #: quality-map model's peaks)
    per_view: bool = True
    error: str | None = None
    times: dict[str, float] = field(default_factory=dict)
    hypotheses: list[Hypothesis] = field(default_factory=list)
    maps: NDArray[np.float32] | None = None  #: (N x M, m, m) in the plain crop's map frame
    batch: int = 0
    nbytes: int = 0  #: what it holds in memory, counted against the run's in-flight budget
    cpu_ms: dict[str, float] = field(default_factory=dict)  #: thread CPU time per stage (not wall time)
    #: the message's bytes did not decode (deserialising or image decoding failed): a copy goes to an
    #: MCAP attachment, never onto a channel the viewer would fail to decode
    undecodable: bool = False
    labels: FrameLabels | None = None  #: the frame's ground truth, when the recording labels it
    truths: NDArray[np.float64] | None = None  #: its positives that reach into the image, (K, 4, 2)
    score: FrameScore | None = None  #: the hypotheses under the rectangle metric (labelled frames)
    depth: NDArray[np.float32] | None = None  #: the paired depth image, metres (``--depth-topic``)

    def view_of(self, h: Hypothesis) -> tuple[str, int] | None:
        """The test-time transform and head a hypothesis came from; None for the single pass or a
        model whose views are averaged before its hypotheses are found."""
        if len(self.views) <= 1 or not self.per_view:
            return None
        heads = len(self.hypotheses) // len(self.views)
        return self.views[h.index // heads].name, h.index % heads

    def release(self) -> None:
        """Drop the pixel buffers once written: a run keeps no frames, only their accounting."""
        self.frame = self.pixels = self.maps = self.depth = None


class Output(Protocol):
    """What sinks write through (``graspbag.io.mcapwriter.McapOutput``)."""

    def protobuf_channel(self, topic: str, message_type: Any) -> int: ...
    def json_channel(self, topic: str, schema: str) -> int: ...
    def raw_channel(
        self, topic: str, encoding: str, schema_name: str, schema_encoding: str, schema_data: bytes
    ) -> int: ...


Built = list[tuple[int, int, bytes]]  #: (channel id, log time ns, payload)


class Sink(Protocol):
    """One output topic: the messages of one frame, built, not written."""

    def build(self, r: FrameResult) -> Built: ...


def _json(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":"), allow_nan=False).encode()


def head_label(r: FrameResult, h: Hypothesis) -> str:
    """``h<head>``, and with test-time transforms the transform it came from (``h3 mirror``); a
    quality-map model's peak (no misfit: :func:`score_caption`) is ``p<peak>``."""
    if not math.isfinite(h.template):
        return f"p{h.index}"
    view = r.view_of(h)
    return f"h{h.index}" if view is None else f"h{view[1]} {view[0]}"


def score_caption(h: Hypothesis) -> str:
    """What a caption says of a hypothesis's score: its misfit (belief maps), or, where the model has
    no misfit (a quality-map model's peak), its quality."""
    return f"misfit {h.template:.2f}" if math.isfinite(h.template) else f"quality {h.peak:.2f}"


# --- the sinks ---------------------------------------------------------------------------------------


def attachment_name(r: FrameResult) -> str:
    """Where an undecodable input message is kept: an attachment named by its topic and log time."""
    return f"{r.message.channel.topic}@{r.message.log_time_ns}"


class InputCopySink:
    """The input image messages, byte for byte, on a channel of their own schema and encoding; one
    whose bytes did not decode goes to an attachment instead (:func:`attachment_name`), so that every
    message on the output's channels decodes in the viewer and nothing is lost."""

    def __init__(self, out: Output, names: OutputNames) -> None:
        self.out, self.names = out, names
        self.schema_notes: dict[str, str] = {}  #: copied topic → what :func:`copy_schema` did

    def build(self, r: FrameResult) -> Built:
        ch = r.message.channel
        if r.undecodable:  # the writer keeps its bytes as an attachment (attachment_name)
            return []
        schema, note = copy_schema(ch)
        topic = self.names.copies[ch.topic]
        if note is not None:
            self.schema_notes[topic] = note
        channel = self.out.raw_channel(topic, ch.encoding, ch.written_schema_name, ch.schema_encoding, schema)
        return [(channel, r.message.log_time_ns, r.message.data)]


class AnnotationsSink:
    """``foxglove.ImageAnnotations``: top rectangle (thick, cyan), the next valid ones (thin, yellow),
    plate centres, ``#rank h<head> misfit`` captions on the first ``labels`` drawn ones only (at M x N
    hypotheses every caption would stack into unreadable text; the rest are drawn thinner, uncaptioned,
    and every one is on the hypotheses topic) and a status line, at the image's stamp."""

    def __init__(self, out: Output, names: OutputNames, labels: int = 3) -> None:
        from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

        self.out, self.names, self.type, self.labels = out, names, ImageAnnotations, labels

    def _status(self, r: FrameResult) -> str:
        n_valid = sum(h.valid for h in r.hypotheses)
        status = f"graspbag: {n_valid}/{len(r.hypotheses)} hypotheses valid"
        if sum(h.grasp is not None for h in r.hypotheses) > self.labels:
            status += f", top {self.labels} captioned" if self.labels else ", none captioned"
        if not n_valid and r.hypotheses:
            status += f" (no grasp: {r.hypotheses[0].reason.label})"
        if r.score is not None:
            status += f"; labelled: top-1 {'right' if r.score.top1 else 'WRONG'}"
            status += f", {sum(r.score.correct)}/{len(r.score.correct)} hypotheses right"
        return status

    def build(self, r: FrameResult) -> Built:
        from graspbag.io.annotate import (
            CYAN,
            FAINT_YELLOW,
            GREEN,
            YELLOW,
            LabelLayout,
            line_loop,
            points,
            text,
        )

        f = r.frame
        assert f is not None
        status = self._status(r)
        layout = LabelLayout()
        layout.reserve(4.0, 4.0, status, 10.0)  # no caption covers the status line
        loops, pts, texts = [], [], []
        drawn = 0
        for k, h in enumerate(r.hypotheses):
            if h.grasp is None:
                continue
            top, labelled = k == 0, drawn < self.labels
            drawn += 1
            colour = CYAN if top else YELLOW if labelled else FAINT_YELLOW
            corners = h.grasp.corner_list()
            loops.append(line_loop(corners, colour, f.stamp_ns, 3.0 if top else 1.0 if labelled else 0.5))
            pts.append(
                points(
                    h.grasp.plate_centres().tolist(),
                    colour,
                    f.stamp_ns,
                    6.0 if top else 3.0 if labelled else 2.0,
                )
            )
            if labelled:
                x, y = min(c[0] for c in corners), min(c[1] for c in corners)
                label, size = f"#{h.rank} {head_label(r, h)} {score_caption(h)}", 11.0 if top else 9.0
                texts.append(text(*layout.place(x, y - 14, label, size), label, f.stamp_ns, size=size))
        if r.truths is not None:  # the ground truth in its own colour, under the hypotheses
            loops = [line_loop(c.tolist(), GREEN, f.stamp_ns, 1.5) for c in r.truths] + loops
        texts.append(text(4.0, 4.0, status, f.stamp_ns, size=10.0))
        msg = self.type(points=loops + pts, texts=texts)
        channel = self.out.protobuf_channel(self.names.topic(f.topic, "annotations"), self.type)
        return [(channel, r.message.log_time_ns, msg.SerializeToString())]


class HeatmapSink:
    """``foxglove.CompressedImage`` (JPEG): the valid hypotheses' maps (``all``) or the top one's
    (``top``) coloured and blended over the image, at the image's size, same stamp and frame id (a frame
    decoded at a reduced scale is blended at that scale and resized: a softer image under the same maps)."""

    def __init__(
        self, out: Output, names: OutputNames, mode: Heatmaps = Heatmaps.ALL, quality: int = 85
    ) -> None:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        from graspbag.run.heatmap import encode_jpeg, heatmap_blend

        self.out, self.names, self.type, self.mode, self.quality = out, names, CompressedImage, mode, quality
        self.blend, self.encode = heatmap_blend, encode_jpeg
        # The kernels' library loads and the palette is built now, not inside the first frame's time.
        heatmap_blend(np.zeros((2, 2, 3), np.uint8), np.zeros((1, 2, 2), np.float32), [0], Affine.identity())

    def build(self, r: FrameResult) -> Built:
        from graspbag.io.annotate import compressed_image

        f = r.frame
        if f is None or r.maps is None or r.to_map is None:
            return []
        t0 = time.thread_time()
        hyps = r.hypotheses[:1] if self.mode == Heatmaps.TOP else r.hypotheses
        chosen = [h.index for h in hyps if h.valid] or [h.index for h in hyps]  # no valid one: all of them
        if len(r.maps) == 1:  # one map (a single head, or a quality map): it is every hypothesis's
            chosen = [0]
        blend = self.blend(f.rgb, r.maps, chosen, r.to_map, f.scale)
        t1 = time.thread_time()
        encoded = self.encode(blend, self.quality)
        r.cpu_ms["heatmap_render"] = (t1 - t0) * 1e3
        r.cpu_ms["heatmap_encode"] = (time.thread_time() - t1) * 1e3
        msg = compressed_image(encoded, "jpeg", f.stamp_ns, f.frame_id)
        channel = self.out.protobuf_channel(self.names.topic(f.topic, "heatmap"), self.type)
        return [(channel, r.message.log_time_ns, msg.SerializeToString())]


class HypothesesSink:
    """``graspbag.Hypotheses`` JSON: all M hypotheses, best first (``schemas/hypotheses.json``)."""

    def __init__(self, out: Output, names: OutputNames) -> None:
        self.out, self.names = out, names

    def build(self, r: FrameResult) -> Built:
        f = r.frame
        assert f is not None
        record: dict[str, Any] = {
            "stamp_ns": f.stamp_ns,
            "stamp": stamp_record(f.stamp_ns),
            "source_topic": f.topic,
            "frame_id": f.frame_id,
            "hypotheses": [hypothesis_record(h) for h in r.hypotheses],
        }
        for rec, h in zip(record["hypotheses"], r.hypotheses, strict=True):
            view = r.view_of(h)  # the ensemble: which transform and head each hypothesis came from
            if view is not None:
                rec["transform"], rec["head"] = view
        if r.hypotheses and r.hypotheses[0].valid:
            record["top"] = r.hypotheses[0].index
        if r.score is not None:  # a labelled frame: each hypothesis judged, and the frame's score
            for rec, correct in zip(record["hypotheses"], r.score.correct, strict=True):
                rec["correct"] = correct
            record["labels"] = r.score.as_record()
        channel = self.out.json_channel(self.names.topic(f.topic, "hypotheses"), "hypotheses")
        return [(channel, r.message.log_time_ns, _json(record))]


class ErrorsSink:
    """``graspbag.FrameError`` JSON on ``/graspbag/errors``: a frame that could not be processed."""

    def __init__(self, out: Output, attachments: bool = False) -> None:
        self.out, self.attachments = out, attachments

    def build(self, r: FrameResult) -> Built:
        ch = r.message.channel
        record = {
            "source_topic": ch.topic,
            "log_time_ns": r.message.log_time_ns,
            "msgtype": ch.msgtype,
            "error": r.error or "unknown",
        }
        if r.undecodable and self.attachments:
            record["attachment"] = attachment_name(r)
        return [(self.out.json_channel(ERRORS_TOPIC, "frame_error"), r.message.log_time_ns, _json(record))]


class LatencySink:
    """``graspbag.Latency`` JSON on ``/graspbag/latency``: per-frame stage times (for a Plot panel)."""

    def __init__(self, out: Output) -> None:
        self.out = out

    def build(self, r: FrameResult) -> Built:
        f = r.frame
        assert f is not None
        record: dict[str, Any] = {f"{s}_ms": round(r.times.get(s, 0.0), 4) for s in STAGES}
        record.update(
            stamp_ns=f.stamp_ns,
            stamp=stamp_record(f.stamp_ns),
            source_topic=f.topic,
            batch_size=r.batch,
            total_ms=round(sum(r.times.get(s, 0.0) for s in STAGES), 4),
        )
        return [(self.out.json_channel(LATENCY_TOPIC, "latency"), r.message.log_time_ns, _json(record))]
