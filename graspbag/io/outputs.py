"""The output format of ``graspbag run``: topic names, sources, and the records graspbag writes.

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
import math
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from graspbag.core.grasp import corner_records
from graspbag.core.ranking import Hypothesis
from graspbag.io.images import is_image_type
from graspbag.io.recordings import CancelToken, Channel, RawMessage, TopicStats, open_recording
from graspbag.schemas import json_schema_bytes

#: the per-frame stages of ``/graspbag/latency`` (milliseconds each)
STAGES = ("decode", "preprocess", "inference", "ranking", "write")
LATENCY_TOPIC = "/graspbag/latency"
ERRORS_TOPIC = "/graspbag/errors"
SUFFIXES = ("annotations", "heatmap", "hypotheses")  #: per source topic, under its prefix
#: the schema titles of graspbag's own JSON messages (``schemas/*.json``)
HYPOTHESES = "graspbag.Hypotheses"
LATENCY = "graspbag.Latency"
FRAME_ERROR = "graspbag.FrameError"


def run_metadata(path: Path, cancel: CancelToken | None = None) -> dict[str, dict[str, str]]:
    """The metadata records of a recording (``graspbag.run``, ``graspbag.overlays``, ...) by name,
    read like any input (:meth:`Recording.metadata`): none for a bag."""
    with open_recording(path, cancel) as rec:
        return rec.metadata()


def records(
    path: Path, schema: str, cancel: CancelToken | None = None
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """The one reader of graspbag's JSON records in an output: (topic, log time ns, record) of every
    message whose schema is ``schema`` (:data:`HYPOTHESES`, :data:`LATENCY`, :data:`FRAME_ERROR`, or
    ``graspbag.CornellLabel`` / ``graspbag.EvalResult`` of ``convert`` / ``evaluate --mcap``), in file order."""
    with open_recording(path, cancel) as rec:
        topics = sorted({s.channel.topic for s in rec.topics() if s.channel.msgtype == schema})
        for m in rec.messages(topics):
            if m.channel.msgtype == schema:
                yield m.channel.topic, m.log_time_ns, json.loads(m.data)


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


#: JSON types whose standard schema graspbag writes on a copy when the input's own has no
#: ``properties`` object (Foxglove's reader refuses such a channel; Lichtblick accepts it)
STANDARD_JSON_SCHEMAS = {
    "foxglove.RawImage": "foxglove_raw_image",
    "foxglove.CompressedImage": "foxglove_compressed_image",
}
REPLACED, REFUSED = "replaced", "refused"  #: what :func:`copy_schema` did about a schema


def copy_schema(ch: Channel) -> tuple[bytes, str | None]:
    """The schema to write on a byte-for-byte copy of ``ch``'s messages, and what was wrong with its
    own: None (nothing), :data:`REPLACED` (a JSON Schema without ``properties`` of a type in
    :data:`STANDARD_JSON_SCHEMAS`: the standard one is written instead) or :data:`REFUSED` (one
    graspbag cannot replace: kept, and the viewer will refuse the copy)."""
    if ch.encoding != "json" or ch.schema_encoding != "jsonschema":
        return ch.schema_data, None
    try:
        doc = json.loads(ch.schema_data)
        fine = isinstance(doc, dict) and isinstance(doc.get("properties"), dict)
    except ValueError:  # not JSON at all
        fine = False
    if fine:
        return ch.schema_data, None
    standard = STANDARD_JSON_SCHEMAS.get(ch.msgtype)
    if standard is None:
        return ch.schema_data, REFUSED
    return json_schema_bytes(standard), REPLACED


def schema_notes(notes: dict[str, str]) -> list[str]:
    """Summary warnings for the copies :func:`copy_schema` had to do something about."""
    out = []
    for topic, what in sorted(notes.items()):
        if what == REPLACED:
            out.append(
                f"{topic}: the input's JSON Schema has no properties object, which Foxglove refuses; the copy "
                "carries the type's standard schema (the messages are unchanged)"
            )
        else:
            out.append(
                f"{topic}: the input's JSON Schema has no properties object and graspbag does not know the "
                "type's standard one: Foxglove will refuse the copy (Lichtblick shows it)"
            )
    return out


def stamp_record(stamp_ns: int) -> dict[str, int]:
    """A timestamp as sec + nsec: JSON numbers above 2**53 lose nanoseconds in JavaScript readers."""
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def hypothesis_record(h: Hypothesis, correct: bool | None = None) -> dict[str, Any]:
    """A hypothesis as plain JSON values (``schemas/hypotheses.json`` items); what does not exist is
    left out, never null (Foxglove's viewer reads no nullable types)."""
    rec: dict[str, Any] = {"index": h.index, "rank": h.rank, "valid": h.valid, "peak": h.peak}
    if not h.valid:
        rec["reason"] = h.reason.label
    if math.isfinite(h.nll):
        rec["nll"] = h.nll
    if math.isfinite(h.template):
        rec["template"] = h.template
    g = h.grasp
    if g is not None:
        rec["grasp"] = {
            "x_px": g.x_px,
            "y_px": g.y_px,
            "theta_rad": g.theta_rad,
            "h_px": g.h_px,
            "w_px": g.w_px,
            "corners": corner_records(g.corner_list()),
        }
    if correct is not None:
        rec["correct"] = correct
    return rec
