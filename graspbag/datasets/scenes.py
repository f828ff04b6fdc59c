"""Cornell-like synthetic scenes: everyday objects on a light table seen from above, labelled the way
Cornell's annotators label (``graspbag synth --scene cornell``).

What the real sample shows and this renders (``docs/real-model.md`` has the figures): a white,
slightly warm table filling the standard crop (median RGB 217/205/205), its back edge and a white
wall at the top, carpet and clutter outside its edges; small objects (tens to a couple of hundred
pixels long), often dark, some saturated, some nearly as light as the table, with rounded 3D shading,
specular highlights and soft short shadows; the Kinect camera's noise, blur and white balance. The
objects sit left of and below the image centre (positive-rectangle centres at x 226-285, y 225-301
px, 5th-95th percentile).

Labels: two to six positives per object spread along it, each closing across the object where it is
(the chord through the mask, plus a margin on each side), plate lengths and margins drawn per object
(Cornell's positive widths: 18-82 px, plates 15-42 px), with the annotator's jitter of a few degrees
and pixels. Negatives as the plain generator's: turned, off the object, too wide.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from graspbag.core.grasp import FloatArray, Grasp
from graspbag.core.transforms import Affine

WIDTH_PX, HEIGHT_PX = 640, 480
Segment = tuple[tuple[float, float], tuple[float, float], int]  #: start, end, grasps along it


@dataclass(frozen=True, slots=True)
class Part:
    """An everyday object in its own frame: filled polygons, holes, and where an annotator would grasp
    it (segments along which grasps close across the object)."""

    outer: list[FloatArray]
    holes: list[FloatArray]
    segments: list[Segment]
    printed: bool = False  #: a printed surface (boxes, packets): patches of colour on it


def _ellipse(cx: float, cy: float, a: float, b: float, n: int = 48) -> FloatArray:
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.stack([cx + a * np.cos(t), cy + b * np.sin(t)], 1)


def _rounded(cx: float, cy: float, length: float, thickness: float, radius: float) -> FloatArray:
    """A rectangle with rounded corners, ``length`` along x."""
    r = min(radius, length / 2, thickness / 2)
    hx, hy = length / 2 - r, thickness / 2 - r
    pts = []
    for (sx, sy), start in (((1, 1), 0.0), ((-1, 1), 0.5), ((-1, -1), 1.0), ((1, -1), 1.5)):
        for a in np.linspace(start * math.pi, (start + 0.5) * math.pi, 6):
            pts.append((cx + sx * hx + r * math.cos(a), cy + sy * hy + r * math.sin(a)))
    return np.array(pts)


def _tool(rng: np.random.Generator) -> Part:
    """A screwdriver, brush or knife: a thick handle and a thin shaft along x."""
    lh, th = rng.uniform(45, 85), rng.uniform(14, 26)
    ls, ts = rng.uniform(35, 100), rng.uniform(4, 11)
    x0 = -(lh + ls) / 2
    outer = [_rounded(x0 + lh / 2, 0, lh, th, th / 2), _rounded(x0 + lh + ls / 2 - 2, 0, ls + 4, ts, ts / 3)]
    segments: list[Segment] = [((x0 + 8, 0), (x0 + lh - 8, 0), int(rng.integers(2, 4)))]
    if rng.uniform() < 0.7:
        segments.append(((x0 + lh + 10, 0), (x0 + lh + ls - 8, 0), int(rng.integers(1, 3))))
    return Part(outer, [], segments)


def _utensil(rng: np.random.Generator) -> Part:
    """A spoon or spatula: a stick and a wider head at one end."""
    ls, ts = rng.uniform(70, 140), rng.uniform(6, 13)
    a, b = rng.uniform(16, 30), rng.uniform(11, 22)
    x0 = -(ls + 2 * a) / 2
    outer = [_rounded(x0 + ls / 2, 0, ls + 4, ts, ts / 2), _ellipse(x0 + ls + a, 0, a, b)]
    return Part(outer, [], [((x0 + 10, 0), (x0 + ls - 6, 0), int(rng.integers(2, 4)))])


def _bottle(rng: np.random.Generator) -> Part:
    """A bottle lying down: a rounded body and a narrow neck."""
    lb, wb = rng.uniform(60, 120), rng.uniform(28, 56)
    ln, wn = rng.uniform(14, 30), rng.uniform(12, 20)
    x0 = -(lb + ln) / 2
    outer = [_rounded(x0 + lb / 2, 0, lb, wb, wb / 3), _rounded(x0 + lb + ln / 2 - 3, 0, ln + 6, wn, 3)]
    segments: list[Segment] = [((x0 + 12, 0), (x0 + lb - 12, 0), int(rng.integers(2, 4)))]
    segments.append(((x0 + lb + ln / 2, 0), (x0 + lb + ln / 2, 0), 1))
    return Part(outer, [], segments)


def _mug(rng: np.random.Generator) -> Part:
    """A mug or cup seen from above: a round body and a handle loop."""
    r = rng.uniform(22, 38)
    hw, hr = rng.uniform(6, 10), rng.uniform(10, 16)
    loop = _ellipse(r + hr * 0.6, 0, hr, hr * 1.2)
    hole = _ellipse(r + hr * 0.6, 0, max(hr - hw, 3), max(hr * 1.2 - hw, 3))
    body = _ellipse(0, 0, r, r)
    segments: list[Segment] = [
        ((0, 0), (0, 0), 1),
        ((r + hr * 0.6 + hr - hw / 2, -2), (r + hr * 0.6 + hr - hw / 2, 2), 1),
    ]
    return Part([loop, body], [hole], segments)


def _blob(rng: np.random.Generator) -> Part:
    """A soft, irregular object (a sponge, a toy, a bag): a smooth random outline, elongated."""
    t = np.linspace(0, 2 * math.pi, 72, endpoint=False)
    r = np.ones_like(t)
    for k in (2, 3, 4, 5):
        r += rng.uniform(0, 0.16 / k * 2) * np.cos(k * t + rng.uniform(0, 2 * math.pi))
    size, aspect = rng.uniform(28, 70), rng.uniform(0.35, 0.9)
    poly = np.stack([size * r * np.cos(t), size * aspect * r * np.sin(t)], 1)
    return Part([poly], [], [((-size * 0.55, 0), (size * 0.55, 0), int(rng.integers(2, 5)))])


def _glasses(rng: np.random.Generator) -> Part:
    """Folded glasses: two lenses joined by a bridge, the temples across them."""
    a, b = rng.uniform(16, 24), rng.uniform(11, 17)
    gap = rng.uniform(6, 14)
    cx = a + gap / 2
    outer = [_ellipse(-cx, 0, a, b), _ellipse(cx, 0, a, b), _rounded(0, -b * 0.4, gap + 8, 5, 2)]
    outer.append(_rounded(0, -b * 0.2, 2 * (a + cx) + 4, 4, 2))
    return Part(outer, [], [((-cx, 0), (cx, 0), 2), ((0, -b * 0.4), (0, -b * 0.4), 1)])


def _slab(rng: np.random.Generator) -> Part:
    """A remote control, a phone, a stapler, a packet: a long rounded box."""
    length, width = rng.uniform(70, 170), rng.uniform(22, 52)
    outer = [_rounded(0, 0, length, width, rng.uniform(3, width / 2))]
    n = int(rng.integers(2, 6))
    return Part(outer, [], [((-length / 2 + 12, 0), (length / 2 - 12, 0), n)], printed=rng.uniform() < 0.6)


def _carton(rng: np.random.Generator) -> Part:
    """A printed carton or tin: a box graspable across either side where it fits."""
    a, b = rng.uniform(35, 85), rng.uniform(25, 60)
    segments: list[Segment] = [((-a / 2 + 10, 0), (a / 2 - 10, 0), 2), ((0, -b / 2 + 8), (0, b / 2 - 8), 2)]
    return Part([_rounded(0, 0, a, b, 3)], [], segments, printed=True)


def _tape(rng: np.random.Generator) -> Part:
    """Tape, a bracelet, a roll: a ring graspable on its rim, closing radially."""
    big = rng.uniform(22, 45)
    rim = rng.uniform(6, min(16, big * 0.5))
    n, a0 = int(rng.integers(2, 5)), rng.uniform(0, 2 * math.pi)
    segments: list[Segment] = []
    for a in a0 + np.arange(n) * 2 * math.pi / n:
        p = ((big - rim / 2) * math.cos(a), (big - rim / 2) * math.sin(a))
        segments.append((p, (p[0] - 0.01 * math.sin(a), p[1] + 0.01 * math.cos(a)), 1))  # runs tangentially
    return Part([_ellipse(0, 0, big, big)], [_ellipse(0, 0, big - rim, big - rim)], segments)


PARTS: dict[str, Callable[[np.random.Generator], Part]] = {
    "tool": _tool,
    "utensil": _utensil,
    "bottle": _bottle,
    "mug": _mug,
    "blob": _blob,
    "glasses": _glasses,
    "slab": _slab,
    "carton": _carton,
    "tape": _tape,
}


# --- Labels: grasps across the object where it is ----------------------------------------------------


def _object_mask(part: Part, pad: int = 4) -> tuple[NDArray[np.uint8], FloatArray]:
    """The part rasterised at 1 px in its own frame, and the frame's origin in the raster."""
    pts = np.concatenate(part.outer)
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    size = np.ceil(hi - lo).astype(int) + 1
    mask = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillPoly(mask, [np.round(p - lo).astype(np.int32) for p in part.outer], 1)
    if part.holes:
        cv2.fillPoly(mask, [np.round(p - lo).astype(np.int32) for p in part.holes], 0)
    return mask, -lo


def _on(mask: NDArray[np.uint8], origin: FloatArray, q: FloatArray) -> bool:
    """Whether object-frame point ``q`` is on the object."""
    x, y = np.round(q + origin).astype(int)
    return bool(0 <= y < mask.shape[0] and 0 <= x < mask.shape[1] and mask[y, x])


def _chord(
    mask: NDArray[np.uint8], origin: FloatArray, p: FloatArray, d: FloatArray
) -> tuple[FloatArray, float] | None:
    """The stretch of the object through ``p`` along ``d``: its centre and length, or None off it."""

    if not _on(mask, origin, p):
        return None
    ends = []
    for sign in (-1.0, 1.0):
        s = 0.0
        while _on(mask, origin, p + sign * (s + 0.5) * d) and s < 400:
            s += 0.5
        ends.append(p + sign * s * d)
    return (ends[0] + ends[1]) / 2, float(np.linalg.norm(ends[1] - ends[0])) + 1.0


def label(
    part: Part, rng: np.random.Generator, plate_px: float, margin_px: float, max_opening_px: float
) -> list[Grasp]:
    """Positives along each of the part's segments, closing across the object: the chord through the
    mask plus a margin on each side, jittered a little as a person's clicks are, and kept where the
    gripper opens that wide and both plates come down off the object."""
    mask, origin = _object_mask(part)
    out = []
    for (x0, y0), (x1, y1), count in part.segments:
        along = np.array([x1 - x0, y1 - y0], float)
        along = along / np.linalg.norm(along) if np.linalg.norm(along) > 1e-9 else np.array([1.0, 0.0])
        across = np.array([-along[1], along[0]])
        for t in np.linspace(0, 1, count) if count > 1 else [0.5]:
            p = np.array([x0 + t * (x1 - x0), y0 + t * (y1 - y0)])
            chord = _chord(mask, origin, p, across)
            if chord is None:
                continue
            centre, length = chord
            theta = math.atan2(across[1], across[0]) + math.radians(rng.normal(0, 4))
            jitter = rng.normal(0, 1.5, 2)
            g = Grasp(centre[0] + jitter[0], centre[1] + jitter[1], theta, plate_px, length + 2 * margin_px)
            if g.w_px > max_opening_px or any(_on(mask, origin, q) for q in g.plate_centres()):
                continue  # too wide to close on, or a plate would come down on another part
            out.append(g)
    return out


# --- Rendering -----------------------------------------------------------------------------------------


def _noise(
    rng: np.random.Generator, cells: int, shape: tuple[int, int] = (HEIGHT_PX, WIDTH_PX)
) -> NDArray[np.float32]:
    h, w = shape
    coarse = rng.uniform(-1, 1, size=(max(2, h * cells // w), cells)).astype(np.float32)
    return np.asarray(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC), np.float32)


def table_scene(rng: np.random.Generator) -> NDArray[np.float32]:
    """The table (brighter towards the camera: 217/205/205 at row 150, 229/219/218 at row 380 in the
    real sample), the board standing at its back edge (near row 128, about 170 grey and warmer) that
    ends in a dark gap on the right, carpet beyond the table's side, clutter on the carpet (RGB float)."""
    ys, xs = np.mgrid[0:HEIGHT_PX, 0:WIDTH_PX].astype(np.float32)
    white = np.array([217, 205, 205], np.float32) * rng.uniform(0.97, 1.03, 3).astype(np.float32)
    white *= np.float32(rng.uniform(0.95, 1.08))
    light = 1 + rng.uniform(0.03, 0.1) * (ys - 150) / 230 + 0.03 * _noise(rng, 3)
    light -= 0.04 * ((xs - 320) / 400) ** 2
    img = white * light[..., None]
    img += (1.5 * _noise(rng, 90) + rng.normal(0, 0.8, (HEIGHT_PX, WIDTH_PX)).astype(np.float32))[..., None]
    dark = np.array([35, 30, 28], np.float32) * rng.uniform(0.6, 1.6, 3).astype(np.float32)
    carpet = np.array([95, 80, 70], np.float32) * rng.uniform(0.6, 1.3, 3).astype(np.float32)
    texture = (1 + 0.25 * _noise(rng, 160) + 0.12 * _noise(rng, 20))[..., None]
    # Where the table ends: its back edge (the board above it, most of the time) and its right side.
    back = rng.uniform(90, 145) + (xs - 320) * rng.uniform(-0.04, 0.04)
    right = rng.uniform(540, 680) + (ys - 240) * rng.uniform(-0.15, 0.15)
    board = (ys < back).astype(np.float32) if rng.uniform() < 0.8 else np.zeros_like(ys)
    board_colour = np.array([183, 164, 161], np.float32) * rng.uniform(0.85, 1.1) * rng.uniform(0.96, 1.04, 3)
    board_shade = (1 - 0.12 * np.clip((back - ys) / 90, 0, 1))[..., None]
    gap = ((xs > rng.uniform(400, 560)) & (ys < back)).astype(np.float32)
    side = (xs > right).astype(np.float32)
    for mask, colour in (
        (board, board_colour * board_shade),
        (gap * board, dark * texture),
        (side, carpet * texture),
    ):
        m = cv2.GaussianBlur(mask, (0, 0), 1.0)[..., None]
        img = img * (1 - m) + colour * m
    edge = np.exp(-(((ys - back) / 1.5) ** 2)) * (board > 0).any()
    img *= (1 - rng.uniform(0.05, 0.25) * edge)[..., None]
    beyond = np.maximum(side, gap * board)
    for _ in range(int(rng.integers(0, 4))):  # clutter off the table: boxes, feet, cables
        cx, cy = rng.uniform(420, 700), rng.uniform(0, HEIGHT_PX)
        poly = _ellipse(cx, cy, rng.uniform(10, 40), rng.uniform(8, 30), 12) + rng.normal(0, 3, (12, 2))
        m = np.zeros((HEIGHT_PX, WIDTH_PX), np.float32)
        cv2.fillPoly(m, [np.round(poly).astype(np.int32)], 1.0)
        m = (m * beyond)[..., None]
        img = img * (1 - m) + rng.uniform(30, 230, 3).astype(np.float32) * m
    out: NDArray[np.float32] = img.astype(np.float32)
    return out


def _albedo(rng: np.random.Generator) -> NDArray[np.float32]:
    """An object's colour: often dark, often saturated, sometimes nearly the table's."""
    kind = rng.choice(3, p=[0.35, 0.45, 0.2])
    if kind == 0:
        hsv = [rng.integers(0, 180), rng.integers(0, 120), rng.integers(15, 75)]
    elif kind == 1:
        hsv = [rng.integers(0, 180), rng.integers(110, 256), rng.integers(70, 235)]
    else:
        hsv = [rng.integers(0, 180), rng.integers(0, 45), rng.integers(165, 245)]
    rgb = cv2.cvtColor(np.array([[hsv]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
    return np.asarray(rgb, np.float32)


def render_object(
    img: NDArray[np.float32], part: Part, pose: Affine, rng: np.random.Generator
) -> NDArray[np.float32]:
    """The part drawn at ``pose`` on ``img``: its soft shadow, a rounded 3D shading from its distance to
    the edge (Lambert and a specular highlight from one light), its colour and print."""
    scale = 4
    hi = np.zeros((HEIGHT_PX * scale, WIDTH_PX * scale), np.uint8)

    def pts(poly: FloatArray) -> NDArray[np.int32]:
        return np.round((pose.apply(poly) + 0.5) * scale - 0.5).astype(np.int32)

    cv2.fillPoly(hi, [pts(p) for p in part.outer], 255)
    if part.holes:
        cv2.fillPoly(hi, [pts(p) for p in part.holes], 0)
    alpha = cv2.resize(hi, (WIDTH_PX, HEIGHT_PX), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    # Shadow: the mask blurred and pushed away from the light.
    light = rng.uniform(0, 2 * math.pi)
    reach = rng.uniform(2, 8)
    shadow = cv2.GaussianBlur(alpha, (0, 0), rng.uniform(2.5, 7))
    shadow = cv2.warpAffine(
        shadow,
        np.array([[1, 0, -reach * math.cos(light)], [0, 1, -reach * math.sin(light)]], np.float32),
        (WIDTH_PX, HEIGHT_PX),
    )
    img = img * (1 - rng.uniform(0.15, 0.45) * shadow)[..., None]
    # Height from the distance to the edge, rounded over a few pixels; normals from its gradient.
    binary = (alpha > 0.5).astype(np.uint8)
    dist = cv2.distanceTransform(binary, cv2.DIST_L2, 3)
    rounding = rng.uniform(3, 14)
    height = np.sqrt(np.clip(1 - (1 - np.minimum(dist, rounding) / rounding) ** 2, 0, 1)) * rounding
    height = np.asarray(cv2.GaussianBlur(height, (0, 0), 1.0), np.float64)
    gy, gx = np.gradient(height)
    n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    elevation = rng.uniform(math.radians(40), math.radians(75))
    ldir = np.array(
        [math.cos(light) * math.cos(elevation), math.sin(light) * math.cos(elevation), math.sin(elevation)]
    )
    diffuse = np.clip(n @ ldir, 0, 1).astype(np.float32)
    half = ldir + np.array([0, 0, 1.0])
    half /= np.linalg.norm(half)
    specular = (np.clip(n @ half, 0, 1) ** rng.uniform(10, 60)).astype(np.float32) * rng.uniform(0, 0.6)
    colour = _albedo(rng)
    layer = np.broadcast_to(colour, (HEIGHT_PX, WIDTH_PX, 3)).copy()
    layer *= (1 + 0.08 * _noise(rng, int(rng.integers(20, 80))))[..., None]
    if part.printed:  # patches of other colours: a label, a logo, a picture
        for _ in range(int(rng.integers(2, 7))):
            c = pose.apply(np.array(part.outer[0]).mean(0)) + rng.normal(0, 14, 2)
            sz = rng.uniform(4, 18, 2)
            box = cv2.boxPoints(
                ((float(c[0]), float(c[1])), (float(sz[0]), float(sz[1])), float(rng.uniform(0, 180)))
            )
            m = np.zeros((HEIGHT_PX, WIDTH_PX), np.float32)
            cv2.fillPoly(m, [np.round(box).astype(np.int32)], 1.0)
            layer = layer * (1 - m[..., None]) + _albedo(rng) * m[..., None]
    shaded = layer * (0.55 + 0.55 * diffuse)[..., None] + 255 * specular[..., None]
    return np.asarray(img * (1 - alpha[..., None]) + shaded * alpha[..., None], np.float32)


def camera(img: NDArray[np.float32], rng: np.random.Generator) -> NDArray[np.uint8]:
    """The Kinect's look: white balance, gamma, a little blur, noise (some of it in colour)."""
    img = img * rng.uniform(0.97, 1.03, 3).astype(np.float32)
    img = np.asarray(255 * (np.clip(img, 0, 255) / 255) ** rng.uniform(0.85, 1.15), np.float32)
    img = np.asarray(cv2.GaussianBlur(img, (0, 0), rng.uniform(0.4, 1.3)), np.float32)
    sigma = rng.uniform(1.0, 3.5)  # the real sample's flat table: 1.3, 1.7, 3.0 (R, G, B)
    img = img + rng.normal(0, sigma, (HEIGHT_PX, WIDTH_PX, 1)).astype(np.float32)
    img = img + rng.normal(0, sigma * 0.5, img.shape).astype(np.float32) * np.array(
        [0.6, 0.8, 1.4], np.float32
    )
    out: NDArray[np.uint8] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def object_pose(rng: np.random.Generator, scale: float = 1.0) -> Affine:
    """Where Cornell's objects lie: left of and below the image centre, at any angle."""
    return Affine.similarity(
        angle_rad=rng.uniform(-math.pi, math.pi),
        scale=scale,
        shift=(float(np.clip(rng.normal(285, 35), 180, 420)), float(np.clip(rng.normal(268, 30), 170, 360))),
    )
