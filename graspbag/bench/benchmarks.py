"""Benchmarks: timings measured in one run and reported as plain numbers (never asserted in tests)."""

from __future__ import annotations

import json
import math
import os
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


def _machine(device: Any = None) -> dict[str, Any]:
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

    if load_checkpoint(ckpt_path).int8_state_dict is not None:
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
        "machine": _machine(device),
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


@dataclass(frozen=True, slots=True)
class RankingBench:
    """Per-frame GMM ranking time for each hypothesis count."""

    ms_per_frame: dict[int, float]
    iterations: dict[int, int]
    batch_size: int
    map_px: int
    threads: int
    device: str
    noise: float

    def as_dict(self) -> dict[str, object]:
        return {
            "bench": "ranking",
            "ms_per_frame": {str(m): round(v, 4) for m, v in self.ms_per_frame.items()},
            "em_iterations": {str(m): v for m, v in self.iterations.items()},
            "batch_size": self.batch_size,
            "map_px": self.map_px,
            "threads": self.threads,
            "device": self.device,
            "noise": self.noise,
            "machine": _machine(),
        }


def synthetic_predictions(
    batch: int, hypotheses: int, map_px: int, seed: int = 0, noise: float = 0.01
) -> np.ndarray:
    """Maps that look like network output: one random grasp per map plus Gaussian noise of std ``noise``."""
    from graspbag.core.beliefmaps import BeliefMapConfig, render_map_grasp
    from graspbag.core.grasp import Grasp
    from graspbag.core.transforms import STANDARD_CROP_PX

    rng = np.random.default_rng(seed)
    config = BeliefMapConfig(map_px=map_px, crop_px=max(STANDARD_CROP_PX, map_px))
    maps = np.empty((batch, hypotheses, map_px, map_px), dtype=np.float32)
    for b in range(batch):
        for m in range(hypotheses):
            g = Grasp(
                x_px=rng.uniform(0.3, 0.7) * map_px,
                y_px=rng.uniform(0.3, 0.7) * map_px,
                theta_rad=rng.uniform(-np.pi / 2, np.pi / 2),
                h_px=rng.uniform(0.05, 0.12) * map_px,
                w_px=rng.uniform(0.08, 0.25) * map_px,
            )
            maps[b, m] = render_map_grasp(g, config) * rng.uniform(0.5, 1.0)
    maps += rng.normal(0.0, noise, size=maps.shape).astype(np.float32)
    return maps


def bench_ranking(
    hypotheses: Sequence[int] = (1, 5, 10),
    batch_size: int = 8,
    map_px: int = 128,
    repeats: int = 20,
    warmup: int = 3,
    device: str = "cpu",
    noise: float = 0.01,
) -> RankingBench:
    """Time :func:`graspbag.core.ranking.rank_maps` per frame (median over repeats, warm-up excluded)."""
    import torch

    from graspbag.core.ranking import RankingConfig, rank_maps

    config = RankingConfig()
    per_frame: dict[int, float] = {}
    iterations: dict[int, int] = {}
    for m in hypotheses:
        maps = torch.from_numpy(synthetic_predictions(batch_size, m, map_px, seed=m, noise=noise)).to(device)

        def run(maps: torch.Tensor = maps) -> object:
            result = rank_maps(maps, config)
            if maps.is_cuda:
                torch.cuda.synchronize()
            return result

        per_frame[m] = median_ms(run, repeats, warmup) / batch_size
        iterations[m] = rank_maps(maps, config).iterations
    return RankingBench(per_frame, iterations, batch_size, map_px, torch.get_num_threads(), device, noise)


def _forward(module: Any, x: Any, device: Any, precision: str) -> Callable[[], None]:
    import torch

    from graspbag.model.precision import autocast

    def run() -> None:
        with torch.inference_mode(), autocast(device, precision):
            module(x)
        if device.type == "cuda":
            torch.cuda.synchronize()

    return run


def bench_model(
    batch_size: int = 4,
    precision: str = "auto",
    hypotheses: int = 10,
    input_px: int = 256,
    backbone: str = "resnet50",
    channels_last: bool = True,
    repeats: int = 5,
    warmup: int = 2,
    device: str = "auto",
    engine: str = "fused",
) -> dict[str, Any]:
    """Bare torchvision ResNet-50 against the full FCRN, and the decoder fast against naive, in one run.

    Every module is timed through the same ``engine`` (:class:`~graspbag.model.inference.Engine`): with
    ``fused`` the ResNet-50 baseline and the naive decoder are folded and packed exactly like the FCRN
    and the fast decoder, so the ratios compare the networks, not the engines. The naive decoder is also
    timed as plain eager modules under autocast (``decoder_naive_eager_ms``): the textbook reference.
    With ``compiled`` the warm-up includes the compilation. A precision the device lacks is
    :func:`skipped`, not timed."""
    import copy

    import torch
    import torchvision

    from graspbag.model.config import ModelConfig, Precision
    from graspbag.model.fastpath import optimise_for_inference
    from graspbag.model.inference import Engine, compile_for_inference, resolve_device
    from graspbag.model.network import FastUpConv, Fcrn
    from graspbag.model.precision import autocast, cpu_model

    dev = resolve_device(device)
    measured, lacking = bench_precisions(dev, precision)
    if not measured:
        [(chosen, why)] = lacking.items()
        return skipped("model", dev, chosen, why)
    precision = measured[0]
    mode = Engine(engine)
    torch.manual_seed(0)
    fmt = torch.channels_last if channels_last or mode is Engine.FUSED else torch.contiguous_format
    fast = Fcrn(ModelConfig(backbone=backbone, hypotheses=hypotheses, input_px=input_px)).eval()
    naive = Fcrn(
        ModelConfig(backbone=backbone, hypotheses=hypotheses, input_px=input_px, fast_upprojection=False)
    ).eval()
    # Same weights in both decoders: the naive 5x5 kernels carry the fast form's sub-kernels.
    fast_state = fast.decoder.state_dict()
    with torch.no_grad():
        for key, value in naive.decoder.state_dict().items():
            if key in fast_state:
                fast_state[key].copy_(value)
        for slow_block, fast_block in zip(naive.decoder, fast.decoder, strict=True):
            for name in ("up1", "up_skip"):
                fast_conv: FastUpConv = getattr(fast_block, name)
                fast_conv.load_from_5x5(getattr(slow_block, name).conv.weight)
    resnet = torchvision.models.resnet50(weights=None).eval()
    pristine = copy.deepcopy(fast) if "int8" in measured else None  # the engine folds the modules it packs
    for m in (fast, naive, resnet):
        m.to(dev).to(memory_format=fmt)
    images = (torch.rand(batch_size, 3, input_px, input_px, device=dev) * 255).contiguous(memory_format=fmt)
    normalised = fast.normalise(images).contiguous(memory_format=fmt)
    with torch.inference_mode():
        feats = fast.forward_features(normalised).contiguous(memory_format=fmt)
    dtype = Precision(precision).dtype

    def prepare(module: Any) -> Any:
        if mode is Engine.FUSED:
            return optimise_for_inference(module, dtype)
        return compile_for_inference(module) if mode is Engine.COMPILED else module

    fast_decoder = prepare(fast.decoder)
    fns: dict[str, Callable[[], None]] = {
        "resnet": _forward(prepare(resnet), normalised, dev, precision),
        "fcrn": _forward(prepare(fast), images, dev, precision),
        "fast": _forward(fast_decoder, feats, dev, precision),
        "naive": _forward(prepare(naive.decoder), feats, dev, precision),
    }
    if mode is not Engine.EAGER:
        fns["naive_eager"] = _forward(naive.decoder, feats, dev, precision)
    for p in measured[1:]:  # the FCRN in every other precision, timed in the same turns
        if p == "int8":
            from graspbag.model import int8

            calibration = (torch.randint(0, 256, images.shape, dtype=torch.uint8) for _ in range(4))
            assert pristine is not None
            fns[f"fcrn_{p}"] = _forward(int8.quantise(pristine, calibration)[0], images, dev, p)
        else:
            fns[f"fcrn_{p}"] = _forward(optimise_for_inference(fast, Precision(p).dtype), images, dev, p)
    ms = interleaved_median_ms(fns, repeats, max(warmup, 1 if mode is Engine.COMPILED else 0))
    by_precision = {precision: ms["fcrn"], **{p: ms[f"fcrn_{p}"] for p in measured[1:]}}
    resnet_ms, fcrn_ms, dec_fast, dec_naive = ms["resnet"], ms["fcrn"], ms["fast"], ms["naive"]
    dec_naive_eager = ms.get("naive_eager", dec_naive)
    with torch.inference_mode():
        with autocast(dev, precision):
            a = fast_decoder(feats).float()
        b = naive.decoder(feats.float()).float()
    threads = torch.get_num_threads()
    return {
        "bench": "model",
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_model(),
        "threads": threads,
        "precision": precision,
        "measured": measured,
        "skipped": lacking,
        "machine": _machine(dev),
        "engine": mode.value,
        "fcrn_ms_per_frame_by_precision": {p: round(v / batch_size, 3) for p, v in by_precision.items()},
        "speedup_over_first": {p: round(by_precision[precision] / v, 3) for p, v in by_precision.items()},
        "batch_size": batch_size,
        "input_px": input_px,
        "hypotheses": hypotheses,
        "channels_last": fmt is torch.channels_last,
        "fcrn_ms_per_frame": round(fcrn_ms / batch_size, 3),
        "resnet50_ms_per_frame": round(resnet_ms / batch_size, 3),
        "ratio": round(fcrn_ms / resnet_ms, 3),
        "decoder_fast_ms": round(dec_fast / batch_size, 3),
        "decoder_naive_ms": round(dec_naive / batch_size, 3),
        "decoder_speedup": round(dec_naive / dec_fast, 3),
        "decoder_naive_eager_ms": round(dec_naive_eager / batch_size, 3),
        "decoder_speedup_vs_eager_naive": round(dec_naive_eager / dec_fast, 3),
        "decoder_max_abs_diff": float((a - b).abs().max()),
        "decoder_max_abs": float(b.abs().max()),
    }


def synthetic_recording(path: str | Path, frames: int, seed: int = 0) -> Path:
    """An MCAP of ``frames`` 640x480 JPEG camera frames (foxglove.CompressedImage) of synthetic objects."""
    import math

    import cv2
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from graspbag.core.transforms import Affine
    from graspbag.datasets.synth import SHAPES, SynthConfig, background_texture, render_view
    from graspbag.io.annotate import compressed_image
    from graspbag.io.mcapwriter import McapOutput

    classes = sorted(SHAPES)
    backgrounds = [background_texture((seed, 99, b)) for b in range(2)]
    with McapOutput(path, force=True) as out:
        ch = out.protobuf_channel("/camera/image/compressed", CompressedImage)
        for i in range(frames):
            rng = np.random.default_rng([seed, i])
            shape = SHAPES[classes[i % len(classes)]](rng, SynthConfig())
            pose = Affine.similarity(
                angle_rad=rng.uniform(-math.pi, math.pi),
                centre=(0.0, 0.0),
                shift=(320 + rng.uniform(-40, 40), 240 + rng.uniform(-40, 40)),
            )
            rgb = render_view(shape, pose, backgrounds[i % 2], rng.uniform(40, 220, 3), rng)
            _ok, jpg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
            t = 1_700_000_000 * 10**9 + i * 33_000_000
            out.write_proto(ch, t, compressed_image(jpg.tobytes(), "jpeg", t, "camera"))
    return Path(path)


PAPER_MODEL_STEPS = 740  #: training steps of the cached paper-size model (batch 5)


def paper_model_path() -> Path:
    """Where ``graspbag bench paper-model`` caches its checkpoint: ``$GRASPBAG_CACHE_DIR`` or
    ``~/.cache/graspbag``."""
    root = os.environ.get("GRASPBAG_CACHE_DIR") or Path.home() / ".cache" / "graspbag"
    return Path(root) / "paper-synth-m10.pt"


def make_paper_model(
    output: str | Path | None = None,
    steps: int = PAPER_MODEL_STEPS,
    device: str = "auto",
    callback: Any = None,
) -> Path:
    """The paper's network (ResNet-50 FCRN, M = 10, 256 px), trained ``steps`` steps on a small
    synthetic set and exported in fp16: not a grasp detector, but maps shaped like a trained model's
    (blobs, not noise), so that the ranking costs in ``bench pipeline --paper-model`` are a real run's."""
    import tempfile

    from graspbag.datasets.preprocess import AugmentConfig
    from graspbag.datasets.synth import SynthConfig, generate
    from graspbag.model.checkpoint import export_checkpoint
    from graspbag.model.config import ModelConfig, TrainConfig
    from graspbag.model.inference import resolve_device
    from graspbag.model.precision import default_precision
    from graspbag.model.training import train

    output = Path(output) if output else paper_model_path()
    precision = default_precision(resolve_device(device))
    with tempfile.TemporaryDirectory(prefix="graspbag-paper-") as tmp:
        data = Path(tmp) / "synth"
        generate(data, SynthConfig(objects_per_class=3, views=4, seed=2))
        config = TrainConfig(
            fold=-1,
            epochs=steps,  # an upper bound: max_steps ends the training
            batch_size=5,
            optimizer="adam",
            lr=1e-3,
            weight_decay=1e-4,
            sigma_across_px=2.0,
            augment=AugmentConfig(copies=2),
            precision=precision,
            device=device,
            max_steps=steps,
        )
        trained = train(data, Path(tmp) / "paper.pt", ModelConfig(hypotheses=10), config, callback=callback)
        output.parent.mkdir(parents=True, exist_ok=True)
        label = f"paper-size FCRN trained {steps} steps on synthetic data: for timing only"
        return export_checkpoint(trained, output, half=True, label=label)


class _ForwardClock:
    """The model's forward-only rate on one batch of random pixels, timed again between runs."""

    def __init__(
        self, ckpt: Any, dev: Any, precision: str, engine: str, batch_size: int, frames: int
    ) -> None:
        import torch

        from graspbag.model.inference import Predictor

        self.predictor = Predictor(ckpt.build_for(precision), dev, precision, engine=engine)
        s = ckpt.config.input_px
        self.pixels = torch.randint(0, 256, (batch_size, 3, s, s), dtype=torch.uint8)
        self.cuda = dev.type == "cuda"
        self.batch_size, self.repeats = batch_size, max(3, frames // batch_size // 2)
        for _ in range(2):  # warm-up: weight layouts, allocator
            self.forward()

    def forward(self) -> None:
        import torch

        self.predictor.maps(self.pixels)
        if self.cuda:
            torch.cuda.synchronize()

    def rate(self) -> float:
        """Frames per second, the median of a few batches."""
        return self.batch_size / (median_ms(self.forward, repeats=self.repeats, warmup=0) / 1e3)


@dataclass
class _PipelineRuns:
    """Every run of a pipeline bench, each divided by the mean of the forward-only rates timed just
    before and just after it: a shared machine's speed drifts by more than the ratios differ."""

    io_threads: tuple[int, ...]
    forward_fps: list[float] = field(default_factory=list)
    summaries: dict[int, list[Any]] = field(default_factory=dict)
    ratios: dict[int, list[float]] = field(default_factory=dict)
    yardstick: list[float] = field(default_factory=list)
    output_bytes: int = 0

    def add(self, n: int, summary: Any, output: Path, forward_fps: float) -> None:
        self.summaries.setdefault(n, []).append(summary)
        self.output_bytes = output.stat().st_size
        self.forward_fps.append(forward_fps)
        self.ratios.setdefault(n, []).append(summary.fps / ((self.forward_fps[-2] + forward_fps) / 2))

    def stage_cpu(self) -> dict[str, float]:
        """CPU time per stage: the median over all runs of each stage's per-frame mean."""
        runs = [r for rs in self.summaries.values() for r in rs]
        stages = max(runs, key=lambda r: r.fps).cpu_ms_per_frame
        return {
            stage: round(float(np.median([r.cpu_ms_per_frame.get(stage, 0.0) for r in runs])), 3)
            for stage in stages
        }

    def figures(self) -> dict[str, Any]:
        first = self.io_threads[0]
        best = max(self.summaries[first], key=lambda r: r.fps)
        cpu = self.stage_cpu()
        return {
            "pipeline_fps": round(best.fps, 2),
            "model_fps": round(float(np.median(self.forward_fps)), 2),
            "ratio": round(float(np.median(self.ratios[first])), 3),  #: the median of the runs' ratios
            "latency_ms": best.latency_ms,
            "runs_fps": [round(r.fps, 2) for r in self.summaries[first]],
            "io_threads_fps": {str(n): round(max(r.fps for r in rs), 2) for n, rs in self.summaries.items()},
            "io_threads_ratio": {str(n): round(float(np.median(rs)), 3) for n, rs in self.ratios.items()},
            "forward_fps_between_runs": [round(f, 2) for f in self.forward_fps],
            "overhead_cpu_ms_per_frame": round(sum(cpu.values()), 3),
            # the machine's speed at the time: one thread decoding the recording's JPEGs, alone
            "yardstick_jpeg_decode_ms": round(float(np.median(self.yardstick)), 3),
            "overhead_cpu_ms_by_stage": cpu,
            "output_bytes": self.output_bytes,  #: the annotated MCAP of the last run (same in every run)
        }


def _pipeline_model(model: str | Path | None, paper_model: bool, tmp: Path) -> tuple[Path, bool]:
    """The checkpoint a pipeline bench times, and whether it has random weights: the one named, else
    the cached paper model or a random-weight paper-size one (``paper_model``), else the demo."""
    import torch

    from graspbag.model.checkpoint import save_checkpoint
    from graspbag.model.config import ModelConfig
    from graspbag.model.network import Fcrn
    from graspbag.model.shipped import demo_checkpoint

    if model is not None:
        return Path(model), False
    if not paper_model:
        return demo_checkpoint(), False
    if paper_model_path().is_file():
        return paper_model_path(), False
    torch.manual_seed(0)
    return save_checkpoint(tmp / "paper.pt", Fcrn(ModelConfig(hypotheses=10)), {"data": "random"}), True


def bench_pipeline(
    model: str | Path | None = None,
    frames: int = 64,
    batch_size: int | None = None,
    precision: str = "auto",
    device: str = "auto",
    repeats: int = 3,
    paper_model: bool = False,
    engine: str = "fused",
    io_threads: tuple[int, ...] = (1, 2),
    heatmaps: str = "all",
    compression: str = "lz4",
) -> dict[str, Any]:
    """``graspbag run`` frames/s over a recording against the model's forward-only frames/s, one run;
    with each number of output-stage threads, and the CPU time per frame of everything but the forward
    pass, by stage (thread CPU time, not wall time).

    ``paper_model`` times the paper's configuration (ResNet-50 FCRN, M = 10, 256 px): the cached model
    of :func:`make_paper_model` when there is one (maps like a trained model's), else random weights
    (the same forward speed, but noise maps whose EM fits no trained model needs). A precision the
    device lacks is :func:`skipped`, not timed.
    """
    import tempfile

    import torch

    from graspbag.io.choices import Compression, Heatmaps
    from graspbag.model.checkpoint import load_checkpoint
    from graspbag.model.config import Precision
    from graspbag.model.inference import Engine, default_batch_size, resolve_device
    from graspbag.model.precision import cpu_model
    from graspbag.run.pipeline import RunConfig, run

    dev = resolve_device(device)
    measured, lacking = bench_precisions(dev, precision)
    if not measured:
        [(chosen, why)] = lacking.items()
        return skipped("pipeline", dev, chosen, why)
    batch_size = default_batch_size(dev) if batch_size is None else batch_size
    with tempfile.TemporaryDirectory(prefix="graspbag-bench-") as tmp:
        ckpt_path, random_weights = _pipeline_model(model, paper_model, Path(tmp))
        ckpt = load_checkpoint(ckpt_path)
        rec, out = synthetic_recording(Path(tmp) / "in.mcap", frames), Path(tmp) / "out.mcap"
        paths = {
            p: int8_checkpoint(ckpt_path, rec, Path(tmp) / "int8.pt") if p == "int8" else ckpt_path
            for p in measured
        }
        ckpts = {p: ckpt if paths[p] == ckpt_path else load_checkpoint(paths[p]) for p in measured}
        clocks = {p: _ForwardClock(ckpts[p], dev, p, engine, batch_size, frames) for p in measured}
        runs = {p: _PipelineRuns(io_threads, forward_fps=[clocks[p].rate()]) for p in measured}
        jpegs = _jpeg_fields(rec)
        for _ in range(repeats):
            for p in measured:  # in turns, so a slow spell of the machine falls on each
                runs[p].yardstick.append(_jpeg_decode_ms(jpegs))
                for n in io_threads:
                    config = RunConfig(
                        rec, out, checkpoint=paths[p], batch_size=batch_size, device=device,
                        precision=Precision(p), force=True, engine=Engine(engine), io_threads=n,
                        heatmaps=Heatmaps(heatmaps), compression=Compression(compression),
                    )  # fmt: skip
                    runs[p].add(n, run(config), out, clocks[p].rate())
    precision = measured[0]
    figures = {p: r.figures() for p, r in runs.items()}
    return {
        "bench": "pipeline",
        "model": str(ckpt_path),
        "model_config": ckpt.config.as_dict(),
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_model(),
        "threads": torch.get_num_threads(),
        "precision": precision,
        "measured": measured,
        "skipped": lacking,
        "machine": _machine(dev),
        "engine": engine,
        "batch_size": batch_size,
        "frames": frames,
        **figures[precision],
        "by_precision": figures,
        "maps_from": "random weights (noise maps: slow EM fits no trained model gives; "
        "graspbag bench paper-model makes a trained one)"
        if random_weights
        else f"trained model {ckpt_path.name}",
        "heatmaps": heatmaps,
        "compression": compression,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(not set: spinning)"),
    }


def _jpeg_fields(rec: Path) -> list[Any]:
    """The recording's JPEG frames, read once."""
    from graspbag.io.images import ImageFields
    from graspbag.io.recordings import open_recording

    with open_recording(rec) as r:
        return [ImageFields(0, "", True, bytes(r.deserialise(m).data), encoding="jpeg") for m in r.messages()]


def _jpeg_decode_ms(images: list[Any]) -> float:
    """Thread CPU ms to decode one of the recording's frames, alone: a yardstick of the machine's speed
    to read the stage times against (a shared machine's speed drifts by more than they differ)."""
    from graspbag.io.images import decode_compressed

    c0 = time.thread_time()
    for f in images:
        decode_compressed(f)
    return (time.thread_time() - c0) * 1e3 / max(1, len(images))


def top1_agreement(a: list[Any], b: list[Any]) -> float:
    """Share of frames whose top-1 grasps are the same rectangle by the rectangle metric (or both none)."""
    from graspbag.core.metric import is_correct

    same = 0
    for x, y in zip(a, b, strict=True):
        if x is None or y is None:
            same += x is None and y is None
        else:
            same += is_correct(y, [x.corners()])
    return same / max(len(a), 1)


def bench_precision(
    model: str | Path | None = None,
    data: str | Path | None = None,
    recording: str | Path | None = None,
    precision: str = "auto",
    device: str = "auto",
    batch_size: int = 8,
    synthetic_frames: int = 160,
) -> dict[str, Any]:
    """Reduced precision against fp32: top-1 agreement on recordings and on an evaluation set, and the
    evaluation accuracy in both (default data: a fresh synthetic set, the shipped fixture and, with
    ``synthetic_frames``, a generated 640x480 JPEG recording of that many frames). ``auto``: fp16 on
    CUDA, bf16 on the CPU; a precision the device lacks is :func:`skipped`, not compared."""
    import tempfile

    from graspbag.datasets.cornell import read_cornell
    from graspbag.datasets.fixtures import shipped_fixture
    from graspbag.datasets.synth import SynthConfig, generate
    from graspbag.model.checkpoint import load_checkpoint
    from graspbag.model.config import Precision
    from graspbag.model.inference import Predictor, resolve_device
    from graspbag.model.shipped import demo_checkpoint
    from graspbag.review.evaluation import evaluate_model, summarise
    from graspbag.run.pipeline import RunConfig, run

    dev = resolve_device(device)
    precision, lacking = resolve_precision(dev, precision, reduced=True)
    if lacking:
        return skipped("precision", dev, precision, lacking)
    ckpt_path = Path(model) if model else demo_checkpoint()
    ckpt = load_checkpoint(ckpt_path)
    pre = ckpt.preprocess()
    with tempfile.TemporaryDirectory(prefix="graspbag-precision-") as tmp:
        if data is None:
            data = generate(Path(tmp) / "synth", SynthConfig(objects_per_class=2, views=3, seed=77)).root
        samples = read_cornell(data).samples
        results = {}
        for prec in ("fp32", precision):
            predictor = Predictor(ckpt.build_for(prec), dev, prec)
            results[prec] = evaluate_model(predictor, samples, pre, batch_size)
        tops = {k: [r.hypotheses[0].grasp for r in v] for k, v in results.items()}
        acc = {k: summarise(0, v).top1 for k, v in results.items()}
        rec = Path(recording) if recording else shipped_fixture()

        def both(path: Path) -> dict[str, list[Any]]:
            tops = {}
            for prec in ("fp32", precision):
                out = Path(tmp) / f"{prec}.mcap"
                run(
                    RunConfig(
                        path,
                        out,
                        checkpoint=ckpt_path,
                        batch_size=batch_size,
                        device=device,
                        precision=Precision(prec),
                        force=True,
                    )
                )
                tops[prec] = _top_grasps(out)
            return tops

        frames = both(rec)
        generated = (
            both(synthetic_recording(Path(tmp) / "generated.mcap", synthetic_frames, seed=5))
            if synthetic_frames
            else {"fp32": [], precision: []}
        )
    return {
        "bench": "precision",
        "model": str(ckpt_path),
        "device": str(dev),
        "precision": precision,
        "measured": ["fp32", precision],
        "skipped": {},
        "machine": _machine(dev),
        "eval_images": len(samples),
        "eval_agreement": round(top1_agreement(tops["fp32"], tops[precision]), 4),
        "eval_top1_fp32": round(acc["fp32"], 4),
        f"eval_top1_{precision}": round(acc[precision], 4),
        "eval_top1_delta_points": round(100 * (acc[precision] - acc["fp32"]), 2),
        "recording": str(rec),
        "recording_frames": len(frames["fp32"]),
        "recording_agreement": round(top1_agreement(frames["fp32"], frames[precision]), 4),
        "generated_recording_frames": len(generated["fp32"]),
        "generated_recording_agreement": round(top1_agreement(generated["fp32"], generated[precision]), 4)
        if synthetic_frames
        else None,
    }


def _top_grasps(path: Path) -> list[Any]:
    """The top-1 grasp of every frame of a graspbag output, in file order."""
    from graspbag.core.grasp import Grasp
    from graspbag.io.outputs import HYPOTHESES, records

    out = []
    for _, _, r in records(path, HYPOTHESES):
        top = r["hypotheses"][0] if r["hypotheses"] else None
        g = top["grasp"] if top and top["valid"] else None
        out.append(None if g is None else Grasp(g["x_px"], g["y_px"], g["theta_rad"], g["h_px"], g["w_px"]))
    return out


def bench_fleet(
    model: str | Path | None = None,
    frames: int = 48,
    recordings: int = 4,
    copies: tuple[int, ...] = (1, 2, 4, 8),
    ray: bool = True,
    scratch: Path | None = None,
) -> dict[str, Any]:
    """The same fleet (``recordings`` synthetic 640x480 recordings of ``frames`` frames) through each
    executor, and 1, 2, 4, 8 copies of one recording through one process: frames/s, the fixed cost of
    each executor (start-up, one model load per worker), and whether the cost grows linearly with frames."""
    import shutil
    import tempfile
    from dataclasses import replace

    from graspbag.fleet.manifest import FleetConfig, discover, plan
    from graspbag.fleet.runner import run_fleet
    from graspbag.model.precision import cpu_model
    from graspbag.run.cancel import Cancel
    from graspbag.run.pipeline import Detector, DetectorSpec, RunConfig

    root = Path(tempfile.mkdtemp(prefix="graspbag-bench-fleet-", dir=scratch))
    try:
        src = root / "in"
        src.mkdir()
        one = synthetic_recording(src / "r0.mcap", frames)
        for k in range(1, recordings):
            shutil.copy(one, src / f"r{k}.mcap")
        found = discover([src])
        template = RunConfig(
            found[0][0], root / "x.mcap", checkpoint=Path(model) if model else None, device="cpu"
        )
        spec = DetectorSpec.of(template)
        t0 = time.perf_counter()
        Detector(spec)
        load_s = time.perf_counter() - t0
        executors: dict[str, Any] = {}
        runs = [("local", 1), ("processes", 1), ("processes", 2)] + ([("ray", 2)] if ray else [])
        for executor, workers in runs:
            name = f"{executor}-{workers}"
            out = root / name
            items = plan(found, out)
            t0 = time.perf_counter()
            summary = run_fleet(
                items, template, spec, FleetConfig(out, executor=executor, workers=workers), Cancel()
            )
            wall = time.perf_counter() - t0
            total = sum(int(e.get("frames_ok") or 0) for e in summary.entries)
            busy = sum(float(e.get("wall_s") or 0) for e in summary.entries)
            executors[name] = {
                "wall_s": round(wall, 2),
                "frames": total,
                "frames_per_s": round(total / wall, 2),
                "recording_wall_s_sum": round(busy, 2),
                # what the executor adds on top of the recordings' own time (start-up, model loads)
                "overhead_s": round(wall - busy / workers, 2),
            }
        scaling: dict[str, float] = {}
        detector = Detector(spec)
        from graspbag.run.pipeline import run

        for n in copies:
            long = root / f"copies{n}.mcap"
            _concatenate(one, long, n)
            t0 = time.perf_counter()
            run(
                replace(template, input=long, output=root / f"copies{n}.out.mcap", force=True),
                detector=detector,
            )
            scaling[str(n)] = round(time.perf_counter() - t0, 3)
        per_copy = {k: round(v / int(k), 3) for k, v in scaling.items()}
        return {
            "bench": "fleet",
            "cpu": cpu_model(),
            "machine": _machine(),
            "recordings": recordings,
            "frames_per_recording": frames,
            "model_load_s": round(load_s, 2),
            "executors": executors,
            "copies_wall_s": scaling,
            "copies_s_per_copy": per_copy,
            "linearity": round(per_copy[str(copies[-1])] / per_copy[str(copies[0])], 3),
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _concatenate(src: Path, dst: Path, n: int) -> None:
    """``n`` copies of a recording one after the other in time (log times and stamps shifted)."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from graspbag.io.mcapwriter import McapOutput
    from graspbag.io.recordings import open_recording

    with open_recording(src) as rec:
        messages = list(rec.messages())
    span = messages[-1].log_time_ns - messages[0].log_time_ns + 33_000_000
    with McapOutput(dst, force=True) as out:
        ch = out.protobuf_channel("/camera/image/compressed", CompressedImage)
        for k in range(n):
            for m in messages:
                img = CompressedImage.FromString(m.data)
                t = m.log_time_ns + k * span
                img.timestamp.seconds, img.timestamp.nanos = divmod(t, 10**9)
                out.write_proto(ch, t, img)


#: What one process of ``graspbag bench startup`` times: the imports (torch included), the model made
#: ready (loaded, packed for the engine, the kernels' library loaded), the first frame of the recording
#: (decoded, cropped, forward pass, ranking), then the whole recording through ``run``; one JSON line.
_STARTUP_PROBE = r"""
import json, sys, time
t0 = time.perf_counter()
from pathlib import Path
from graspbag.io.images import to_frame
from graspbag.io.recordings import open_recording
from graspbag.model.inference import prepare
from graspbag.run.pipeline import Detector, DetectorSpec, RunConfig, image_topics, run
t1 = time.perf_counter()
recording, out, model = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]) if sys.argv[3] else None
detector = Detector(DetectorSpec(model, device="cpu"))
t2 = time.perf_counter()
with open_recording(recording) as rec:
    m = next(iter(rec.messages(image_topics(rec, ())[:1])))
    frame = to_frame(m, rec.deserialise(m))
prepared = prepare(frame.rgb, detector.pre)
detector.predictor.predict([prepared])
t3 = time.perf_counter()
summary = run(RunConfig(recording, out, checkpoint=model, device="cpu", force=True))
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "model_load_s": t2 - t1, "first_frame_s": t3 - t2,
                  "whole_recording_s": t4 - t3, "frames": summary.frames_ok}))
"""


def _timed_process(args: list[str], env: dict[str, str]) -> tuple[float, str]:
    import subprocess
    import sys

    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, check=False)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:3])} failed ({done.returncode}): {done.stderr[-2000:]}")
    return wall, done.stdout


def bench_startup(
    recording: str | Path | None = None, model: str | Path | None = None, warm: int = 2
) -> dict[str, Any]:
    """How long graspbag takes to start, in fresh processes: ``graspbag run`` on a recording (the shipped
    fixture) and a probe of its stages (imports, model load, first frame, the whole recording), first
    *cold* — every compile cache a run could write (numba's, torch inductor's, ``XDG_CACHE_HOME``) in
    new empty directories, as on a fresh install or CI runner — then ``warm`` times with those caches
    as the cold run left them. The ratio first / second ``graspbag run`` is what a user waits for."""
    import tempfile

    from graspbag.datasets.fixtures import shipped_fixture
    from graspbag.model.precision import machine

    source = Path(recording) if recording else shipped_fixture()
    with tempfile.TemporaryDirectory(prefix="graspbag-startup-") as tmp:
        caches = Path(tmp) / "caches"
        env = {
            **os.environ,
            "NUMBA_CACHE_DIR": str(caches / "numba"),
            "TORCHINDUCTOR_CACHE_DIR": str(caches / "inductor"),
            "XDG_CACHE_HOME": str(caches / "xdg"),
        }
        out = str(Path(tmp) / "out.mcap")
        cli = ["-m", "graspbag.cli.main", "run", str(source), "-o", out, "--force", "--device", "cpu"]
        if model:
            cli += ["--model", str(model)]
        probe = ["-c", _STARTUP_PROBE, str(source), out, str(model or "")]
        rows: list[dict[str, Any]] = []
        for i in range(1 + warm):  # cold first: the caches are empty only then
            run_s, _ = _timed_process(cli, env)
            probe_s, text = _timed_process(probe, env)
            rows.append({"state": "cold" if i == 0 else "warm", "graspbag_run_s": round(run_s, 3),
                         "probe_process_s": round(probe_s, 3),
                         **{k: round(v, 3) if isinstance(v, float) else v for k, v in json.loads(text.splitlines()[-1]).items()}})  # fmt: skip
    warm_runs = [r["graspbag_run_s"] for r in rows[1:]]
    second = float(np.median(warm_runs)) if warm_runs else math.nan
    return {
        "bench": "startup",
        "recording": str(source),
        "model": str(model or "demo"),
        "machine": machine(),
        "runs": rows,
        "first_run_s": rows[0]["graspbag_run_s"],
        "second_run_s": round(second, 3),
        "first_over_second": round(rows[0]["graspbag_run_s"] / second, 3) if warm_runs else None,
    }
