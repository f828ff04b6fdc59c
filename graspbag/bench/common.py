"""What every benchmark shares: the machine it ran on, the precisions it can time, median timings
taken in turns, a synthetic camera recording, and the result of a bench that cannot run here."""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray


def machine(device: Any = None) -> dict[str, Any]:
    from graspbag.model.precision import machine

    return machine(device)


def resolve_precision(device: Any, precision: str, reduced: bool = False) -> tuple[str, str | None]:
    """The precision a bench times on ``device`` (``auto``: the device's default; with ``reduced``, its
    reduced precision: fp16 on CUDA, bf16 on the CPU) and, when the device cannot compute it, why."""
    from graspbag.model.precision import default_precision, support

    if precision == "auto":
        precision = ("fp16" if device.type == "cuda" else "bf16") if reduced else default_precision(device)
    found = support(device, precision)
    return str(precision), None if found.ok else found.reason


def bench_precisions(device: Any, precision: str) -> tuple[list[str], dict[str, str]]:
    """The precisions a bench times (``all``: every one of fp32, bf16 and int8 this device computes,
    fp32 first; otherwise the one :func:`resolve_precision` gives) and the skipped ones with why."""
    from graspbag.model.precision import support

    if precision != "all":
        chosen, lacking = resolve_precision(device, precision)
        return ([], {chosen: lacking}) if lacking else ([chosen], {})
    measured: list[str] = []
    skipped_: dict[str, str] = {}
    for p in ("fp32", "bf16", "int8"):
        found = support(device, p)
        if found.ok:
            measured.append(p)
        else:
            skipped_[p] = found.reason
    return measured, skipped_


def int8_checkpoint(ckpt_path: Path, calibrate: Path, out: Path, images: int = 32) -> Path:
    """``ckpt_path`` itself when it carries an int8 network, else an export of it calibrated on up to
    ``images`` of ``calibrate`` (a bench times speed: its own recording calibrates well enough)."""
    from graspbag.model.checkpoint import export_checkpoint, load_checkpoint

    if load_checkpoint(ckpt_path).int8_openvino is not None:
        return ckpt_path
    return export_checkpoint(ckpt_path, out, calibrate=calibrate, calibration_images=images)


def skipped(bench: str, device: Any, precision: str, reason: str) -> dict[str, Any]:
    """A bench's whole result when its precision cannot run on this machine: nothing timed, and why."""
    return {
        "bench": bench,
        "device": str(device),
        "precision": precision,
        "measured": [],
        "skipped": {precision: reason},
        "machine": machine(device),
    }


def median_ms(fn: Callable[[], object], repeats: int, warmup: int) -> float:
    """Median wall time of ``fn`` in milliseconds over ``repeats`` calls after ``warmup`` calls."""
    return interleaved_median_ms({"fn": fn}, repeats, warmup)["fn"]


def interleaved_median_ms(
    fns: Mapping[str, Callable[[], object]], repeats: int, warmup: int
) -> dict[str, float]:
    """Median wall time of each function in ms, timed in turns (one call of each per round), so a
    slow spell of a shared machine falls on all of them and their ratios stay fair."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def synthetic_recording(path: str | Path, frames: int, seed: int = 0, scene: str = "textured") -> Path:
    """An MCAP of ``frames`` 640x480 JPEG camera frames (foxglove.CompressedImage) of synthetic objects:
    on the demo model's textured backgrounds, or (``scene="cornell"``) on the Cornell-like table of
    ``graspbag synth --scene cornell``, the images the real-image model is for."""
    import cv2
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from graspbag.io.annotate import compressed_image
    from graspbag.io.mcapwriter import McapOutput

    images = scene_frames(frames, seed, scene)
    with McapOutput(path, force=True) as out:
        ch = out.protobuf_channel("/camera/image/compressed", CompressedImage)
        for i, bgr in enumerate(images):
            _ok, jpg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 85])
            t = 1_700_000_000 * 10**9 + i * 33_000_000
            out.write_proto(ch, t, compressed_image(jpg.tobytes(), "jpeg", t, "camera"))
    return Path(path)


def scene_frames(frames: int, seed: int = 0, scene: str = "textured") -> Iterator[NDArray[np.uint8]]:
    """``frames`` BGR 640x480 frames of :func:`synthetic_recording`'s scenes, as arrays."""
    return _cornell_frames(frames, seed) if scene == "cornell" else _textured_frames(frames, seed)


def _textured_frames(frames: int, seed: int) -> Iterator[NDArray[np.uint8]]:
    """``frames`` BGR 640x480 views of the synthetic shapes on the demo model's textured backgrounds."""
    from graspbag.core.transforms import Affine
    from graspbag.datasets.synth import SHAPES, SynthConfig, background_texture, render_view

    classes = sorted(SHAPES)
    backgrounds = [background_texture((seed, 99, b)) for b in range(2)]
    for i in range(frames):
        rng = np.random.default_rng([seed, i])
        shape = SHAPES[classes[i % len(classes)]](rng, SynthConfig())
        pose = Affine.similarity(
            angle_rad=rng.uniform(-math.pi, math.pi),
            centre=(0.0, 0.0),
            shift=(320 + rng.uniform(-40, 40), 240 + rng.uniform(-40, 40)),
        )
        rgb = render_view(shape, pose, backgrounds[i % 2], rng.uniform(40, 220, 3), rng)
        yield np.ascontiguousarray(rgb[:, :, ::-1])


def _cornell_frames(frames: int, seed: int) -> Iterator[NDArray[np.uint8]]:
    """``frames`` BGR Cornell-like scenes (:mod:`graspbag.datasets.scenes`), rendered by ``synth``."""
    import tempfile

    import cv2

    from graspbag.datasets.synth import SynthConfig, generate

    with tempfile.TemporaryDirectory(prefix="graspbag-scenes-") as tmp:
        views = -(-frames // len(SynthConfig(scene="cornell").classes))  # one view per frame at least
        generate(
            Path(tmp) / "scenes", SynthConfig(scene="cornell", objects_per_class=1, views=views, seed=seed)
        )
        for png in sorted((Path(tmp) / "scenes").rglob("pcd*r.png"))[:frames]:
            bgr = cv2.imread(str(png), cv2.IMREAD_COLOR)
            assert bgr is not None  # written just now by generate
            yield np.asarray(bgr, dtype=np.uint8)
