"""From images to ranked hypotheses: preprocessing, the forward pass and ranking, batched.

The same code serves training's validation, ``graspbag evaluate`` and ``graspbag run``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from graspbag.core.ranking import RankingConfig, RankingResult, rank_maps
from graspbag.core.transforms import Affine
from graspbag.datasets.preprocess import PreprocessConfig, fill_depth_holes, warp_depth, warp_image
from graspbag.errors import ConfigError
from graspbag.model.config import Precision
from graspbag.model.precision import autocast


class Engine(StrEnum):
    """How the forward pass runs.

    - ``fused``: :func:`graspbag.model.fastpath.optimise_for_inference` — batch norm folded, weights cast once
      and (CPU) pre-laid-out for oneDNN with fused ReLU/residual post-ops; no warm-up cost;
    - ``eager``: the training modules as they are, under autocast (the reference);
    - ``compiled``: ``torch.compile`` with weight freezing of the eager modules (compiles first);
    - ``openvino``: the network in OpenVINO (:mod:`graspbag.model.openvino_engine`; every int8 network
      runs there);
    - ``onnxruntime``: the exported ONNX graph in onnxruntime, fp32 (:mod:`graspbag.model.onnxruntime_engine`);
    - ``auto``: the fastest of fused, OpenVINO and onnxruntime at the precisions this CPU and checkpoint
      have, measured once per machine and checkpoint (:mod:`graspbag.model.autoengine`); a run resolves
      it to one of the others before anything runs.
    """

    FUSED = "fused"
    EAGER = "eager"
    COMPILED = "compiled"
    OPENVINO = "openvino"
    ONNXRUNTIME = "onnxruntime"
    AUTO = "auto"


def resolve_device(device: str) -> torch.device:
    """``auto`` picks CUDA when present, else the CPU; an explicit ``cuda`` without one is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(
            "--device cuda was asked for but torch sees no CUDA device; use --device cpu or auto"
        )
    try:
        return torch.device(device)
    except RuntimeError as err:
        raise ConfigError(f"unknown device {device!r}; use auto, cpu or cuda[:N]") from err


#: network inputs a forward pass takes by default on the CPU, frames times their test-time views
CPU_INPUTS_PER_PASS = 16


def default_batch_size(device: torch.device, views: int = 1) -> int:
    """Frames per forward pass: on the CPU 8, and fewer at many test-time ``views`` a frame, so that a
    pass takes at most :data:`CPU_INPUTS_PER_PASS` inputs (cornell-sample-x4 at x4, 4 frames a pass:
    the same frames/s through OpenVINO as 8, more through the fused engine, whose time per input grows
    with the pass, and 1.3 GB against 1.7; at x8, 2 frames: 1.3 GB against 3.0, and the sample's 50
    frames in 9.3 s against 14.9; `graspbag bench pipeline --batch-size` shows the trade-off); 32 on
    CUDA (a choice for keeping a GPU busy at 256 px; not measured on a GPU yet)."""
    if device.type == "cuda":
        return 32
    return max(1, min(8, CPU_INPUTS_PER_PASS // max(views, 1)))


@dataclass(frozen=True, slots=True)
class Prepared:
    """One image ready for the network, and how to get back to its pixels."""

    pixels: NDArray[np.uint8]  #: (3, input_px, input_px) RGB
    to_map: Affine  #: original image → belief map


def prepare(image: NDArray[np.uint8], pre: PreprocessConfig, augment: Affine | None = None) -> Prepared:
    """Crop and resize an RGB ``(H, W, 3)`` image through the (optionally augmented) standard crop."""
    h, w = image.shape[:2]
    warped = warp_image(image, pre.to_input(w, h, augment), pre.input_px)
    return Prepared(np.ascontiguousarray(warped.transpose(2, 0, 1)), pre.to_map(w, h, augment))


#: Test-time transforms about the image centre, the dihedral group's elements in the order ``--tta N``
#: takes the first N: the identity, the left-right mirror, the half turn, the up-down flip, the
#: quarter turns and the two diagonal mirrors. Each maps the centred square crop onto itself.
TTA_TRANSFORMS = ("identity", "mirror", "half-turn", "flip", "quarter-turn", "three-quarter-turn",
                  "transpose", "anti-transpose")  # fmt: skip


def tta_transform(
    name: str, width_px: int, height_px: int, roi: tuple[int, int, int] | None = None
) -> Affine:
    """One of :data:`TTA_TRANSFORMS` as an image → image transform about the crop's centre: the image's
    centre for the standard crop, the square's centre for ``roi`` (x0, y0, side)."""
    if roi is None:
        cx, cy = (width_px - 1) / 2, (height_px - 1) / 2
    else:
        x0, y0, side = roi
        cx, cy = x0 + (side - 1) / 2, y0 + (side - 1) / 2
    if name not in _LINEAR:
        raise ConfigError(f"unknown test-time transform {name!r}; supported: {', '.join(TTA_TRANSFORMS)}")
    a, b, c, d = _LINEAR[name]
    return Affine(a, b, cx - a * cx - b * cy, c, d, cy - c * cx - d * cy)


_LINEAR = {
    "identity": (1, 0, 0, 1), "mirror": (-1, 0, 0, 1), "half-turn": (-1, 0, 0, -1),
    "flip": (1, 0, 0, -1), "quarter-turn": (0, 1, -1, 0), "three-quarter-turn": (0, -1, 1, 0),
    "transpose": (0, 1, 1, 0), "anti-transpose": (0, -1, -1, 0),
}  # fmt: skip


def untrained_views(max_rotation_deg: float, flip: bool) -> list[str]:
    """The test-time transforms no training copy looked like: a mirrored view where no copy was
    mirrored, a view turned further than the largest training rotation (a model trained with
    ``--rotation 60`` and no ``--flip`` never saw a half turn; on unseen objects such views were right
    on 28-42 % against the plain crop's 68 %, docs/real-model.md)."""
    out = []
    for name in TTA_TRANSFORMS:
        a, b, c, d = _LINEAR[name]
        mirrored = a * d - b * c < 0
        if mirrored:  # the view is a left-right mirror, then a turn: take the mirror off
            a, c = -a, -c
        turn = abs(math.degrees(math.atan2(c, a)))
        if (mirrored and not flip) or turn > max_rotation_deg + 1e-6:
            out.append(name)
    return out


def check_tta(transforms: int) -> int:
    """``--tta N``: how many of :data:`TTA_TRANSFORMS` (1 is the plain pass)."""
    if not 1 <= transforms <= len(TTA_TRANSFORMS):
        raise ConfigError(f"--tta must be 1..{len(TTA_TRANSFORMS)}, got {transforms}")
    return transforms


@dataclass(frozen=True, slots=True)
class View:
    """One test-time transform of an image: its name, and the image → network input and image → map
    transforms of the crop it gives (the identity's are the plain crop's)."""

    name: str
    to_input: Affine
    to_map: Affine


def tta_views(
    pre: PreprocessConfig,
    width_px: int,
    height_px: int,
    transforms: int,
    roi: tuple[int, int, int] | None = None,
) -> list[View]:
    """The first ``transforms`` of :data:`TTA_TRANSFORMS` for an image, the plain crop first: the one
    definition of the ensemble that ``evaluate`` and ``run`` share (made once per image size: a
    recording's frames share theirs)."""
    return list(_views(pre, width_px, height_px, check_tta(transforms), roi))


@functools.lru_cache(maxsize=64)
def _views(
    pre: PreprocessConfig, width_px: int, height_px: int, transforms: int, roi: tuple[int, int, int] | None
) -> tuple[View, ...]:
    views = []
    for name in TTA_TRANSFORMS[:transforms]:
        augment = None if name == "identity" else tta_transform(name, width_px, height_px, roi)
        views.append(
            View(
                name,
                pre.to_input(width_px, height_px, augment, roi=roi),
                pre.to_map(width_px, height_px, augment, roi=roi),
            )
        )
    return tuple(views)


def view_pixels(
    image: NDArray[np.uint8], views: list[View], input_px: int, to_image: Affine | None = None
) -> NDArray[np.uint8]:
    """``(N, 3, S, S)`` network inputs of an RGB ``(H, W, 3)`` image, one per view (``to_image``: the
    array's pixels → the image's, for an image decoded at a reduced scale): the plain crop
    resampled once, and a view that is one of the square's symmetries of it (every test-time transform)
    its pixels moved: the same samples at the same points. OpenCV's resampling of the view's own
    transform gives the mirrors and the half turn bit for bit, and the quarter turns within one grey
    level on under 1 % of pixels (its fixed-point coordinates round x and y apart; tested); any other
    view is resampled from the image."""

    def warp(view: View) -> NDArray[np.uint8]:
        to_input = view.to_input if to_image is None else to_image.then(view.to_input)
        return warp_image(image, to_input, input_px).transpose(2, 0, 1)

    plain = warp(views[0])
    out = np.empty((len(views), *plain.shape), dtype=np.uint8)
    out[0] = plain
    for i, view in enumerate(views[1:], start=1):
        symmetry = _symmetry_between(view.to_input, views[0].to_input, input_px)
        if symmetry is None:
            out[i] = warp(view)
            continue
        swap, rows, cols = symmetry
        src = plain.transpose(0, 2, 1) if swap else plain
        out[i] = src[:, :: -1 if rows else 1, :: -1 if cols else 1]
    return out


def with_depth(
    depth_m: NDArray[np.float32],
    size: tuple[int, ...],
    rgb: NDArray[np.uint8],
    to_input: list[Affine],
    side: int,
) -> NDArray[np.float32]:
    """``(N, 4, S, S)`` float32 network inputs of a model that sees depth: each view's depth crop in
    metres (holes filled first) before its RGB channels (``rgb``: the views' ``(N, 3, S, S)``); ``size``
    is the colour image's ``(H, W)``, which the depth image must have (registered to the colour camera)."""
    from graspbag.io.images import FrameError

    if depth_m.shape != size:
        raise FrameError(
            f"its depth image is {depth_m.shape[1]}x{depth_m.shape[0]}, the colour image {size[1]}x{size[0]}; "
            "supported: depth registered to the colour camera (the same size, e.g. aligned_depth_to_color)"
        )
    filled = fill_depth_holes(depth_m)
    crops = np.stack([warp_depth(filled, t, side) for t in to_input])
    return np.concatenate([crops[:, None], rgb.astype(np.float32)], axis=1)


def map_back(
    maps: NDArray[np.float32],
    reference: Affine,
    transformed: Affine,
    side: int,
    out: NDArray[np.float32] | None = None,
) -> NDArray[np.float32]:
    """``(M, S, S)`` maps predicted from a transformed input, resampled into the reference input's map
    frame (``reference``/``transformed``: original image → each map), into ``out`` when given (C-ordered
    float32 of that shape). The test-time transforms are the square's symmetries, which move map pixels
    onto map pixels: those are copied, not interpolated (what bilinear resampling gives at whole pixels,
    exactly; tested equal), by OpenCV's transpose and flip (a third of numpy's strided copy's time for a
    transpose); any other transform is resampled."""
    if out is None:
        out = np.empty(maps.shape, dtype=np.float32)
    symmetry = _symmetry_between(reference, transformed, side)
    if symmetry is not None:
        swap, rows, cols = symmetry
        code = (-1 if cols else 0) if rows else (1 if cols else None)  # OpenCV's flip codes
        for src, dst in zip(maps, out, strict=True):
            if swap:
                cv2.transpose(src, dst=dst)
                if code is not None:
                    cv2.flip(dst, code, dst=dst)
            elif code is not None:
                cv2.flip(src, code, dst=dst)
            else:
                dst[...] = src
        return out
    into = reference.inverse().then(transformed)  # reference map → transformed map
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for src, dst in zip(maps, out, strict=True):
        dst[...] = cv2.warpAffine(src, into.matrix, (side, side), flags=flags, borderValue=0.0)
    return out


@functools.lru_cache(maxsize=256)
def _symmetry_between(first: Affine, second: Affine, side: int) -> tuple[bool, bool, bool] | None:
    """:func:`_square_symmetry` of ``first`` undone then ``second`` (once per pair: a recording's
    frames share their views)."""
    return _square_symmetry(first.inverse().then(second), side)


def _square_symmetry(into: Affine, side: int) -> tuple[bool, bool, bool] | None:
    """For a transform that maps every pixel of the ``side`` square onto a pixel of it (one of the
    square's eight symmetries, to 1e-9): whether the output is the input transposed, then its rows and
    its columns reversed; else None. (Output ``(y, x)`` reads input ``(c x + d y + ty, a x + b y + tx)``.)"""
    m = into.matrix
    values = (float(m[0][0]), float(m[0][1]), float(m[0][2]), float(m[1][0]), float(m[1][1]), float(m[1][2]))
    a, b, tx, c, d, ty = (round(v) for v in values)
    if any(abs(v - w) > 1e-9 for v, w in zip(values, (a, b, tx, c, d, ty), strict=True)):
        return None
    swap = a == 0 and d == 0
    if not swap and (b != 0 or c != 0):
        return None
    row_sign, row_offset = (b, tx) if swap else (d, ty)  # the output row's source (after the transpose)
    col_sign, col_offset = (c, ty) if swap else (a, tx)
    for sign, offset in ((row_sign, row_offset), (col_sign, col_offset)):
        if (sign, offset) not in ((1, 0), (-1, side - 1)):
            return None
    return swap, row_sign < 0, col_sign < 0


def pool_views(
    maps: NDArray[np.float32], views: list[View], side: int, out: NDArray[np.float32] | None = None
) -> NDArray[np.float32]:
    """``(N, M, S, S)`` maps of one image's views → ``(N x M, S, S)`` in the plain crop's map frame,
    transform-major (hypothesis ``k`` is head ``k % M`` of view ``k // M``), into ``out`` when given;
    the plain view's maps are taken as they are (without ``out``, one view's maps are returned, not
    copied)."""
    if len(views) == 1 and out is None:
        only: NDArray[np.float32] = maps[0]
        return only
    n, m = maps.shape[:2]
    if out is None:
        out = np.empty((n * m, *maps.shape[2:]), dtype=np.float32)
    out[:m] = maps[0]
    plain = views[0].to_map
    for i in range(1, n):
        map_back(maps[i], plain, views[i].to_map, side, out=out[i * m : (i + 1) * m])
    return out


class Predictor:
    """A model on a device with a precision and a ranking config."""

    def __init__(
        self,
        model: Any,
        device: torch.device,
        precision: Precision | str = Precision.FP32,
        ranking: RankingConfig = RankingConfig(),
        channels_last: bool = True,
        engine: Engine | str = Engine.FUSED,
    ) -> None:
        """``model``: the network's torch modules, or a network in another runtime
        (:class:`graspbag.model.peer.PeerNetwork`: what ``Checkpoint.build_for`` gives for the
        ``openvino`` and ``onnxruntime`` engines and for int8), which then is the engine."""
        from graspbag.model.peer import PeerNetwork

        self.device = device
        self.precision = Precision(precision)
        self.ranking = ranking
        self._forward: Any
        #: the model's own decoding of its outputs (a quality-map model's peaks), instead of the GMM ranking
        self._decode = getattr(model, "decode", None)
        #: the model's own pooling of an image's views (a quality-map model averages its four maps)
        self._pool = getattr(model, "pool", None)
        if isinstance(model, PeerNetwork):
            self.engine, self.channels_last = Engine(model.engine), False
            model.check(device)
            self.model, self._forward = model, model
            return
        if self.precision is Precision.INT8 or Engine(engine) in (Engine.OPENVINO, Engine.ONNXRUNTIME):
            raise ConfigError(
                f"{self.precision.value} with the {Engine(engine).value} engine runs a network of another "
                "runtime: Checkpoint.build_for(precision, engine) makes it"
            )
        autocast(device, self.precision)  # validates the combination early
        self.engine = Engine(engine)
        # The fused engine's kernels work on channels-last activations.
        self.channels_last = channels_last or self.engine is Engine.FUSED
        self.model = model.to(device).eval()
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True  # fixed input sizes: pick the fastest kernels once
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        if self.engine is Engine.FUSED:
            from graspbag.model.fastpath import optimise_for_inference

            self._forward = optimise_for_inference(self.model, self.precision.dtype)
        elif self.engine is Engine.COMPILED:
            self._forward = compile_for_inference(self.model)
        else:
            self._forward = self.model

    @torch.no_grad()
    def maps(self, pixels: torch.Tensor) -> torch.Tensor:
        """``(B, 3, S, S)`` uint8 (any device) → ``(B, M, S/2, S/2)`` float32 maps on the device."""
        if self.engine in (Engine.OPENVINO, Engine.ONNXRUNTIME):
            peer_maps: torch.Tensor = self._forward(pixels)
            return peer_maps
        if self.device.type == "cuda" and pixels.device.type == "cpu":
            pixels = pixels.pin_memory()  # an asynchronous copy to the GPU
        x = pixels.to(self.device, non_blocking=True)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with autocast(self.device, self.precision):
            out = self._forward(x).maps
        maps: torch.Tensor = out.float()
        return maps

    @property
    def sees_depth(self) -> bool:
        """The network takes depth (metres) before the RGB channels (a quality-map model's contract)."""
        contract = getattr(self.model, "contract", None)
        return bool(contract is not None and contract.channels.needs_depth)

    @property
    def one_heatmap(self) -> bool:
        """The model's first output map is its heatmap whatever the hypotheses (a quality map), rather
        than one map per hypothesis (belief maps)."""
        return self._decode is not None

    @property
    def in_flight(self) -> int:
        """Batches the network runs at once, from as many threads (an OpenVINO network's streams)."""
        return int(getattr(self.model, "in_flight", 1))

    @property
    def averages_views(self) -> bool:
        """The model pools an image's views into one set of maps (:meth:`pool`), rather than ranking
        every view's hypotheses side by side."""
        return self._pool is not None

    def pool(self, maps: NDArray[np.float32], views: list[View], side: int) -> NDArray[np.float32]:
        """``(N, M, S, S)`` maps of one image's views → the maps its ranking takes, in the plain crop's
        map frame: every view's hypotheses side by side (:func:`pool_views`), or the model's own pooling
        (a quality-map model's views averaged into its four maps)."""
        if self._pool is not None:
            pooled: NDArray[np.float32] = self._pool(maps, views, side)
            return pooled
        return pool_views(maps, views, side)

    def pool_batch(
        self, maps: NDArray[np.float32], views: list[list[View]], side: int
    ) -> NDArray[np.float32]:
        """``(B, N, M, S, S)`` maps of B images' views → ``(B, ...)``: each image's :meth:`pool`, side
        by side views written once into the batch's array (a single view: the maps as they came)."""
        b, n, m = maps.shape[:3]
        if n == 1:
            return maps[:, 0]
        if self._pool is not None:
            return np.stack([self.pool(each, v, side) for each, v in zip(maps, views, strict=True)])
        out = np.empty((b, n * m, *maps.shape[3:]), dtype=np.float32)
        for i in range(b):
            pool_views(maps[i], views[i], side, out=out[i])
        return out

    def rank(self, maps: torch.Tensor | NDArray[np.float32]) -> RankingResult:
        if self._decode is not None:
            decoded: RankingResult = self._decode(maps)
            return decoded
        return rank_maps(maps, self.ranking)

    def predict(self, batch: list[Prepared]) -> tuple[torch.Tensor, RankingResult]:
        pixels = torch.from_numpy(np.stack([p.pixels for p in batch]))
        maps = self.maps(pixels)
        return maps, self.rank(maps)

    def predict_augmented(
        self,
        images: list[NDArray[np.uint8]],
        pre: PreprocessConfig,
        transforms: int,
        pool: bool = False,
        depths: list[NDArray[np.float32]] | None = None,
    ) -> tuple[list[Prepared], torch.Tensor, RankingResult]:
        """Test-time augmentation: the first ``transforms`` of :data:`TTA_TRANSFORMS` of each image
        through the network in one batch, each transform's maps mapped back into the plain crop's map
        frame; then averaged head by head (still M hypotheses) or, with ``pool``, kept side by side
        (M x transforms hypotheses, transform-major: :func:`pool_views`), and ranked, for the plain
        crop (what is returned to map back). Averaging assumes head k of a turned image is head k
        turned, which a winner-takes-most head need not be; pooling assumes nothing and lets the
        ranking choose. A model with its own pooling (:meth:`pool`) pools its way either way;
        ``depths``: each image's depth (metres) for a model that sees depth."""
        views = [tta_views(pre, im.shape[1], im.shape[0], transforms) for im in images]
        inputs: list[NDArray[Any]] = [
            view_pixels(im, v, pre.input_px) for im, v in zip(images, views, strict=True)
        ]
        if self.sees_depth:
            if depths is None:
                raise ValueError("the model sees depth: predict_augmented needs each image's depth")
            inputs = [
                with_depth(d, im.shape[:2], x, [v.to_input for v in vs], pre.input_px)
                for d, im, x, vs in zip(depths, images, inputs, views, strict=True)
            ]
        pixels = np.concatenate(inputs)
        maps = self.maps(torch.from_numpy(pixels)).cpu().numpy()
        maps = maps.reshape(len(images), transforms, *maps.shape[1:])
        side = maps.shape[-1]
        each = self.pool_batch(maps, views, side)
        if not pool and self._pool is None:
            each = each.reshape(maps.shape).sum(axis=1, dtype=np.float32) / np.float32(transforms)
        plain = [Prepared(pixels[i * transforms], v[0].to_map) for i, v in enumerate(views)]
        return plain, torch.from_numpy(np.ascontiguousarray(each)), self.rank(each)


def compile_for_inference(module: torch.nn.Module) -> Any:
    """``torch.compile`` with weight freezing: oneDNN lays the convolution weights out once instead of
    on every call. The first batch pays the compilation (about a minute for the ResNet-50 FCRN on two
    cores; cached on disk for later runs)."""
    import torch._inductor.config as inductor

    inductor.freezing = True
    return torch.compile(module)
