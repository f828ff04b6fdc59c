"""The Cornell rectangle metric with exact polygon IoU.

A predicted grasp is correct when, for **any** ground-truth positive rectangle, the polygon IoU is
``> iou_threshold`` (0.25) and the angle difference modulo π is ``<= angle_threshold_deg`` (30°).

IoU is computed exactly by convex polygon clipping (Sutherland–Hodgman in float64), never by
rasterising: the raster IoU of common grasp codebases is off by up to 0.026 and clips at the image's
top/left edge only. Ground-truth quadrilaterals are used as annotated (their convex hull, so vertex
winding and a slightly non-convex annotation do not matter); predictions are exact rectangles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from graspbag.core.grasp import FloatArray, Grasp, angle_difference
from graspbag.errors import ConfigError


def _as_polygon(points: ArrayLike) -> FloatArray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise ValueError(f"a polygon needs >= 3 vertices of (x, y), got an array of shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("polygon vertices must be finite")
    return p


def polygon_area(points: ArrayLike) -> float:
    """Unsigned area of a simple polygon (shoelace formula), any winding."""
    p = _as_polygon(points)
    x, y = p[:, 0], p[:, 1]
    return abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) / 2


def convex_hull(points: ArrayLike) -> FloatArray:
    """Convex hull in counter-clockwise order (maths axes), by Andrew's monotone chain, in float64."""
    p = _as_polygon(points)
    pts = sorted(set(map(tuple, p.tolist())))
    if len(pts) < 3:
        return np.array(pts, dtype=np.float64).reshape(-1, 2)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    upper: list[tuple[float, float]] = []
    for seq, out in ((pts, lower), (pts[::-1], upper)):
        for q in seq:
            while len(out) >= 2 and cross(out[-2], out[-1], q) <= 0:
                out.pop()
            out.append(q)
    return np.array(lower[:-1] + upper[:-1], dtype=np.float64)


Point = tuple[float, float]


def _area(poly: list[Point]) -> float:
    """Unsigned shoelace area of plain (x, y) tuples."""
    n = len(poly)
    twice = sum(poly[k][0] * poly[(k + 1) % n][1] - poly[(k + 1) % n][0] * poly[k][1] for k in range(n))
    return abs(twice) / 2


def _clip(subject: list[Point], clipper: list[Point]) -> list[Point]:
    """Sutherland–Hodgman: the part of convex ``subject`` inside convex, counter-clockwise ``clipper``.
    Plain floats (float64) rather than numpy: a quadrilateral is too small for arrays to pay off."""
    out = subject
    for k, (ax, ay) in enumerate(clipper):
        if not out:
            break
        bx, by = clipper[(k + 1) % len(clipper)]
        ex, ey = bx - ax, by - ay
        sides = [ex * (py - ay) - ey * (px - ax) for px, py in out]  # >= 0: inside
        kept: list[Point] = []
        for m, (px, py) in enumerate(out):
            qx, qy = out[(m + 1) % len(out)]
            sp, sq = sides[m], sides[(m + 1) % len(out)]
            if sp >= 0:
                kept.append((px, py))
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                kept.append((px + (qx - px) * t, py + (qy - py) * t))
        out = kept
    return out


def polygon_iou(a: ArrayLike, b: ArrayLike) -> float:
    """Exact intersection over union of two convex polygons (vertex order and winding are free).

    Each polygon is replaced by its convex hull, so a self-intersecting vertex order still gives the
    area of the intended quadrilateral. The clipping is done here in float64: OpenCV's
    ``intersectConvexConvex`` (5.1.0) returns 0 for nested rectangles with nearly collinear edges.
    """
    pa, pb = _as_polygon(a), _as_polygon(b)
    origin = np.minimum(pa.min(axis=0), pb.min(axis=0))  # a local origin keeps the products small
    ha = [(float(x), float(y)) for x, y in convex_hull(pa - origin)]
    hb = [(float(x), float(y)) for x, y in convex_hull(pb - origin)]
    if len(ha) < 3 or len(hb) < 3:
        return 0.0
    area_a, area_b = _area(ha), _area(hb)
    if area_a <= 0.0 or area_b <= 0.0:
        return 0.0
    clipped = _clip(ha, hb)
    inter = _area(clipped) if len(clipped) >= 3 else 0.0
    inter = min(inter, area_a, area_b)
    union = area_a + area_b - inter
    return inter / union if union > 0 else 0.0


@dataclass(frozen=True, slots=True)
class MetricConfig:
    """Thresholds of the rectangle metric (Jiang et al. 2011)."""

    iou_threshold: float = 0.25
    angle_threshold_deg: float = 30.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.iou_threshold < 1.0:
            raise ConfigError(f"iou_threshold must be in [0, 1), got {self.iou_threshold}")
        if not 0.0 < self.angle_threshold_deg <= 90.0:
            raise ConfigError(f"angle_threshold_deg must be in (0, 90], got {self.angle_threshold_deg}")


@dataclass(frozen=True, slots=True)
class Match:
    """How a prediction compares with the closest ground-truth rectangle."""

    correct: bool
    best_iou: float
    angle_error_deg: float
    truth_index: int


@dataclass(frozen=True, slots=True)
class _Truth:
    """A ground-truth rectangle made ready once for every hypothesis it is compared with: its hull
    about a local origin, area, angle and bounding box."""

    origin: tuple[float, float]
    hull: list[Point]
    area: float
    theta_rad: float
    box: tuple[float, float, float, float]  #: x0, y0, x1, y1

    @staticmethod
    def of(corners: ArrayLike) -> _Truth:
        p = _as_polygon(corners)
        lo, hi = p.min(axis=0), p.max(axis=0)
        hull = [(float(x), float(y)) for x, y in convex_hull(p - lo)]
        area = _area(hull) if len(hull) >= 3 else 0.0
        box = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        return _Truth((box[0], box[1]), hull, area, Grasp.from_corners(corners).theta_rad, box)

    def iou(self, rect: list[Point]) -> float:
        """Exact IoU with a predicted rectangle's four corners (convex, in order): what
        :func:`polygon_iou` computes, without its general-polygon preparation; 0 when their bounding
        boxes do not overlap."""
        xs, ys = [q[0] for q in rect], [q[1] for q in rect]
        x0, y0, x1, y1 = self.box
        if self.area <= 0.0 or max(xs) <= x0 or min(xs) >= x1 or max(ys) <= y0 or min(ys) >= y1:
            return 0.0
        ox, oy = self.origin
        subject = [(x - ox, y - oy) for x, y in rect]
        area = _area(subject)
        if area <= 0.0:
            return 0.0
        clipped = _clip(subject, self.hull)
        inter = min(_area(clipped) if len(clipped) >= 3 else 0.0, area, self.area)
        union = area + self.area - inter
        return inter / union if union > 0 else 0.0


def match_grasp(
    pred: Grasp,
    truths: Sequence[ArrayLike],
    config: MetricConfig = MetricConfig(),
) -> Match:
    """Compare a prediction with every ground-truth rectangle (each ``(4, 2)`` corners).

    Returns the first ground truth that makes the prediction correct, or else the one with the highest
    IoU, so that a wrong prediction still reports how close it came. ``truth_index`` is -1 when there is
    no ground truth at all.
    """
    return _match(pred, [_Truth.of(c) for c in truths], config)


def _match(pred: Grasp, truths: list[_Truth], config: MetricConfig) -> Match:
    rect = pred.corner_list()
    limit = math.radians(config.angle_threshold_deg)
    best = Match(False, 0.0, 90.0, -1)
    for i, truth in enumerate(truths):
        d_theta = angle_difference(pred.theta_rad, truth.theta_rad)
        iou = truth.iou(rect)
        if iou > config.iou_threshold and d_theta <= limit + 1e-12:
            return Match(True, iou, math.degrees(d_theta), i)
        if best.truth_index < 0 or iou > best.best_iou:
            best = Match(False, iou, math.degrees(d_theta), i)
    return best


def is_correct(
    pred: Grasp | None, truths: Sequence[ArrayLike], config: MetricConfig = MetricConfig()
) -> bool:
    """The rectangle metric; a hypothesis that decoded to "no grasp" (``None``) counts as wrong."""
    return pred is not None and match_grasp(pred, truths, config).correct


@dataclass(frozen=True, slots=True)
class FrameScore:
    """One labelled frame's hypotheses under the rectangle metric (best first, as ranked)."""

    correct: tuple[bool, ...]  #: per hypothesis, in rank order ("no grasp" is wrong)
    rectangles: int  #: ground-truth positives it was scored against
    best_iou: float  #: of the best-matching hypothesis (a correct one when there is one); NaN if none
    best_angle_deg: float

    @property
    def top1(self) -> bool:
        return bool(self.correct) and self.correct[0]

    @property
    def any_correct(self) -> bool:
        return any(self.correct)

    def as_record(self) -> dict[str, object]:
        """Plain JSON values (NaN left out: the viewer reads no nullable types)."""
        rec: dict[str, object] = {
            "rectangles": self.rectangles,
            "top1_correct": self.top1,
            "any_correct": self.any_correct,
            "correct_share": sum(self.correct) / len(self.correct) if self.correct else 0.0,
        }
        if math.isfinite(self.best_iou):
            rec["best_iou"], rec["best_angle_deg"] = self.best_iou, self.best_angle_deg
        return rec


def score_frame(
    grasps: Sequence[Grasp | None], truths: Sequence[ArrayLike], config: MetricConfig = MetricConfig()
) -> FrameScore:
    """Every hypothesis of a frame (``None``: no grasp) against its ground truth; the best match is the
    first correct hypothesis, else the one of highest IoU."""
    prepared = [_Truth.of(c) for c in truths]  # once per frame, not once per hypothesis
    matches = [None if g is None else _match(g, prepared, config) for g in grasps]
    found = [m for m in matches if m is not None and m.truth_index >= 0]
    best = next((m for m in found if m.correct), max(found, key=lambda m: m.best_iou, default=None))
    return FrameScore(
        tuple(m is not None and m.correct for m in matches),
        len(truths),
        math.nan if best is None else best.best_iou,
        math.nan if best is None else best.angle_error_deg,
    )


@dataclass(slots=True)
class Accuracy:
    """Top-1, lower- and upper-limit accuracy over labelled frames (paper Tables 1 and 2)."""

    frames: int = 0
    top1: int = 0
    upper: int = 0
    correct: int = 0
    hypotheses: int = 0

    def add(self, score: FrameScore) -> None:
        self.frames += 1
        self.top1 += score.top1
        self.upper += score.any_correct
        self.correct += sum(score.correct)
        self.hypotheses += len(score.correct)

    def merge(self, other: Accuracy) -> None:
        for name in ("frames", "top1", "upper", "correct", "hypotheses"):
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def as_dict(self) -> dict[str, float | int]:
        """Counts (exact, to add up across recordings) and shares (when a frame was labelled)."""
        out: dict[str, float | int] = {
            "labelled_frames": self.frames,
            "top1_correct": self.top1,
            "any_correct": self.upper,
            "correct_hypotheses": self.correct,
            "hypotheses": self.hypotheses,
        }
        if self.frames:
            out.update(
                top1=round(self.top1 / self.frames, 4),
                lower=round(self.correct / max(self.hypotheses, 1), 4),
                upper=round(self.upper / self.frames, 4),
            )
        return out

    @staticmethod
    def of(d: dict[str, Any]) -> Accuracy:
        """Back from :meth:`as_dict`."""
        return Accuracy(
            int(d.get("labelled_frames", 0)),
            int(d.get("top1_correct", 0)),
            int(d.get("any_correct", 0)),
            int(d.get("correct_hypotheses", 0)),
            int(d.get("hypotheses", 0)),
        )


def top1_agreement(
    a: Sequence[Grasp | None], b: Sequence[Grasp | None], config: MetricConfig = MetricConfig()
) -> float:
    """Share of frames whose top-1 grasps are the same rectangle under the rectangle metric (or both
    "no grasp"): how often two ways of running one model pick the same grasp."""
    same = 0
    for x, y in zip(a, b, strict=True):
        if x is None or y is None:
            same += x is None and y is None
        else:
            same += is_correct(y, [x.corners()], config)
    return same / max(len(a), 1)
