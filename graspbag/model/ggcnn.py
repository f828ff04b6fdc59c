"""A GG-CNN-style single-grasp network, written here: the anchor the paper compares against, trained on
graspbag's data and exported as a third-party model would be (an ONNX of the GG-CNN output convention,
run through :mod:`graspbag.model.graspmaps` like any other).

The network (after Morrison et al. 2018's description, not their code): three strided convolutions
down (9x9, 5x5, 3x3, stride 2 each), three transposed convolutions up, and four 3x3 heads at the input's
resolution: quality, ``cos 2θ``, ``sin 2θ``, opening / ``width_scale_px``, linear outputs. The targets
are theirs: each positive rectangle's middle third along the opening (its full plate length across)
filled with quality 1 and that rectangle's angle and opening; the loss the sum of the four mean squared
errors. Angles in their convention (counter-clockwise, y up: ``θ = -theta_rad``,
:mod:`graspbag.core.qualitymaps`).
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from graspbag.core.grasp import Grasp
from graspbag.datasets.cornell import GraspSample, ImageStore
from graspbag.datasets.preprocess import (
    AugmentConfig,
    PreprocessConfig,
    fill_depth_holes,
    random_augmentation,
    warp_depth,
    warp_image,
)
from graspbag.errors import ConfigError
from graspbag.model.graspmaps import PREFIX, Channels

OUTPUT_NAMES = ("pos_output", "cos_output", "sin_output", "width_output")  #: as GG-CNN names them


class QualityNet(nn.Module):
    """``(B, C, S, S)`` → quality, cos, sin, width, each ``(B, 1, S, S)`` (S a multiple of 8)."""

    def __init__(self, channels: int = 3, width: int = 16) -> None:
        super().__init__()
        c = width
        self.down = nn.Sequential(
            nn.Conv2d(channels, c, 9, stride=2, padding=4), nn.ReLU(inplace=True),
            nn.Conv2d(c, 2 * c, 5, stride=2, padding=2), nn.ReLU(inplace=True),
            nn.Conv2d(2 * c, 2 * c, 3, stride=2, padding=1), nn.ReLU(inplace=True),
        )  # fmt: skip
        self.up = nn.Sequential(
            nn.ConvTranspose2d(2 * c, 2 * c, 4, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(2 * c, c, 4, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(c, c, 4, stride=2, padding=1), nn.ReLU(inplace=True),
        )  # fmt: skip
        self.heads = nn.ModuleList(nn.Conv2d(c, 1, 3, padding=1) for _ in OUTPUT_NAMES)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        h = self.up(self.down(x))
        return tuple(head(h) for head in self.heads)


@dataclass(frozen=True, slots=True)
class QualityTrainConfig:
    """How :func:`train_quality_net` trains (pixels of the network's input, which is its output)."""

    input_px: int = 128
    crop_px: int = 300  #: at 480 rows: the FCRN's standard crop, so both see the same pixels
    channels: Channels = Channels.RGB
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-3
    width: int = 16  #: the first layer's channels
    width_scale_px: float | None = None  #: None: 150 at GG-CNN's 300 px, scaled to input_px
    seed: int = 0
    augment: bool = True
    rotation_deg: float = 60.0  #: the augmentation's largest rotation (180: every turn)
    flip: bool = False  #: mirror half of the augmented copies (every test-time view is then seen)

    def __post_init__(self) -> None:
        if self.input_px % 8 or self.input_px < 32:
            raise ConfigError(f"--input-px must be a multiple of 8 and at least 32, got {self.input_px}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError("--epochs and --batch-size must be >= 1")

    @property
    def scale_px(self) -> float:
        return self.width_scale_px or 150.0 * self.input_px / 300.0

    @property
    def preprocess(self) -> PreprocessConfig:
        return PreprocessConfig(crop_px=self.crop_px, input_px=self.input_px, map_px=self.input_px)


def targets(grasps: Sequence[Grasp], side: int, scale_px: float) -> NDArray[np.float32]:
    """``(4, side, side)`` the training targets of one image's positives (in output pixels)."""
    out = np.zeros((4, side, side), np.float32)
    for g in grasps:
        third = Grasp(g.x_px, g.y_px, g.theta_rad, g.h_px, g.w_px / 3)
        mask = np.zeros((side, side), np.uint8)
        cv2.fillPoly(mask, [np.round(third.corners()).astype(np.int32)], 1)
        inside = mask.astype(bool)
        out[0][inside] = 1.0
        out[1][inside] = math.cos(2 * g.theta_rad)  # cos 2θ with θ = -theta_rad
        out[2][inside] = -math.sin(2 * g.theta_rad)
        out[3][inside] = min(g.w_px / scale_px, 1.0)
    return out


def sample_input(
    sample: GraspSample,
    config: QualityTrainConfig,
    augment: Any | None,
    rgb: NDArray[np.uint8] | None = None,
    depth: NDArray[np.float32] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """One training pair: the network input as :class:`QualityMapNetwork` takes it (RGB 0..255, or depth
    in metres then RGB) and the targets, through the (optionally augmented) crop; ``rgb`` and ``depth``
    (holes filled): the sample's, decoded already (else read here)."""
    rgb = sample.read_image() if rgb is None else rgb
    h, w = rgb.shape[:2]
    pre = config.preprocess
    to_input = pre.to_input(w, h, augment)
    parts: list[NDArray[np.float32]] = []
    if config.channels.needs_depth:
        filled = fill_depth_holes(sample.read_depth()) if depth is None else depth
        parts.append(warp_depth(filled, to_input, config.input_px)[None])
    parts.append(warp_image(rgb, to_input, config.input_px).transpose(2, 0, 1).astype(np.float32))
    to_map = pre.to_map(w, h, augment)
    grasps = [to_map.apply_grasp(Grasp.from_corners(c)) for c in sample.positives]
    return np.concatenate(parts), targets(grasps, config.input_px, config.scale_px)


def _normalised(x: NDArray[np.float32], channels: Channels) -> NDArray[np.float32]:
    """Training batches normalised exactly as the exported network's runtime normalises its input."""
    from graspbag.model.graspmaps import Normalise, network_input

    return network_input(x, channels, Normalise.GGCNN)


def load_onnx_weights(path: Path, config: QualityTrainConfig) -> QualityNet:
    """A :class:`QualityNet` with the weights of an ONNX that :func:`export_onnx` wrote (its initialisers
    by parameter name), for fine-tuning (``train-ggcnn --init``); refused when the shapes differ."""
    from onnx import numpy_helper

    from graspbag.errors import CheckpointError
    from graspbag.model.graspmaps import load_onnx

    net = QualityNet(config.channels.planes, config.width)
    found = {i.name: numpy_helper.to_array(i) for i in load_onnx(path).graph.initializer}
    state = net.state_dict()
    wrong = [k for k, v in state.items() if k not in found or tuple(found[k].shape) != tuple(v.shape)]
    if wrong:
        raise CheckpointError(
            f"{path}: not a train-ggcnn network of this shape ({config.channels.value}, --width {config.width}); "
            f"missing or of another shape: {', '.join(wrong[:4])}"
        )
    net.load_state_dict({k: torch.from_numpy(np.array(found[k])) for k in state})
    return net


def train_quality_net(
    samples: Sequence[GraspSample],
    config: QualityTrainConfig = QualityTrainConfig(),
    progress: Callable[[int, float], None] | None = None,
    init: QualityNet | None = None,
) -> QualityNet:
    """Train a :class:`QualityNet` (``init``'s weights, else a random initialisation) on ``samples``
    (augmented as graspbag's FCRN is: rotation, scale, shift, flips); ``progress(epoch, mean loss)``
    after each epoch."""
    if not samples:
        raise ConfigError("no training images")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = init if init is not None else QualityNet(config.channels.planes, config.width)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    aug = AugmentConfig(max_rotation_deg=config.rotation_deg, flip=config.flip)
    images = ImageStore(samples)  # decoded once, not on every step
    depths: dict[int, NDArray[np.float32]] = {}  # holes filled once per image (depth models)
    for epoch in range(config.epochs):
        order = rng.permutation(len(samples))
        losses = []
        for i in range(0, len(order), config.batch_size):
            xs, ys = [], []
            for j in order[i : i + config.batch_size]:
                sample = samples[j]
                rgb = images[sample.image_id]
                if config.channels.needs_depth and sample.image_id not in depths:
                    depths[sample.image_id] = fill_depth_holes(sample.read_depth())
                h, w = rgb.shape[:2]
                a = random_augmentation(rng, aug, w, h) if config.augment else None
                x, y = sample_input(sample, config, a, rgb, depths.get(sample.image_id))
                xs.append(x)
                ys.append(y)
            x_t = torch.from_numpy(_normalised(np.stack(xs), config.channels))
            y_t = torch.from_numpy(np.stack(ys))
            out = net(x_t)
            loss = sum(nn.functional.mse_loss(o[:, 0], y_t[:, k]) for k, o in enumerate(out))
            opt.zero_grad()
            loss.backward()  # type: ignore[union-attr]
            opt.step()
            losses.append(float(loss.detach()))  # type: ignore[union-attr]
        if progress:
            progress(epoch, float(np.mean(losses)))
    return net.eval()


def export_onnx(
    net: QualityNet, path: Path, config: QualityTrainConfig, provenance: dict[str, Any] | None = None
) -> None:
    """The network as a third-party model: an ONNX of the GG-CNN output names, fp32 input ``x``
    (dynamic batch), with the contract's metadata (crop, width scale) and ``provenance`` (split, fold,
    held-out half: what evaluate matches folds by) under ``graspbag.``."""
    import onnx

    from graspbag.io.files import write_atomic

    example = torch.zeros((2, config.channels.planes, config.input_px, config.input_px))
    with tempfile.TemporaryDirectory(prefix="graspbag-ggcnn-") as tmp:
        raw = Path(tmp) / "model.onnx"
        torch.onnx.export(
            net.eval(),
            (example,),
            str(raw),
            input_names=["x"],
            output_names=list(OUTPUT_NAMES),
            dynamic_axes={"x": {0: "batch"}, **{n: {0: "batch"} for n in OUTPUT_NAMES}},
            opset_version=17,
            dynamo=False,
        )
        model = onnx.load(str(raw))
    meta = {
        "crop_px": str(config.crop_px),
        "width_scale_px": f"{config.scale_px:g}",
        "min_distance_px": str(max(1, round(20 * config.input_px / 300))),
        "trained_by": "graspbag train-ggcnn",
        "train_config": str({k: str(v) for k, v in asdict(config).items()}),
        **{k: str(v) for k, v in (provenance or {}).items()},
    }
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = PREFIX + key, value
    write_atomic(path, model.SerializeToString(), "model")


def train_and_export(
    samples: Sequence[GraspSample],
    out: Path,
    config: QualityTrainConfig,
    provenance: dict[str, Any] | None = None,
    progress: Callable[[int, float], None] | None = None,
    init: Path | None = None,
) -> float:
    """Train (from the ONNX ``init``'s weights, else from scratch) and write ``out``; the seconds
    training took."""
    t0 = time.perf_counter()
    start = load_onnx_weights(init, config) if init is not None else None
    net = train_quality_net(samples, config, progress, start)
    export_onnx(net, out, config, provenance)
    return time.perf_counter() - t0
