"""Output sinks of ``graspbag run``: one small class per output topic; the writer only iterates them.

A sink turns one processed frame (:class:`FrameResult`) into zero or more output messages. Sinks build
bytes and never write: the writer collects every sink's messages for a frame first and writes them
only when all were built, so a frame that fails while its messages are being built becomes one error
record instead of a half-written frame.

Output names (:class:`OutputNames`) are part of graspbag's interface:

- per input image topic ``T``, the prefix ``/graspbag{T}`` (``/graspbag/T`` when ``T`` has no leading
  slash); when two image topics would get the same prefix (``cam`` and ``/cam``) the later one in sorted
  order gets ``~2`` (then ``~3``...) appended to the prefix;
- ``/graspbag/latency`` and ``/graspbag/errors``;
- an input topic copied into the output keeps its name, unless that name is one of graspbag's own output
  names: then it is copied as ``/input{T}`` (``~2``... if that is taken too).

- one output topic carries one schema (the viewer decodes a topic with its first channel's schema): when
  an input topic ``T`` carries image messages of several schemas, the first (by channel id) is processed
  as ``T`` and each other as the source ``T~2`` (then ``~3``...), with outputs and a copy of its own
  (:class:`Sources`).

The mapping is written into the ``graspbag.run`` metadata (``outputs``, ``copies`` and ``sources``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from graspbag.images import Frame, is_image_type
from graspbag.ranking import Hypothesis
from graspbag.recordings import Channel, RawMessage, TopicStats
from graspbag.transforms import Affine

STAGES = ("decode", "preprocess", "inference", "ranking", "write")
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
HEATMAPS = ("all", "top", "none")  #: the valid hypotheses' maps, the top one's, or no heatmap topic
LATENCY_TOPIC = "/graspbag/latency"
ERRORS_TOPIC = "/graspbag/errors"
SUFFIXES = ("annotations", "heatmap", "hypotheses")


@dataclass(slots=True)
class FrameResult:
    """One input image message on its way through the run."""

    message: RawMessage
    frame: Frame | None = None
    pixels: NDArray[np.uint8] | None = None  #: the network input (3, S, S)
    to_map: Affine | None = None  #: image → belief map
    error: str | None = None
    times: dict[str, float] = field(default_factory=dict)
    hypotheses: list[Hypothesis] = field(default_factory=list)
    maps: NDArray[np.float32] | None = None  #: (M, m, m)
    batch: int = 0
    nbytes: int = 0  #: what it holds in memory, counted against the run's in-flight budget
    cpu_ms: dict[str, float] = field(default_factory=dict)  #: thread CPU time per stage (not wall time)
    #: the message's bytes did not decode (deserialising or image decoding failed): a copy goes to an
    #: MCAP attachment, never onto a channel the viewer would fail to decode
    undecodable: bool = False

    def release(self) -> None:
        """Drop the pixel buffers once written: a run keeps no frames, only their accounting."""
        self.frame = self.pixels = self.maps = None


class Output(Protocol):
    """What sinks write through (``graspbag.mcapwriter.McapOutput``)."""

    def protobuf_channel(self, topic: str, message_type: Any) -> int: ...
    def json_channel(self, topic: str, schema: str) -> int: ...
    def raw_channel(
        self, topic: str, encoding: str, schema_name: str, schema_encoding: str, schema_data: bytes
    ) -> int: ...
    def attachment(self, name: str, log_time_ns: int, data: bytes) -> None: ...


Built = list[tuple[int, int, bytes]]  #: (channel id, log time ns, payload)


class Sink(Protocol):
    """One output topic: the messages of one frame, built, not written."""

    def build(self, r: FrameResult) -> Built: ...


def _schema_key(ch: Channel) -> tuple[str, str, str, bytes]:
    return (ch.encoding, ch.schema_encoding, ch.written_schema_name, ch.schema_data)


class Sources:
    """The source name each input image channel is processed under: a topic's first schema keeps the
    topic's name, every other schema on it gets ``T~k`` (see the module doc)."""

    def __init__(self, stats: Sequence[TopicStats], topics: Sequence[str]) -> None:
        self.taken: set[str] = {s.channel.topic for s in stats}
        self.names: list[str] = list(topics)
        self.aliases: dict[str, dict[str, str]] = {}  #: source → the input topic and schema it stands for
        self._by_key: dict[tuple[str, tuple[str, str, str, bytes]], str] = {}
        self._routed: dict[Channel, Channel] = {}
        wanted = set(topics)
        for st in sorted(stats, key=lambda st: (st.channel.topic, st.channel.key)):
            if st.channel.topic in wanted and is_image_type(st.channel.msgtype):
                self._name(st.channel)

    def _name(self, ch: Channel) -> str:
        key = (ch.topic, _schema_key(ch))
        name = self._by_key.get(key)
        if name is not None:
            return name
        if not any(t == ch.topic for t, _ in self._by_key):
            name = ch.topic
        else:
            k = 2
            while f"{ch.topic}~{k}" in self.taken:
                k += 1
            name = f"{ch.topic}~{k}"
            self.taken.add(name)
            self.names.append(name)
            self.aliases[name] = {
                "topic": ch.topic,
                "schema": ch.written_schema_name,
                "schema_encoding": ch.schema_encoding,
                "message_encoding": ch.encoding,
            }
        self._by_key[key] = name
        return name

    def route(self, message: RawMessage) -> RawMessage:
        """``message`` under its source name (the same object when that is its topic)."""
        ch = message.channel
        routed = self._routed.get(ch)
        if routed is None:
            name = self._name(ch)
            routed = self._routed[ch] = ch if name == ch.topic else replace(ch, topic=name)
        return message if routed is ch else RawMessage(routed, message.log_time_ns, message.data)


class OutputNames:
    """Collision-free output topic names for a set of input image topics (see the module doc)."""

    def __init__(self, image_topics: Sequence[str]) -> None:
        self.claimed: set[str] = {LATENCY_TOPIC, ERRORS_TOPIC}
        self.prefixes: dict[str, str] = {}
        self.copies: dict[str, str] = {}
        self.sources: set[str] = set(image_topics)
        for topic in sorted(self.sources):
            self._prefix(topic)
        for topic in sorted(self.sources):
            self._copy(topic)

    def add(self, source: str) -> None:
        """A source found after the start (a schema the summary did not list): names of its own."""
        if source not in self.prefixes:
            self.sources.add(source)
            self._prefix(source)
            self._copy(source)

    def _prefix(self, topic: str) -> None:
        natural = "/graspbag" + (topic if topic.startswith("/") else "/" + topic)
        prefix, k = natural, 1
        while any(f"{prefix}/{s}" in self.claimed for s in SUFFIXES):
            k += 1
            prefix = f"{natural}~{k}"
        self.prefixes[topic] = prefix
        self.claimed.update(f"{prefix}/{s}" for s in SUFFIXES)

    def _copy(self, topic: str) -> None:
        name, k = topic, 1
        while name in self.claimed or (name != topic and name in self.sources):
            k += 1
            name = f"/input{topic if topic.startswith('/') else '/' + topic}" + (f"~{k}" if k > 2 else "")
        self.copies[topic] = name

    def topic(self, source: str, suffix: str) -> str:
        return f"{self.prefixes[source]}/{suffix}"

    def overlays(self) -> dict[str, str]:
        """Annotation topic → the image topics it overlays (the copy, and the heatmap)."""
        return {self.topic(t, "annotations"): self.copies[t] for t in self.prefixes}


def stamp_record(stamp_ns: int) -> dict[str, int]:
    """A timestamp as sec + nsec: JSON numbers above 2**53 lose nanoseconds in JavaScript readers."""
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def _json(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":"), allow_nan=False).encode()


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

    def build(self, r: FrameResult) -> Built:
        ch = r.message.channel
        if r.undecodable:
            self.out.attachment(attachment_name(r), r.message.log_time_ns, r.message.data)
            return []
        channel = self.out.raw_channel(
            self.names.copies[ch.topic],
            ch.encoding,
            ch.written_schema_name,
            ch.schema_encoding,
            ch.schema_data,
        )
        return [(channel, r.message.log_time_ns, r.message.data)]


class AnnotationsSink:
    """``foxglove.ImageAnnotations``: top rectangle (thick, cyan), other valid ones (thin, yellow),
    plate centres, ``#rank h<head> misfit`` labels and a status line, at the image's stamp."""

    def __init__(self, out: Output, names: OutputNames) -> None:
        from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

        self.out, self.names, self.type = out, names, ImageAnnotations

    def build(self, r: FrameResult) -> Built:
        from graspbag.annotate import CYAN, YELLOW, line_loop, points, text

        f = r.frame
        assert f is not None
        loops, pts, texts = [], [], []
        for k, h in enumerate(r.hypotheses):
            if h.grasp is None:
                continue
            top = k == 0
            colour = CYAN if top else YELLOW
            corners = h.grasp.corner_list()
            loops.append(line_loop(corners, colour, f.stamp_ns, 3.0 if top else 1.0))
            pts.append(points(h.grasp.plate_centres().tolist(), colour, f.stamp_ns, 6.0 if top else 3.0))
            x, y = min(c[0] for c in corners), min(c[1] for c in corners)
            label = f"#{h.rank} h{h.index} misfit {h.template:.2f}"
            texts.append(text(x, y - 14, label, f.stamp_ns, size=11.0 if top else 9.0))
        n_valid = sum(h.valid for h in r.hypotheses)
        status = f"graspbag: {n_valid}/{len(r.hypotheses)} hypotheses valid"
        if not n_valid and r.hypotheses:
            status += f" (no grasp: {r.hypotheses[0].reason.label})"
        texts.append(text(4.0, 4.0, status, f.stamp_ns, size=10.0))
        msg = self.type(points=loops + pts, texts=texts)
        channel = self.out.protobuf_channel(self.names.topic(f.topic, "annotations"), self.type)
        return [(channel, r.message.log_time_ns, msg.SerializeToString())]


class HeatmapSink:
    """``foxglove.CompressedImage`` (JPEG): the valid hypotheses' maps (``all``) or the top one's
    (``top``) coloured and blended over the image, at the image's size, same stamp and frame id."""

    def __init__(self, out: Output, names: OutputNames, mode: str = "all", quality: int = 85) -> None:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        from graspbag.heatmap import encode_jpeg, heatmap_blend

        self.out, self.names, self.type, self.mode, self.quality = out, names, CompressedImage, mode, quality
        self.blend, self.encode = heatmap_blend, encode_jpeg
        # The kernels compile (or load from numba's cache) now, not inside the first frame's time.
        heatmap_blend(np.zeros((2, 2, 3), np.uint8), np.zeros((1, 2, 2), np.float32), [0], Affine.identity())

    def build(self, r: FrameResult) -> Built:
        from graspbag.annotate import compressed_image

        f = r.frame
        if f is None or r.maps is None or r.to_map is None:
            return []
        t0 = time.thread_time()
        hyps = r.hypotheses[:1] if self.mode == "top" else r.hypotheses
        chosen = [h.index for h in hyps if h.valid] or [h.index for h in hyps]  # no valid one: all of them
        blend = self.blend(f.rgb, r.maps, chosen, r.to_map)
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
        from graspbag.evaluation import hypothesis_record

        f = r.frame
        assert f is not None
        record: dict[str, Any] = {
            "stamp_ns": f.stamp_ns,
            "stamp": stamp_record(f.stamp_ns),
            "source_topic": f.topic,
            "frame_id": f.frame_id,
            "hypotheses": [hypothesis_record(h) for h in r.hypotheses],
        }
        if r.hypotheses and r.hypotheses[0].valid:
            record["top"] = r.hypotheses[0].index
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
