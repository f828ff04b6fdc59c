"""A synthetic dataset in the exact Cornell on-disk layout, with genuinely ambiguous grasps.

Objects come from shape classes whose grasps are ambiguous in the way the paper is about: bars
graspable anywhere along their length, disks across any diameter, rings on the rim at any angle, L, T
and cross shapes with several distinct grasp modes, boxes graspable across either side, ellipses across
the minor axis (and the major one when it fits the gripper). Each class has several objects (size,
colour, texture) and each object several views (pose) on textured backgrounds with lighting noise.

Positive rectangles follow the shape: the plates rest on two opposite parallel surfaces and the opening
(surface distance plus a margin on each side) never exceeds the gripper's maximum width. Negatives are
the typical failures: turned across the grip axis, off the object, or too wide to close on.

Everything is seeded: an object's and a view's random numbers depend only on (seed, class, object,
view), so the same arguments give the same bytes.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from graspbag.core.grasp import FloatArray, Grasp
from graspbag.core.transforms import Affine
from graspbag.datasets import scenes
from graspbag.datasets.scenes import PARTS
from graspbag.errors import ConfigError, DatasetError, refuse_to_overwrite

WIDTH_PX, HEIGHT_PX = 640, 480
FIRST_IMAGE_ID = 100
TEXTURED_CLASSES = ("bar", "disk", "ring", "ell", "tee", "cross", "box", "ellipse")
#: everyday objects, and the plain shapes that look like some (a pen, a coin, a box, a soap)
CORNELL_CLASSES = (*PARTS, "bar", "disk", "box", "ellipse")
SCENES = {"textured": TEXTURED_CLASSES, "cornell": CORNELL_CLASSES}


@dataclass(frozen=True, slots=True)
class SynthConfig:
    """What to generate. Lengths in image pixels."""

    objects_per_class: int = 3
    views: int = 4
    seed: int = 0
    classes: tuple[str, ...] = ()  #: empty: the scene's own (TEXTURED_CLASSES or CORNELL_CLASSES)
    max_opening_px: float = 100.0
    plate_px: float = 18.0
    margin_px: float = 7.0
    backgrounds: int = 4
    scene: str = "textured"  #: "textured" (the demo model's data) or "cornell" (datasets/scenes.py)

    def __post_init__(self) -> None:
        if self.scene not in SCENES:
            raise ConfigError(f"unknown scene {self.scene!r}; supported: {', '.join(SCENES)}")
        if not self.classes:
            object.__setattr__(self, "classes", SCENES[self.scene])
        known = SHAPES if self.scene == "textured" else {**SHAPES, **PARTS}
        unknown = [c for c in self.classes if c not in known]
        if unknown:
            raise ConfigError(
                f"unknown classes {unknown} for the {self.scene} scene; supported: {', '.join(known)}"
            )
        if self.objects_per_class < 1 or self.views < 1:
            raise ConfigError("objects_per_class and views must be >= 1")
        if self.backgrounds < 1:
            raise ConfigError("backgrounds must be >= 1")


@dataclass(frozen=True, slots=True)
class Shape:
    """An object in its own frame (origin at its centre): what to draw and how to grasp it."""

    outer: list[FloatArray]  #: filled polygons
    holes: list[FloatArray]  #: polygons cut out again
    positives: list[Grasp]
    negatives: list[Grasp]


def _circle(r: float, n: int = 64) -> FloatArray:
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.stack([r * np.cos(a), r * np.sin(a)], 1)


def _rect(cx: float, cy: float, length: float, thickness: float) -> FloatArray:
    """Axis-aligned rectangle, ``length`` along x and ``thickness`` along y."""
    return np.array(
        [
            [cx - length / 2, cy - thickness / 2],
            [cx + length / 2, cy - thickness / 2],
            [cx + length / 2, cy + thickness / 2],
            [cx - length / 2, cy + thickness / 2],
        ]
    )


def _across(
    start: tuple[float, float], end: tuple[float, float], thickness: float, count: int, cfg: SynthConfig
) -> list[Grasp]:
    """Grasps closing across a straight arm of ``thickness`` at ``count`` positions along it."""
    (x0, y0), (x1, y1) = start, end
    axis = math.atan2(y1 - y0, x1 - x0)
    w = thickness + 2 * cfg.margin_px
    if w > cfg.max_opening_px:
        return []
    return [
        Grasp(x0 + t * (x1 - x0), y0 + t * (y1 - y0), axis + math.pi / 2, cfg.plate_px, w)
        for t in np.linspace(0, 1, count)
    ]


def _negatives(
    rng: np.random.Generator, positives: list[Grasp], extent: float, cfg: SynthConfig
) -> list[Grasp]:
    """Typical bad grasps: a positive turned 60–90°, one pushed off the object, one far too wide."""
    out = []
    for g in rng.choice(len(positives), size=min(2, len(positives)), replace=False):
        p = positives[int(g)]
        out.append(Grasp(p.x_px, p.y_px, p.theta_rad + rng.uniform(math.pi / 3, math.pi / 2), p.h_px, p.w_px))
    p = positives[int(rng.integers(len(positives)))]
    off = extent + p.w_px
    out.append(
        Grasp(
            p.x_px + off * math.cos(p.theta_rad),
            p.y_px + off * math.sin(p.theta_rad),
            p.theta_rad,
            p.h_px,
            p.w_px,
        )
    )
    out.append(
        Grasp(0.0, 0.0, rng.uniform(-math.pi / 2, math.pi / 2), cfg.plate_px, cfg.max_opening_px * 1.6)
    )
    return out


def _bar(rng: np.random.Generator, cfg: SynthConfig) -> Shape:
    length, t = rng.uniform(130, 210), rng.uniform(20, 34)
    pos = _across((-length / 2 + 14, 0), (length / 2 - 14, 0), t, 5, cfg)
    return Shape([_rect(0, 0, length, t)], [], pos, _negatives(rng, pos, length / 2, cfg))


def _disk(rng: np.random.Generator, cfg: SynthConfig) -> Shape:
    r = rng.uniform(26, (cfg.max_opening_px - 2 * cfg.margin_px) / 2 - 1)
    pos = [Grasp(0, 0, a, cfg.plate_px, 2 * r + 2 * cfg.margin_px) for a in np.arange(6) * math.pi / 6]
    return Shape([_circle(r)], [], pos, _negatives(rng, pos, r, cfg)[2:])  # turning a disk grasp is fine


def _ring(rng: np.random.Generator, cfg: SynthConfig) -> Shape:
    big, rim = rng.uniform(42, 62), rng.uniform(12, 20)
    mid = big - rim / 2
    pos = [
        Grasp(mid * math.cos(a), mid * math.sin(a), a, cfg.plate_px, rim + 2 * cfg.margin_px)
        for a in np.arange(8) * math.pi / 4
    ]
    neg = [Grasp(0, 0, a, cfg.plate_px, 2 * big + 2 * cfg.margin_px) for a in (0.3, 1.9)]
    neg.append(Grasp(mid, 0, math.pi / 2, cfg.plate_px, rim + 2 * cfg.margin_px))  # along the rim
    return Shape([_circle(big)], [_circle(big - rim)], pos, neg)


def _ell(rng: np.random.Generator, cfg: SynthConfig) -> Shape:
    arm, t = rng.uniform(90, 140), rng.uniform(20, 30)
    # Corner at the origin's upper-left; arms run +x and +y, then the whole is centred.
    cx, cy = arm / 3, arm / 3
    polys = [_rect(arm / 2 - cx, t / 2 - cy, arm, t), _rect(t / 2 - cx, arm / 2 - cy, t, arm)]
    pos = _across((t + 14 - cx, t / 2 - cy), (arm - 14 - cx, t / 2 - cy), t, 3, cfg)
    pos += _across((t / 2 - cx, t + 14 - cy), (t / 2 - cx, arm - 14 - cy), t, 3, cfg)
    return Shape(polys, [], pos, _negatives(rng, pos, arm / 2, cfg))


def _tee(rng: np.random.Generator, cfg: SynthConfig) -> Shape:
    top, stem, t = rng.uniform(110, 160), rng.uniform(80, 120), rng.uniform(20, 30)
    oy = -stem / 2
    polys = [_rect(0, oy + t / 2, top, t), _rect(0, oy + t + stem / 2, t, stem)]
    pos = _across((-top / 2 + 12, oy + t / 2), (-t, oy + t / 2), t, 2, cfg)
    pos += _across((t, oy + t / 2), (top / 2 - 12, oy + t / 2), t, 2, cfg)
    pos += _across((0, oy + t + 16), (0, oy + t + stem - 12), t, 3, cfg)
    return Shape(polys, [], pos, _negatives(rng, pos, top / 2, cfg))


def _cross(rng: np.random.Generator, cfg: SynthConfig) -> Shape:
    arm, t = rng.uniform(120, 170), rng.uniform(20, 30)
    polys = [_rect(0, 0, arm, t), _rect(0, 0, t, arm)]
    pos = []
    for sign in (-1, 1):
        pos += _across((sign * (t / 2 + 12), 0), (sign * (arm / 2 - 10), 0), t, 2, cfg)
        pos += _across((0, sign * (t / 2 + 12)), (0, sign * (arm / 2 - 10)), t, 2, cfg)
    return Shape(polys, [], pos, _negatives(rng, pos, arm / 2, cfg))


def _box(rng: np.random.Generator, cfg: SynthConfig) -> Shape:
    a = rng.uniform(55, cfg.max_opening_px - 2 * cfg.margin_px - 2)
    b = rng.uniform(30, 0.8 * a)
    pos = _across((-a / 2 + 14, 0), (a / 2 - 14, 0), b, 3, cfg)  # across the short side
    pos += _across((0, -b / 2 + 10), (0, b / 2 - 10), a, 2, cfg)  # across the long side
    return Shape([_rect(0, 0, a, b)], [], pos, _negatives(rng, pos, a / 2, cfg))


def _ellipse(rng: np.random.Generator, cfg: SynthConfig) -> Shape:
    a, b = rng.uniform(40, 70), rng.uniform(18, 30)
    ang = np.linspace(0, 2 * math.pi, 72, endpoint=False)
    poly = np.stack([a * np.cos(ang), b * np.sin(ang)], 1)
    pos = []
    for s in (-a / 3, 0.0, a / 3):
        width = 2 * b * math.sqrt(1 - (s / a) ** 2)
        pos.append(Grasp(s, 0, math.pi / 2, cfg.plate_px, width + 2 * cfg.margin_px))
    if 2 * a + 2 * cfg.margin_px <= cfg.max_opening_px:
        pos.append(Grasp(0, 0, 0.0, cfg.plate_px, 2 * a + 2 * cfg.margin_px))
    return Shape([poly], [], pos, _negatives(rng, pos, a, cfg))


SHAPES: dict[str, Callable[[np.random.Generator, SynthConfig], Shape]] = {
    "bar": _bar,
    "disk": _disk,
    "ring": _ring,
    "ell": _ell,
    "tee": _tee,
    "cross": _cross,
    "box": _box,
    "ellipse": _ellipse,
}


# --- Rendering -------------------------------------------------------------------------------------


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> NDArray[np.float32]:
    """Low-frequency noise in [-1, 1]: a coarse random grid upsampled bicubically."""
    h, w = shape
    coarse = rng.uniform(-1, 1, size=(max(2, h * cells // w), cells)).astype(np.float32)
    return np.clip(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC), -1, 1)


def background_texture(seed: Sequence[int]) -> NDArray[np.float32]:
    """A textured table-top background (640x480 RGB float), seeded."""
    rng = np.random.default_rng(list(seed))
    base = rng.uniform(150, 225, size=3)
    img = np.empty((HEIGHT_PX, WIDTH_PX, 3), np.float32)
    low = _smooth_noise(rng, (HEIGHT_PX, WIDTH_PX), 6)
    grain = _smooth_noise(rng, (HEIGHT_PX, WIDTH_PX), 80)
    for c in range(3):
        img[..., c] = base[c] + 18 * low + 6 * grain
    if rng.uniform() < 0.5:  # a wood-like or woven pattern of stripes
        ys, xs = np.mgrid[0:HEIGHT_PX, 0:WIDTH_PX]
        a = rng.uniform(0, math.pi)
        period = rng.uniform(8, 30)
        stripes = np.sin((xs * math.cos(a) + ys * math.sin(a)) * 2 * math.pi / period).astype(np.float32)
        img += 7 * stripes[..., None]
    return img


def _draw(
    shape: Shape, pose: Affine, colour: NDArray[np.float64], texture_rng: np.random.Generator
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The object's colour layer and its (anti-aliased) mask in image pixels."""
    scale = 4  # supersampling for anti-aliased edges
    mask = np.zeros((HEIGHT_PX * scale, WIDTH_PX * scale), np.uint8)

    def pts(poly: FloatArray) -> NDArray[np.int32]:
        p = pose.apply(poly)
        return np.round((p + 0.5) * scale - 0.5).astype(np.int32)

    cv2.fillPoly(mask, [pts(p) for p in shape.outer], 255)
    if shape.holes:
        cv2.fillPoly(mask, [pts(p) for p in shape.holes], 0)
    small = cv2.resize(mask, (WIDTH_PX, HEIGHT_PX), interpolation=cv2.INTER_AREA)
    alpha: NDArray[np.float32] = small.astype(np.float32) * np.float32(1 / 255)
    tex = _smooth_noise(texture_rng, (HEIGHT_PX, WIDTH_PX), int(texture_rng.integers(10, 40)))
    layer: NDArray[np.float32] = colour[None, None, :].astype(np.float32) * (1 + 0.12 * tex[..., None])
    return layer, alpha


def render_view(
    shape: Shape,
    pose: Affine,
    background: NDArray[np.float32],
    colour: NDArray[np.float64],
    rng: np.random.Generator,
) -> NDArray[np.uint8]:
    """One RGB view: shadow, shaded object, lighting gain and sensor noise."""
    layer, alpha = _draw(shape, pose, colour, rng)
    img = background.copy()
    shadow = cv2.GaussianBlur(alpha, (0, 0), 6)
    shadow = np.roll(shadow, (6, 5), axis=(0, 1))
    img *= 1 - 0.35 * shadow[..., None]
    ys, xs = np.mgrid[0:HEIGHT_PX, 0:WIDTH_PX].astype(np.float32)
    light = rng.uniform(0, 2 * math.pi)
    shade = 1 + 0.15 * ((xs - 320) * math.cos(light) + (ys - 240) * math.sin(light)) / 200
    img = img * (1 - alpha[..., None]) + layer * shade[..., None] * alpha[..., None]
    img *= rng.uniform(0.85, 1.15)
    img += rng.normal(0, 3.0, size=img.shape).astype(np.float32)
    out: NDArray[np.uint8] = np.clip(img, 0, 255).astype(np.uint8)
    return out


# --- The dataset on disk ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SynthSummary:
    root: str
    images: int
    objects: int
    positives: int
    negatives: int
    classes: tuple[str, ...]


def _rect_lines(grasps: list[Grasp]) -> str:
    lines = []
    for g in grasps:
        for x, y in g.corners():
            lines.append(f"{x:.3f} {y:.3f}")
    return "\r\n".join(lines) + ("\r\n" if lines else "")  # CRLF like the released files


def _in_frame(g: Grasp) -> bool:
    c = g.corners()
    return bool(
        (c[:, 0] >= 0).all()
        and (c[:, 0] <= WIDTH_PX - 1).all()
        and (c[:, 1] >= 0).all()
        and (c[:, 1] <= HEIGHT_PX - 1).all()
    )


def generate(out_dir: str | Path, config: SynthConfig = SynthConfig(), force: bool = False) -> SynthSummary:
    """Write a synthetic dataset in Cornell's layout to ``out_dir`` (created; replaced with ``force``).

    The dataset is written into a temporary folder beside ``out_dir`` and renamed into place, so an
    interrupted run never leaves a half-written dataset.
    """
    out = Path(out_dir)
    refuse_to_overwrite(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        summary = _write(tmp, config)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return SynthSummary(str(out), *summary)


def _cornell_view(
    cls: str,
    obj_rng: np.random.Generator,
    rng: np.random.Generator,
    table: NDArray[np.float32],
    config: SynthConfig,
) -> tuple[NDArray[np.uint8], list[Grasp], list[Grasp]]:
    """One Cornell-like view of an object (its random numbers drawn from ``obj_rng`` the same way for
    every view): image, positives and negatives in image pixels."""
    plate, margin = obj_rng.uniform(15, 38), obj_rng.uniform(2, 9)
    drawn: list[Grasp] = []  #: a plain shape's own positives, in its frame
    if cls in PARTS:
        part, size = PARTS[cls](obj_rng), obj_rng.uniform(0.85, 1.15)
    else:  # a plain shape, made Cornell-sized
        size = obj_rng.uniform(0.5, 0.85)
        own = replace(
            config,
            plate_px=plate / size,
            margin_px=margin / size,
            max_opening_px=config.max_opening_px / size,
        )
        shape = SHAPES[cls](obj_rng, own)
        part, drawn = scenes.Part(shape.outer, shape.holes, []), shape.positives
    scale = size * rng.uniform(0.95, 1.05)  # object frame → image pixels
    if part.segments:
        positives = scenes.label(part, rng, plate / scale, margin / scale, config.max_opening_px / scale)
    else:  # with the annotator's jitter too
        positives = [Grasp(g.x_px + rng.normal(0, 1.5 / scale), g.y_px + rng.normal(0, 1.5 / scale),
                           g.theta_rad + math.radians(rng.normal(0, 4)), g.h_px, g.w_px) for g in drawn]  # fmt: skip
    pose = scenes.object_pose(rng, scale)
    image = scenes.camera(scenes.render_object(table, part, pose, rng), rng)
    extent = float(np.linalg.norm(np.concatenate(part.outer), axis=1).max())
    in_frame = replace(config, plate_px=plate / scale, max_opening_px=config.max_opening_px / scale)
    negatives = _negatives(rng, positives, extent, in_frame) if positives else []
    return image, [pose.apply_grasp(g) for g in positives], [pose.apply_grasp(g) for g in negatives]


def _write_view(
    root: Path, image_id: int, image: NDArray[np.uint8], positives: list[Grasp], negatives: list[Grasp]
) -> None:
    folder = root / f"{image_id // 100:02d}"
    folder.mkdir(exist_ok=True)
    name = f"pcd{image_id:04d}"
    ok, png = cv2.imencode(".png", image[:, :, ::-1])
    if not ok:
        raise DatasetError(f"{folder / name}r.png: PNG encoding failed")
    (folder / f"{name}r.png").write_bytes(png.tobytes())
    (folder / f"{name}cpos.txt").write_bytes(_rect_lines(positives).encode("ascii"))
    (folder / f"{name}cneg.txt").write_bytes(_rect_lines(negatives).encode("ascii"))


def _write(root: Path, config: SynthConfig) -> tuple[int, int, int, int, tuple[str, ...]]:
    cornell = config.scene == "cornell"
    backgrounds = [
        scenes.table_scene(np.random.default_rng([config.seed, 1000, b]))
        if cornell
        else background_texture((config.seed, 1000, b))
        for b in range(config.backgrounds)
    ]
    z_lines, bg_lines = [], []
    image_id = FIRST_IMAGE_ID
    n_pos = n_neg = 0
    for ci, cls in enumerate(config.classes):
        for oi in range(config.objects_per_class):
            object_id = ci * config.objects_per_class + oi
            if cornell:  # each view draws the object afresh from the same numbers
                for vi in range(config.views):
                    b = int(np.random.default_rng([config.seed, ci, oi, vi, 1]).integers(config.backgrounds))
                    image, positives, negatives = _cornell_view(
                        cls, np.random.default_rng([config.seed, ci, oi]), np.random.default_rng([config.seed, ci, oi, vi]),
                        backgrounds[b], config,
                    )  # fmt: skip
                    positives = [g for g in positives if _in_frame(g)]
                    negatives = [g for g in negatives if _in_frame(g)]
                    _write_view(root, image_id, image, positives, negatives)
                    background = f"pcdb_{b:04d}"
                    z_lines += [f"{image_id:04d} {object_id} synth_{cls} {background}"] * max(
                        1, len(positives)
                    )
                    bg_lines.append(f"pcd{image_id:04d}r.png {background}r.png")
                    n_pos, n_neg, image_id = n_pos + len(positives), n_neg + len(negatives), image_id + 1
                continue
            obj_rng = np.random.default_rng([config.seed, ci, oi])
            shape = SHAPES[cls](obj_rng, config)
            hsv = np.array(
                [[[obj_rng.integers(0, 180), obj_rng.integers(90, 230), obj_rng.integers(60, 200)]]],
                dtype=np.uint8,
            )
            colour = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64)
            for vi in range(config.views):
                rng = np.random.default_rng([config.seed, ci, oi, vi])
                pose = Affine.similarity(
                    angle_rad=rng.uniform(-math.pi, math.pi),
                    scale=rng.uniform(0.9, 1.1),
                    centre=(0.0, 0.0),
                    shift=(320 + rng.uniform(-45, 45), 240 + rng.uniform(-40, 40)),
                )
                b = int(rng.integers(config.backgrounds))
                image = render_view(shape, pose, backgrounds[b], colour, rng)
                positives = [g for g in (pose.apply_grasp(g) for g in shape.positives) if _in_frame(g)]
                negatives = [g for g in (pose.apply_grasp(g) for g in shape.negatives) if _in_frame(g)]
                _write_view(root, image_id, image, positives, negatives)
                name = f"pcd{image_id:04d}"
                background = f"pcdb_{b:04d}"
                z_lines += [f"{image_id:04d} {object_id} synth_{cls} {background}"] * max(1, len(positives))
                bg_lines.append(f"{name}r.png {background}r.png")
                n_pos += len(positives)
                n_neg += len(negatives)
                image_id += 1
    (root / "z.txt").write_text("\n".join(z_lines) + "\n", encoding="ascii")
    (root / "backgroundMapping.txt").write_text("\n".join(bg_lines) + "\n", encoding="ascii")
    meta = {"generator": "graspbag synth", **asdict(config)}
    (root / "synth.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    images = image_id - FIRST_IMAGE_ID
    return images, len(config.classes) * config.objects_per_class, n_pos, n_neg, config.classes
