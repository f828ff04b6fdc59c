"""Contact sheets of annotated MCAPs: frames with their ``foxglove.ImageAnnotations`` drawn as
Foxglove's Image panel draws them, for people without a viewer, CI artefacts and the README.

Which annotation topic overlays which image topic comes from the file's ``graspbag.overlays`` metadata
(written by ``run``, ``convert cornell``, ``evaluate --mcap`` and ``compare --mcap``). Annotations are
paired with images by timestamp, as the Image panel pairs them. Drawing follows the panel: points are
in image pixels with pixel centres at +0.5; ``LINE_LOOP``/``LINE_STRIP``/``LINE_LIST``/``POINTS`` with
their outline colour and thickness; texts with their background box; circles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from graspbag.errors import OutputError, RecordingError
from graspbag.io.files import write_atomic
from graspbag.io.images import FrameError, is_image_type, to_frame
from graspbag.io.outputs import HYPOTHESES, records, run_metadata
from graspbag.io.recordings import open_recording

_SHIFT = 4  #: fixed-point bits for sub-pixel drawing


@dataclass(frozen=True, slots=True)
class Tile:
    image: NDArray[np.uint8]  #: BGR, annotations drawn
    topic: str
    stamp_ns: int
    top1_correct: bool | None = None  #: a labelled frame's verdict (None: not labelled)


def _bgr(c: Any) -> tuple[float, float, float]:
    return (c.b * 255.0, c.g * 255.0, c.r * 255.0)


def _fixed(x: float, y: float) -> tuple[int, int]:
    # Foxglove's pixel centres are at +0.5; OpenCV's at integers.
    return (round((x - 0.5) * (1 << _SHIFT)), round((y - 0.5) * (1 << _SHIFT)))


def draw_annotations(bgr: NDArray[np.uint8], annotations: Sequence[Any]) -> NDArray[np.uint8]:
    """Draw ``foxglove.ImageAnnotations`` messages on a copy of ``bgr``."""
    from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation

    out = bgr.copy()
    kinds = PointsAnnotation.Type
    for ann in annotations:
        for c in ann.circles:
            centre = _fixed(c.position.x, c.position.y)
            radius = round(c.diameter / 2 * (1 << _SHIFT))
            if c.fill_color.a > 0:
                cv2.circle(out, centre, radius, _bgr(c.fill_color), -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(
                out, centre, radius, _bgr(c.outline_color), max(1, round(c.thickness)), cv2.LINE_AA, _SHIFT
            )
        for p in ann.points:
            pts = np.array([_fixed(q.x, q.y) for q in p.points], dtype=np.int32).reshape(-1, 1, 2)
            if len(pts) == 0:
                continue
            colour = _bgr(p.outline_color)
            width = max(1, round(p.thickness))
            if p.type == kinds.POINTS:
                for q in pts[:, 0]:
                    size = max(1, round(p.thickness / 2 * (1 << _SHIFT)))
                    cv2.circle(out, (int(q[0]), int(q[1])), size, colour, -1, cv2.LINE_AA, _SHIFT)
            elif p.type == kinds.LINE_LIST:
                for a, b in zip(pts[0::2, 0], pts[1::2, 0], strict=False):
                    cv2.line(
                        out,
                        (int(a[0]), int(a[1])),
                        (int(b[0]), int(b[1])),
                        colour,
                        width,
                        cv2.LINE_AA,
                        _SHIFT,
                    )
            else:  # LINE_LOOP, LINE_STRIP
                cv2.polylines(out, [pts], p.type == kinds.LINE_LOOP, colour, width, cv2.LINE_AA, _SHIFT)
        for t in ann.texts:
            scale = max(t.font_size, 6.0) / 22.0
            (w, h), base = cv2.getTextSize(t.text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
            x, y = round(t.position.x), round(t.position.y)
            if t.background_color.a > 0:
                under = out[max(y, 0) : max(y + h + base + 2, 0), max(x, 0) : max(x + w + 2, 0)]
                if under.size:
                    box = np.empty_like(under)
                    box[:] = _bgr(t.background_color)
                    a = float(t.background_color.a)
                    under[:] = (a * box + (1 - a) * under).astype(np.uint8)
            cv2.putText(
                out,
                t.text,
                (x + 1, y + h + 1),
                cv2.FONT_HERSHEY_SIMPLEX,
                scale,
                _bgr(t.text_color),
                1,
                cv2.LINE_AA,
            )
    return out


def _stamp_of(annotations: Any) -> int | None:
    for group in (annotations.points, annotations.texts, annotations.circles):
        for item in group:
            return int(item.timestamp.seconds) * 1_000_000_000 + int(item.timestamp.nanos)
    return None


def collect_tiles(path: Path, topics: Sequence[str] = (), every: int = 1, limit: int = 24) -> list[Tile]:
    """Annotated frames of ``path``: every ``every``-th frame of each overlaid image topic (``topics``:
    those image topics only), at most ``limit`` in all."""
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    overlays = run_metadata(path).get("graspbag.overlays")
    if not overlays:
        raise RecordingError(
            f"{path}: no graspbag.overlays metadata: preview reads outputs of graspbag run, convert, "
            "evaluate --mcap and compare --mcap"
        )
    image_of = {ann: img for ann, img in overlays.items() if not topics or img in topics}
    if topics and not image_of:
        raise RecordingError(
            f"{path}: --topic {', '.join(topics)} is not an annotated image topic; those are {', '.join(sorted(set(overlays.values())))}"
        )
    annotations: dict[tuple[str, int], list[Any]] = {}
    frames: dict[str, list[tuple[int, Any, Any]]] = {}
    with open_recording(path) as rec:
        wanted = sorted(set(image_of) | set(image_of.values()))
        for message in rec.messages(wanted):
            topic = message.channel.topic
            if topic in image_of and message.channel.msgtype == "foxglove.ImageAnnotations":
                ann = ImageAnnotations.FromString(message.data)
                stamp = _stamp_of(ann)
                if stamp is not None:
                    annotations.setdefault((image_of[topic], stamp), []).append(ann)
            elif is_image_type(message.channel.msgtype):
                frames.setdefault(topic, []).append((message.log_time_ns, message, rec.deserialise(message)))
    verdicts = _verdicts(path)
    tiles: list[Tile] = []
    for topic in sorted(frames):
        for k, (_t, message, decoded) in enumerate(frames[topic]):
            if k % every:
                continue
            try:
                frame = to_frame(message, decoded)
            except FrameError:
                continue
            bgr = np.ascontiguousarray(frame.rgb[:, :, ::-1])
            tiles.append(
                Tile(
                    draw_annotations(bgr, annotations.get((topic, frame.stamp_ns), [])),
                    topic,
                    frame.stamp_ns,
                    verdicts.get((topic, frame.stamp_ns)),
                )
            )
            if len(tiles) >= limit:
                return tiles
    return tiles


def _verdicts(path: Path) -> dict[tuple[str, int], bool]:
    """(image topic, stamp) → whether the top-ranked hypothesis of a labelled frame was right."""
    return {
        (r["source_topic"], int(r["stamp_ns"])): bool(r["labels"]["top1_correct"])
        for _, _, r in records(path, HYPOTHESES)
        if "labels" in r
    }


def contact_sheet(tiles: Sequence[Tile], columns: int = 4, width_px: int = 320) -> NDArray[np.uint8]:
    """Tiles side by side, each scaled to ``width_px`` wide and captioned with topic and stamp."""
    if not tiles:
        raise RecordingError("no annotated frames to show")
    cells = []
    for tile in tiles:
        h, w = tile.image.shape[:2]
        scaled = cv2.resize(
            tile.image, (width_px, max(1, round(h * width_px / w))), interpolation=cv2.INTER_AREA
        )
        caption = np.full((18, width_px, 3), 30, np.uint8)
        if tile.top1_correct is not None:  # a labelled frame: judged wrong frames stand out in red
            colour = (60, 170, 60) if tile.top1_correct else (40, 40, 220)
            cv2.rectangle(scaled, (0, 0), (width_px - 1, scaled.shape[0] - 1), colour, 4)
            caption[:] = colour
        verdict = "" if tile.top1_correct is None else "  right" if tile.top1_correct else "  WRONG"
        cv2.putText(
            caption,
            f"{tile.topic}  {tile.stamp_ns / 1e9:.3f} s{verdict}",
            (4, 13),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.38,
            (230, 230, 230),
            1,
            cv2.LINE_AA,
        )
        cells.append(np.vstack([scaled, caption]))
    cell_h = max(c.shape[0] for c in cells)
    cells = [np.vstack([c, np.zeros((cell_h - c.shape[0], width_px, 3), np.uint8)]) for c in cells]
    columns = min(columns, len(cells))
    blank = np.zeros_like(cells[0])
    rows = [
        np.hstack(cells[i : i + columns] + [blank] * (columns - len(cells[i : i + columns])))
        for i in range(0, len(cells), columns)
    ]
    return np.vstack(rows)


def write_preview(
    path: Path, out: Path, topics: Sequence[str] = (), every: int = 1, limit: int = 24, columns: int = 4
) -> int:
    """Write the contact sheet of ``path`` as PNG (or JPEG, by the suffix); returns its frame count."""
    suffix = out.suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        raise OutputError(f"{out}: name a .png or .jpg file")
    tiles = collect_tiles(path, topics, every, limit)
    sheet = contact_sheet(tiles, columns)
    ok, data = cv2.imencode(suffix, sheet, [cv2.IMWRITE_JPEG_QUALITY, 88] if suffix != ".png" else [])
    if not ok:
        raise OutputError(f"{out}: the contact sheet does not encode as {suffix}")
    write_atomic(out, data.tobytes(), "contact sheet")
    return len(tiles)
