"""Which topics of a recording a run reads: its image topics (not graspbag's own heatmaps of an
output fed back in), and the checks of ``--roi`` against the first image."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Generator
from typing import TYPE_CHECKING, Any

from graspbag.errors import ConfigError, DamagedInput, RecordingError
from graspbag.io.images import is_image_type, to_frame
from graspbag.io.labels import LABEL_SCHEMAS, LabelIndex, index_labels
from graspbag.io.recordings import Container, RawMessage, Recording, short

if TYPE_CHECKING:
    from graspbag.run.config import RunConfig


def image_topics(rec: Recording, wanted: tuple[str, ...]) -> list[str]:
    stats = rec.topics()
    images = sorted({s.channel.topic for s in stats if is_image_type(s.channel.msgtype)})
    listing = ", ".join(f"{s.channel.topic} ({short(s.channel.msgtype, 80)})" for s in stats[:50]) or "none"
    if not wanted:
        # graspbag's own heatmaps are images too, but inputs only when asked for by name; every other
        # image topic is processed, one named like an output too (under a de-collided output name).
        own = _own_heatmaps(rec) | declared_depth(rec)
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


def check_depth(config: RunConfig, detector: Any) -> None:
    """A model that sees depth needs ``--depth-topic``, and only such a model takes one."""
    sees = getattr(getattr(detector.ckpt, "contract", None), "channels", None)
    needs = sees is not None and sees.needs_depth
    if sees is not None and needs and config.depth_topic is None:
        raise ConfigError(
            f"{detector.path.name} sees {sees.value}: name the recording's depth image topic with --depth-topic "
            "(16UC1 millimetres or 32FC1 metres, registered to the colour camera)"
        )
    if config.depth_topic is not None and not needs:
        what = f"sees {sees.value}" if sees is not None else "is a graspbag model, which sees RGB"
        raise ConfigError(f"--depth-topic: {detector.path.name} {what}; it takes no depth image")


def depth_topic_of(rec: Recording, topic: str) -> None:
    """``--depth-topic`` must be an image topic of the recording."""
    stats = {s.channel.topic: s.channel.msgtype for s in rec.topics()}
    if topic not in stats or not is_image_type(stats[topic]):
        images = sorted(t for t, m in stats.items() if is_image_type(m))
        raise RecordingError(
            f"{rec.path}: --depth-topic {short(topic, 200)} is not an image topic of this recording; image "
            f"topics: {', '.join(images) or 'none'}"
        )


def declared_depth(rec: Recording) -> set[str]:
    """The depth topic a Cornell MCAP declares (its ``graspbag.dataset`` metadata): depth images, never
    colour inputs unless named with --topic (``--depth-topic`` pairs them with the colour frames)."""
    if rec.container is not Container.MCAP:
        return set()
    meta = rec.metadata().get("graspbag.dataset", {})
    try:
        topic = json.loads(meta.get("topics", "{}")).get("depth")
    except (ValueError, AttributeError, TypeError):
        return set()
    return {topic} if isinstance(topic, str) else set()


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
    meta = rec.metadata()  # the summary's index, or the pass that counted the topics: no other read
    if "graspbag.run" not in meta:
        # not a graspbag output, every image topic an input; or one whose metadata was lost: by name
        return fallback if rec.damaged else set()
    try:
        prefixes = json.loads(meta["graspbag.run"].get("outputs", "{}")).values()
        return {f"{p}/heatmap" for p in prefixes}
    except (ValueError, AttributeError, TypeError):  # damaged metadata: go by the names
        return fallback


def roi_warnings(rec: Recording, topics: list[str], roi: tuple[int, int, int]) -> list[str]:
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


def read_labels(rec: Recording, topics: list[str]) -> tuple[LabelIndex, list[RawMessage]]:
    """The recording's label messages (``graspbag.GraspLabels``, ``graspbag.CornellLabel``), indexed for
    the image topics the run processes, and the messages themselves (to copy); one pass over the label
    topics before the frames are read, so a label anywhere in the file scores its frame."""
    found = sorted({s.channel.topic for s in rec.topics() if s.channel.msgtype in LABEL_SCHEMAS})
    if not found:
        return LabelIndex(), []
    messages = [m for m in rec.messages(found) if m.channel.msgtype in LABEL_SCHEMAS]
    index = index_labels(messages, topics, rec.deserialise)
    index.topics = found
    return index, messages
