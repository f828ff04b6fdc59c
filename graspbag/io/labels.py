"""Ground truth in a recording: grasp rectangles for the frames of one image topic, matched by stamp.

A label message is JSON on its own topic (``schemas/grasp_labels.json``, ``graspbag.GraspLabels``):

    {"image_topic": "/cam/color", "stamp_ns": 1700000000100000000,
     "positives": [{"corners": [{"x": 10, "y": 20}, {"x": 60, "y": 20}, {"x": 60, "y": 40}, {"x": 10, "y": 40}]}],
     "negatives": []}

Rectangles are in the image's pixels, ``p0 -> p1`` the jaw-closing direction (the Cornell convention).
In ROS 1 and ROS 2 bags a label is the message type ``graspbag_msgs/msg/GraspLabels``
(:data:`ROS_LABELS_MSG`, its definition stored in the bag as rosbag stores every type's): the image topic,
the stamp, and each rectangle as eight numbers ``x0 y0 x1 y1 x2 y2 x3 y3`` in ``positives``.
``graspbag convert cornell`` writes its ``graspbag.CornellLabel`` records in the same form (the image
topic and stamp included); a CornellLabel without them (an MCAP converted before they were written)
is matched to the recording's one image topic at its log time.

Reading labels never raises for what a label says: a message that is not a label, a rectangle with a
non-finite corner (Cornell's pcd0132 and pcd0165 have NaN corners), a label for a topic the run does not
process or a stamp no frame has are counted in :class:`LabelProblems` and reported.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from graspbag.errors import GraspbagError
from graspbag.io.outputs import stamp_record
from graspbag.io.records import RawMessage, short

GRASP_LABELS = "graspbag.GraspLabels"
CORNELL_LABEL = "graspbag.CornellLabel"
ROS_LABELS = "graspbag_msgs/msg/GraspLabels"
#: the ROS message definition of a label (the same text for ROS 1 and ROS 2 bags)
ROS_LABELS_MSG = "string image_topic\ntime stamp\nfloat64[] positives\nfloat64[] negatives\n"
#: the schema names of label messages (``graspbag_msgs/GraspLabels``: the ROS 1 spelling in an MCAP)
LABEL_SCHEMAS = (GRASP_LABELS, CORNELL_LABEL, ROS_LABELS, "graspbag_msgs/GraspLabels")


@dataclass(frozen=True, slots=True)
class FrameLabels:
    """The ground truth of one frame."""

    image_topic: str
    stamp_ns: int
    positives: NDArray[np.float64]  #: (K, 4, 2) corners in image pixels
    negatives: NDArray[np.float64]  #: (L, 4, 2)
    source: str  #: where it came from: label topic @ log time


@dataclass(slots=True)
class LabelProblems:
    """What was wrong with the labels, counted by kind, with the first few of each."""

    counts: dict[str, int] = field(default_factory=dict)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def add(self, kind: str, where: str, n: int = 1) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + n
        shown = self.examples.setdefault(kind, [])
        if len(shown) < 3:
            shown.append(where)

    def merge(self, other: LabelProblems) -> None:
        for kind, n in other.counts.items():
            self.counts[kind] = self.counts.get(kind, 0) + n
            shown = self.examples.setdefault(kind, [])
            shown += other.examples[kind][: max(0, 3 - len(shown))]

    def lines(self) -> list[str]:
        return [f"{n} {kind} (first: {'; '.join(self.examples[kind])})" for kind, n in self.counts.items()]

    def as_dict(self) -> dict[str, Any]:
        return {kind: {"count": n, "first": self.examples[kind]} for kind, n in self.counts.items()}


#: the kinds of problem, as the summary names them
UNREADABLE = "label messages that are not labels"
NON_FINITE = "rectangles with a non-finite corner (left out)"
OUTSIDE = "rectangles wholly outside their image (left out)"
OTHER_TOPIC = "labels for an image topic this run does not process"
NO_FRAME = "labels whose stamp matches no processed frame (none has it, or it failed)"
DUPLICATE = "labels for a frame already labelled (the first is used)"


def _corners(items: Any, where: str, problems: LabelProblems) -> NDArray[np.float64]:
    rects = []
    for item in items:
        corners = np.array([[float(c["x"]), float(c["y"])] for c in item["corners"]], dtype=np.float64)
        if corners.shape != (4, 2):
            raise ValueError(f"a rectangle has {len(corners)} corners, not 4")
        if not np.isfinite(corners).all():
            problems.add(NON_FINITE, where)
            continue
        rects.append(corners)
    return np.array(rects, dtype=np.float64).reshape(-1, 4, 2)


def _ros_doc(decoded: Any) -> dict[str, Any]:
    """A deserialised ``graspbag_msgs/GraspLabels`` in the JSON record's form."""

    def rects(flat: Any) -> list[dict[str, Any]]:
        values = np.asarray(flat, dtype=np.float64).reshape(-1)
        if values.size % 8:
            raise ValueError(f"{values.size} numbers are not rectangles of 4 corners (8 numbers each)")
        return [
            {"corners": [{"x": x, "y": y} for x, y in r.reshape(4, 2).tolist()]}
            for r in values.reshape(-1, 8)
        ]

    stamp = decoded.stamp
    secs: Any = getattr(stamp, "sec", getattr(stamp, "secs", None))
    nanos: Any = getattr(stamp, "nanosec", getattr(stamp, "nsecs", None))
    return {
        "image_topic": str(decoded.image_topic),
        "stamp_ns": int(secs) * 1_000_000_000 + int(nanos),
        "positives": rects(decoded.positives),
        "negatives": rects(decoded.negatives),
    }


def parse_label(
    message: RawMessage,
    default_topic: str | None,
    problems: LabelProblems,
    deserialise: Callable[[RawMessage], Any] | None = None,
) -> FrameLabels | None:
    """One label message (JSON, or a ROS message through ``deserialise``); None (and a counted
    problem) when it is not a label."""
    where = f"{message.channel.topic} @ {message.log_time_ns} ns"
    try:
        if message.channel.encoding == "json" or deserialise is None:
            doc = json.loads(message.data)
        else:
            doc = _ros_doc(deserialise(message))
        topic = doc.get("image_topic", default_topic)
        if not isinstance(topic, str):
            raise ValueError("no image_topic, and the recording has more than one image topic")
        stamp = doc.get("stamp_ns", message.log_time_ns)
        if isinstance(stamp, bool) or not isinstance(stamp, int) or not 0 <= stamp < 2**63:
            raise ValueError(f"stamp_ns {short(repr(stamp), 40)} is not a time in ns")
        own = LabelProblems()  #: counted only if the message turns out to be a label
        positives = _corners(doc["positives"], where, own)
        negatives = _corners(doc.get("negatives", []), where, own)
    except (
        GraspbagError, ValueError, KeyError, TypeError, AttributeError, OverflowError, RecursionError
    ) as err:  # fmt: skip
        problems.add(UNREADABLE, f"{where}: {short(str(err) or type(err).__name__, 120)}")
        return None
    problems.merge(own)
    return FrameLabels(topic, int(stamp), positives, negatives, where)


@dataclass(slots=True)
class LabelIndex:
    """The labels of a recording by (image topic, stamp), for the frames a run processes."""

    by_frame: dict[tuple[str, int], FrameLabels] = field(default_factory=dict)
    topics: list[str] = field(default_factory=list)  #: the label topics read
    problems: LabelProblems = field(default_factory=LabelProblems)
    used: set[tuple[str, int]] = field(default_factory=set)

    def __len__(self) -> int:
        return len(self.by_frame)

    def take(self, image_topic: str, stamp_ns: int) -> FrameLabels | None:
        """The labels of a frame (marked as used)."""
        key = (image_topic, stamp_ns)
        found = self.by_frame.get(key)
        if found is not None:
            self.used.add(key)
        return found

    def finish(self) -> None:
        """Count the labels no frame took (after the run)."""
        for key, labels in self.by_frame.items():
            if key not in self.used:
                self.problems.add(
                    NO_FRAME, f"{labels.source} (stamp {labels.stamp_ns} ns on {labels.image_topic})"
                )


def index_labels(
    messages: Iterable[RawMessage],
    image_topics: list[str],
    deserialise: Callable[[RawMessage], Any] | None = None,
) -> LabelIndex:
    """Every label message, indexed for ``image_topics`` (the topics the run processes); ROS label
    messages are read through ``deserialise`` (the recording's)."""
    index = LabelIndex()
    default = image_topics[0] if len(image_topics) == 1 else None
    for message in messages:
        if message.channel.topic not in index.topics:
            index.topics.append(message.channel.topic)
        labels = parse_label(message, default, index.problems, deserialise)
        if labels is None:
            continue
        if labels.image_topic not in image_topics:
            index.problems.add(OTHER_TOPIC, f"{labels.source} (for {short(labels.image_topic, 80)})")
            continue
        key = (labels.image_topic, labels.stamp_ns)
        if key in index.by_frame:
            index.problems.add(DUPLICATE, labels.source)
            continue
        index.by_frame[key] = labels
    return index


def inside(
    labels: FrameLabels, width_px: int, height_px: int, problems: LabelProblems
) -> NDArray[np.float64]:
    """The positives that reach into a ``width x height`` image (the others are counted and left out)."""
    p = labels.positives
    if not len(p):
        return p
    x, y = p[..., 0], p[..., 1]
    keep = ~((x.max(axis=1) < -0.5) | (y.max(axis=1) < -0.5) | (x.min(axis=1) > width_px - 0.5))
    keep &= ~(y.min(axis=1) > height_px - 0.5)
    if not keep.all():
        problems.add(OUTSIDE, labels.source, int((~keep).sum()))
    kept: NDArray[np.float64] = p[keep]
    return kept


def label_record(
    image_topic: str, stamp_ns: int, positives: Iterable[Any], negatives: Iterable[Any] = ()
) -> dict[str, Any]:
    """A ``graspbag.GraspLabels`` record (corners as ``(4, 2)`` arrays or lists of pairs)."""

    def rects(items: Iterable[Any]) -> list[dict[str, Any]]:
        return [
            {"corners": [{"x": float(x), "y": float(y)} for x, y in np.asarray(r).reshape(4, 2)]}
            for r in items
        ]

    return {
        "image_topic": image_topic,
        "stamp_ns": int(stamp_ns),
        "stamp": stamp_record(stamp_ns),
        "positives": rects(positives),
        "negatives": rects(negatives),
    }
