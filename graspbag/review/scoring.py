"""Scoring an output ``graspbag run`` wrote, without running again: its hypotheses against the label
messages it carries (copied from the input), under the rectangle metric. ``graspbag evaluate OUT.mcap``.

The scores are computed again from the recorded hypotheses and labels (the same functions ``run``
used, :func:`graspbag.core.metric.score_frame`), so an output scored later with the same metric gives
the run's own figures, frame for frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graspbag.core.grasp import Grasp
from graspbag.core.metric import Accuracy, FrameScore, MetricConfig, score_frame
from graspbag.errors import RecordingError
from graspbag.io.labels import LABEL_SCHEMAS, LabelIndex, LabelProblems, index_labels, inside
from graspbag.io.outputs import HYPOTHESES, records, run_metadata
from graspbag.io.recordings import open_recording


@dataclass(slots=True)
class OutputScore:
    """An output's accuracy over its labelled frames, per image topic and in total."""

    path: Path
    total: Accuracy = field(default_factory=Accuracy)
    per_topic: dict[str, Accuracy] = field(default_factory=dict)
    frames: list[tuple[str, int, FrameScore]] = field(default_factory=list)  #: (topic, stamp, score)
    problems: LabelProblems = field(default_factory=LabelProblems)
    unlabelled_frames: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "output": str(self.path),
            "accuracy": self.total.as_dict(),
            "per_topic": {t: a.as_dict() for t, a in sorted(self.per_topic.items())},
            "unlabelled_frames": self.unlabelled_frames,
            "label_problems": self.problems.as_dict(),
        }

    def markdown(self) -> str:
        rows = ["| image topic | labelled frames | top-1 | lower | upper |", "|---|---|---|---|---|"]
        for topic, acc in [*sorted(self.per_topic.items()), ("**all**", self.total)]:
            d = acc.as_dict()
            cells = [f"{100 * float(d[k]):.1f}" if k in d else "" for k in ("top1", "lower", "upper")]
            rows.append(f"| {topic} | {acc.frames} | " + " | ".join(cells) + " |")
        return "\n".join(rows)


def _grasp(record: dict[str, Any]) -> Grasp | None:
    g = record.get("grasp")
    if not record.get("valid") or g is None:
        return None
    return Grasp(g["x_px"], g["y_px"], g["theta_rad"], g["h_px"], g["w_px"])


def is_run_output(path: Path) -> bool:
    """Whether ``path`` is an MCAP that ``graspbag run`` wrote (its ``graspbag.run`` metadata)."""
    try:
        return path.is_file() and "graspbag.run" in run_metadata(path)
    except RecordingError:
        return False


def score_output(path: Path, metric: MetricConfig = MetricConfig()) -> OutputScore:
    """Every frame of a run output that its labels cover, scored again; the image sizes for the
    outside-the-image check are the ones the run's summary recorded (each topic's first frame)."""
    out = OutputScore(path)
    frames = [(topic, r) for topic, _, r in records(path, HYPOTHESES)]
    sources = sorted({r["source_topic"] for _, r in frames})
    index = _labels(path, sources)
    out.problems = index.problems
    sizes = _image_sizes(path)
    for _, r in frames:
        labels = index.take(r["source_topic"], int(r["stamp_ns"]))
        if labels is None:
            out.unlabelled_frames += 1
            continue
        w, h = sizes.get(r["source_topic"], (10**9, 10**9))
        truths = inside(labels, w, h, index.problems)
        score = score_frame([_grasp(h) for h in r["hypotheses"]], list(truths), metric)
        out.total.add(score)
        out.per_topic.setdefault(r["source_topic"], Accuracy()).add(score)
        out.frames.append((r["source_topic"], int(r["stamp_ns"]), score))
    index.finish()
    return out


def _labels(path: Path, image_topics: list[str]) -> LabelIndex:
    with open_recording(path) as rec:
        topics = [s.channel.topic for s in rec.topics() if s.channel.msgtype in LABEL_SCHEMAS]
        return index_labels(rec.messages(topics) if topics else iter(()), image_topics, rec.deserialise)


def _image_sizes(path: Path) -> dict[str, tuple[int, int]]:
    """(width, height) of each source topic's images, as the run's summary recorded them."""
    meta = run_metadata(path).get("graspbag.summary", {})
    sizes = json.loads(meta.get("image_sizes", "{}")) if meta else {}
    return {t: (int(w), int(h)) for t, (w, h) in sizes.items()}
