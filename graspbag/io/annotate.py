"""Foxglove message builders (protobuf, from ``foxglove-schemas-protobuf``); no file access here."""

from __future__ import annotations

import functools
from collections.abc import Iterable

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from google.protobuf.timestamp_pb2 import Timestamp
from numpy.typing import ArrayLike

RGBA = tuple[float, float, float, float]
GREEN: RGBA = (0.1, 0.9, 0.2, 1.0)
RED: RGBA = (0.95, 0.2, 0.15, 1.0)
YELLOW: RGBA = (1.0, 0.85, 0.0, 1.0)
FAINT_YELLOW: RGBA = (1.0, 0.85, 0.0, 0.45)  #: the unlabelled hypotheses below the labelled few
CYAN: RGBA = (0.0, 0.8, 1.0, 1.0)
WHITE: RGBA = (1.0, 1.0, 1.0, 1.0)
# The enum values as plain ints: the generated enum wrapper's attribute lookup runs Python code per call.
_LINE_LOOP = PointsAnnotation.Type.Value("LINE_LOOP")
_POINTS = PointsAnnotation.Type.Value("POINTS")


def timestamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


@functools.cache
def color(rgba: RGBA) -> Color:
    """A colour message (cached: a message passed to another message's constructor is copied, so a
    shared one is never changed)."""
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def line_loop(corners: ArrayLike, rgba: RGBA, stamp_ns: int, thickness: float = 2.0) -> PointsAnnotation:
    """A closed polygon in image pixels (Foxglove's image coordinates put pixel centres at +0.5)."""
    pts = corners if isinstance(corners, list) else np.asarray(corners, dtype=np.float64).tolist()
    return PointsAnnotation(
        timestamp=timestamp(stamp_ns),
        type=_LINE_LOOP,
        points=[_point(x, y) for x, y in pts],
        outline_color=color(rgba),
        thickness=thickness,
    )


def points(
    xy: Iterable[tuple[float, float]], rgba: RGBA, stamp_ns: int, size: float = 6.0
) -> PointsAnnotation:
    return PointsAnnotation(
        timestamp=timestamp(stamp_ns),
        type=_POINTS,
        points=[_point(x, y) for x, y in xy],
        outline_color=color(rgba),
        fill_color=color(rgba),
        thickness=size,
    )


def text(
    x: float, y: float, label: str, stamp_ns: int, rgba: RGBA = WHITE, size: float = 12.0
) -> TextAnnotation:
    return TextAnnotation(
        timestamp=timestamp(stamp_ns),
        position=_point(x, y),
        text=label,
        font_size=size,
        text_color=color(rgba),
        background_color=color((0.0, 0.0, 0.0, 0.6)),
    )


class LabelLayout:
    """Text boxes placed so that none covers another: a label that would overlap one placed before moves
    down below it. Boxes are estimated as the viewer draws them (top-left at the position, about 0.62 of
    the font size a character wide, the font size plus padding high)."""

    def __init__(self) -> None:
        self.boxes: list[tuple[float, float, float, float]] = []

    def reserve(self, x: float, y: float, label: str, size: float) -> None:
        """A box nothing placed later may cover (the status line), where it is."""
        self.boxes.append(_box(x, y, label, size))

    def place(self, x: float, y: float, label: str, size: float) -> tuple[float, float]:
        """Where ``label`` goes: at ``(x, y)``, or below the boxes it would cover."""
        box = _box(x, y, label, size)
        while hits := [b for b in self.boxes if _overlap(box, b)]:
            box = _box(x, max(b[1] + b[3] for b in hits) + 1.0, label, size)
        self.boxes.append(box)
        return box[0], box[1]


def _box(x: float, y: float, label: str, size: float) -> tuple[float, float, float, float]:
    return x, y, 0.62 * size * len(label), size + 4.0


def _overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def compressed_image(data: bytes, fmt: str, stamp_ns: int, frame_id: str) -> CompressedImage:
    return CompressedImage(timestamp=timestamp(stamp_ns), frame_id=frame_id, data=data, format=fmt)


def _point(x: float, y: float) -> Point2:
    # graspbag puts pixel centres at integers; Foxglove's image panel puts them at +0.5.
    return Point2(x=float(x) + 0.5, y=float(y) + 0.5)
