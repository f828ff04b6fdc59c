"""Grasp rectangles: the 5-D grasp, its corners, angles modulo π.

Conventions (``docs/design.md``, checked against the real Cornell data): a rectangle is four vertices
``p0..p3`` in image pixels (x = column, y = row, origin top-left). Edges ``p0→p1`` and ``p2→p3`` run along
the jaw-closing direction; edges ``p1–p2`` and ``p3–p0`` are the two gripper plates. Hence

- plate centres ``c1 = (p1 + p2) / 2`` and ``c2 = (p3 + p0) / 2``;
- opening width ``w = |p0p1|``, plate length ``h = |p1p2|``;
- ``theta`` = direction of ``p0→p1``, modulo π, in ``[-π/2, π/2)``;
- ``(x, y)`` = the mean of the four vertices.

Vertex winding is mixed in the data, so nothing here depends on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def wrap_angle(theta_rad: float) -> float:
    """Return ``theta_rad`` modulo π, in ``[-π/2, π/2)``: a grasp and its 180° turn are the same grasp."""
    wrapped = (theta_rad + math.pi / 2) % math.pi - math.pi / 2
    # Float rounding can land exactly on +π/2; fold it back to keep the interval half-open.
    return -math.pi / 2 if wrapped >= math.pi / 2 else wrapped


def angle_difference(a_rad: float, b_rad: float) -> float:
    """Smallest difference between two grasp angles modulo π, in ``[0, π/2]``."""
    d = abs(a_rad - b_rad) % math.pi
    return min(d, math.pi - d)


@dataclass(frozen=True, slots=True)
class Grasp:
    """A parallel-jaw grasp ``(x, y, theta, h, w)`` in pixels of some image.

    Attributes:
        x_px: rectangle centre, column.
        y_px: rectangle centre, row.
        theta_rad: direction of the jaw-closing axis, in ``[-π/2, π/2)`` (normalised on construction).
        h_px: plate length (the rectangle's extent along the plates).
        w_px: opening width (distance between the plate centres).
    """

    x_px: float
    y_px: float
    theta_rad: float
    h_px: float
    w_px: float

    def __post_init__(self) -> None:
        values = (self.x_px, self.y_px, self.theta_rad, self.h_px, self.w_px)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"grasp values must be finite, got {values}")
        if self.h_px < 0 or self.w_px < 0:
            raise ValueError(f"grasp sizes must be >= 0, got h_px={self.h_px}, w_px={self.w_px}")
        object.__setattr__(self, "theta_rad", wrap_angle(float(self.theta_rad)))

    @classmethod
    def from_corners(cls, corners: ArrayLike) -> Grasp:
        """Build a grasp from four vertices ``p0..p3`` (shape ``(4, 2)``) in the Cornell convention."""
        p = np.asarray(corners, dtype=np.float64)
        if p.shape != (4, 2):
            raise ValueError(f"a rectangle has 4 vertices of (x, y), got an array of shape {p.shape}")
        opening = p[1] - p[0]
        centre = p.mean(axis=0)
        return cls(
            x_px=float(centre[0]),
            y_px=float(centre[1]),
            theta_rad=math.atan2(float(opening[1]), float(opening[0])),
            h_px=float(np.linalg.norm(p[2] - p[1])),
            w_px=float(np.linalg.norm(opening)),
        )

    @classmethod
    def from_plate_centres(cls, c1: ArrayLike, c2: ArrayLike, h_px: float) -> Grasp:
        """Build a grasp from its two plate centres and its plate length."""
        a = np.asarray(c1, dtype=np.float64)
        b = np.asarray(c2, dtype=np.float64)
        d = a - b
        centre = (a + b) / 2
        return cls(
            x_px=float(centre[0]),
            y_px=float(centre[1]),
            theta_rad=math.atan2(float(d[1]), float(d[0])),
            h_px=float(h_px),
            w_px=float(np.hypot(d[0], d[1])),
        )

    @property
    def centre(self) -> FloatArray:
        return np.array([self.x_px, self.y_px])

    @property
    def opening_direction(self) -> FloatArray:
        """Unit vector along the jaw-closing axis (``p0→p1``)."""
        return np.array([math.cos(self.theta_rad), math.sin(self.theta_rad)])

    @property
    def plate_direction(self) -> FloatArray:
        """Unit vector along the plates (``p1→p2``), the opening direction turned by +90°."""
        return np.array([-math.sin(self.theta_rad), math.cos(self.theta_rad)])

    @property
    def area_px2(self) -> float:
        return self.h_px * self.w_px

    # Written in Python floats: built for every hypothesis of every frame, where numpy's per-call cost
    # on 2-element arrays is most of the work (the same IEEE operations, the same values).
    def plate_centres(self) -> FloatArray:
        """The two plate centres ``c1, c2`` as a ``(2, 2)`` array."""
        cos, sin = math.cos(self.theta_rad), math.sin(self.theta_rad)
        hx, hy = cos * (self.w_px / 2), sin * (self.w_px / 2)
        return np.array([[self.x_px + hx, self.y_px + hy], [self.x_px - hx, self.y_px - hy]])

    def corners(self) -> FloatArray:
        """Four vertices ``p0..p3`` (shape ``(4, 2)``) such that ``from_corners`` gives this grasp back."""
        return np.array(self.corner_list())

    def corner_list(self) -> list[tuple[float, float]]:
        """:meth:`corners` as four ``(x, y)`` tuples of Python floats (for the message builders)."""
        cos, sin = math.cos(self.theta_rad), math.sin(self.theta_rad)
        dx, dy = cos * (self.w_px / 2), sin * (self.w_px / 2)
        nx, ny = -sin * (self.h_px / 2), cos * (self.h_px / 2)
        x, y = self.x_px, self.y_px
        return [
            (x - dx - nx, y - dy - ny),
            (x + dx - nx, y + dy - ny),
            (x + dx + nx, y + dy + ny),
            (x - dx + nx, y - dy + ny),
        ]


def corner_records(corners: ArrayLike, decimals: int | None = 3) -> list[dict[str, float]]:
    """Polygon corners as JSON objects ``{"x", "y"}`` (arrays of arrays are not in the JSON Schema
    subset Foxglove's viewer reads), rounded to ``decimals`` (None: exact)."""
    pts = (
        corners
        if isinstance(corners, list)
        else np.asarray(corners, dtype=np.float64).reshape(-1, 2).tolist()
    )
    if decimals is None:
        return [{"x": float(x), "y": float(y)} for x, y in pts]
    return [{"x": round(float(x), decimals), "y": round(float(y), decimals)} for x, y in pts]


def corners_from_records(records: list[dict[str, float]]) -> NDArray[np.float64]:
    """The inverse of :func:`corner_records`: ``(N, 2)`` float64."""
    return np.array([[r["x"], r["y"]] for r in records], dtype=np.float64).reshape(-1, 2)
