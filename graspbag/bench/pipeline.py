"""``graspbag bench pipeline``: ``graspbag run`` end to end against the network's forward pass alone,
timed in turns, with where the CPU time outside the network goes."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from graspbag.bench.common import (
    bench_precisions,
    int8_checkpoint,
    machine,
    median_ms,
    skipped,
    synthetic_recording,
)
from graspbag.bench.papermodel import paper_model_path


class _ForwardClock:
    """The model's forward-only rate on one batch of random pixels (``views`` inputs per frame, as the
    test-time transforms give), timed again between runs; with ``streams`` > 1 (the run's batches in
    flight), also that many batches at once from as many threads, and the faster of the two counts: the
    network alone at its best, whichever way it runs."""

    def __init__(
        self,
        ckpt: Any,
        dev: Any,
        precision: str,
        engine: str,
        batch_size: int,
        frames: int,
        views: int = 1,
        streams: int = 1,
    ) -> None:
        import concurrent.futures

        import torch

        from graspbag.model.inference import Predictor

        self.predictor = Predictor(ckpt.build_for(precision, engine), dev, precision, engine=engine)
        self.streamed = (
            Predictor(ckpt.build_for(precision, engine, streams=streams), dev, precision, engine=engine)
            if streams > 1
            else None
        )
        self.pool = concurrent.futures.ThreadPoolExecutor(streams) if streams > 1 else None
        s = ckpt.config.input_px
        self.pixels = torch.randint(0, 256, (batch_size * views, 3, s, s), dtype=torch.uint8)
        self.cuda = dev.type == "cuda"
        self.batch_size, self.streams = batch_size, streams
        self.repeats = max(3, frames // batch_size // 2)
        for _ in range(2):  # warm-up: weight layouts, allocator
            self.forward()
            self.forward_streamed()

    def forward(self) -> None:
        import torch

        self.predictor.maps(self.pixels)
        if self.cuda:
            torch.cuda.synchronize()

    def forward_streamed(self) -> None:
        if self.streamed is not None and self.pool is not None:
            maps = self.streamed.maps
            list(self.pool.map(lambda _: maps(self.pixels), range(self.streams)))

    def rate(self) -> float:
        """Frames per second, the median of a few batches (the faster way when there are two)."""
        one = self.batch_size / (median_ms(self.forward, repeats=self.repeats, warmup=0) / 1e3)
        if self.streamed is None:
            return one
        ms = median_ms(self.forward_streamed, repeats=max(2, self.repeats // self.streams), warmup=0)
        return max(one, self.streams * self.batch_size / (ms / 1e3))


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
    tta: int | None = None,
    full_decode: bool = False,
    scene: str = "textured",
    in_flight: tuple[int, ...] = (),
) -> dict[str, Any]:
    """``graspbag run`` frames/s over a recording against the model's forward-only frames/s, one run;
    with each number of output-stage threads, and the CPU time per frame of everything but the forward
    pass, by stage (thread CPU time, not wall time).

    ``paper_model`` times the paper's configuration (ResNet-50 FCRN, M = 10, 256 px): the cached model
    of :func:`make_paper_model` when there is one (maps like a trained model's), else random weights
    (the same forward speed, but noise maps whose EM fits no trained model needs). A precision the
    device lacks is :func:`skipped`, not timed. ``tta``: the test-time transforms per frame in both
    measurements (None: the model's own inference); ``full_decode``: ``run --full-decode``; ``scene``: the
    frames' scenes (:func:`synthetic_recording`: ``cornell`` for the real-image model); ``in_flight``:
    ``run --in-flight`` for the OpenVINO runs (empty: the run's default), several values each a run of
    its own in the same turns (labelled ``in flight N``), the forward-only rate of each the faster of one
    batch at a time and that many at once.
    """
    import tempfile

    import torch

    from graspbag.io.choices import Compression, Heatmaps
    from graspbag.model.checkpoint import load_checkpoint
    from graspbag.model.config import Precision
    from graspbag.model.inference import Engine, default_batch_size, resolve_device
    from graspbag.model.precision import cpu_model
    from graspbag.run.config import RunConfig
    from graspbag.run.pipeline import run

    dev = resolve_device(device)
    measured, lacking = bench_precisions(dev, precision)
    if not measured:
        [(chosen, why)] = lacking.items()
        return skipped("pipeline", dev, chosen, why)
    with tempfile.TemporaryDirectory(prefix="graspbag-bench-") as tmp:
        ckpt_path, random_weights = _pipeline_model(model, paper_model, Path(tmp))
        ckpt = load_checkpoint(ckpt_path)
        views = ckpt.trained_with.tta if tta is None else tta
        batch_size = default_batch_size(dev, views) if batch_size is None else batch_size
        rec, out = synthetic_recording(Path(tmp) / "in.mcap", frames, scene=scene), Path(tmp) / "out.mcap"
        variants, more_lacking = _variants(engine, measured, in_flight)
        lacking.update(more_lacking)
        int8 = int8_checkpoint(ckpt_path, rec, Path(tmp) / "int8.pt") if "int8" in measured else None
        paths = {k: int8 if p == "int8" and int8 else ckpt_path for k, (_, p, _) in variants.items()}
        ckpts = {k: ckpt if paths[k] == ckpt_path else load_checkpoint(paths[k]) for k in variants}
        streams = {k: _streams(e, dev, f) for k, (e, _, f) in variants.items()}
        clocks = {
            k: _ForwardClock(ckpts[k], dev, p, e, batch_size, frames, views, streams[k])
            for k, (e, p, _) in variants.items()
        }
        runs = {k: _PipelineRuns(io_threads, forward_fps=[clocks[k].rate()]) for k in variants}
        jpegs = _jpeg_fields(rec)
        for _ in range(repeats):
            for k, (e, p, f) in variants.items():  # in turns, so a slow spell of the machine falls on each
                runs[k].yardstick.append(_jpeg_decode_ms(jpegs))
                for n in io_threads:
                    config = RunConfig(
                        rec, out, checkpoint=paths[k], batch_size=batch_size, device=device,
                        precision=Precision(p), force=True, engine=Engine(e), io_threads=n,
                        heatmaps=Heatmaps(heatmaps), compression=Compression(compression), tta=views,
                        full_decode=full_decode, in_flight=f,
                    )  # fmt: skip
                    runs[k].add(n, run(config), out, clocks[k].rate())
        figures = {k: r.figures() for k, r in runs.items()}
        auto = _auto(ckpt, dev, measured, batch_size * views, figures) if engine == "all" else None
    precision = measured[0]
    first = next(iter(figures))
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
        "machine": machine(dev),
        "engine": engine,
        "batch_size": batch_size,
        "frames": frames,
        "tta": views,
        "in_flight": streams,  #: batches through the network at once, per variant (run --in-flight)
        "in_flight_paired": _paired(runs, variants, io_threads[0]),
        **figures[first],
        "by_precision": figures,  #: keyed by precision, or by "engine precision" with --engine all
        "auto": auto,  #: with --engine all, what run --engine auto picks here, against the runs timed
        "maps_from": "random weights (noise maps: slow EM fits no trained model gives; "
        "graspbag bench paper-model makes a trained one)"
        if random_weights
        else f"trained model {ckpt_path.name}",
        "heatmaps": heatmaps,
        "full_decode": full_decode,
        "scene": scene,
        "compression": compression,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(not set: spinning)"),
    }


def _paired(
    runs: dict[str, _PipelineRuns], variants: dict[str, tuple[str, str, int | None]], io_threads: int
) -> dict[str, Any]:
    """With several ``--in-flight`` values: each against the first, turn by turn (the runs of one turn
    follow each other within seconds, so the machine's drift cancels): the ratios of their frames/s,
    their geometric mean and how many turns it won."""
    out: dict[str, Any] = {}
    base: dict[tuple[str, str], list[float]] = {}
    for k, (e, p, n) in variants.items():
        if n is None:
            continue
        fps = [r.fps for r in runs[k].summaries[io_threads]]
        if (e, p) not in base:
            base[(e, p)] = fps
            continue
        ratios = [b / a for a, b in zip(base[(e, p)], fps, strict=True)]
        out[k] = {
            "per_turn": [round(r, 3) for r in ratios],
            "geomean": round(float(np.exp(np.mean(np.log(ratios)))), 3),
            "turns_won": sum(r > 1 for r in ratios),
        }
    return out


def _auto(
    ckpt: Any, dev: Any, measured: list[str], inputs: int, figures: dict[str, dict[str, Any]]
) -> dict[str, Any] | None:
    """What ``run --engine auto`` picks for ``ckpt`` here (its own measurement, or the one remembered, as
    a run asks for it: ``inputs`` a pass, OpenVINO with the run's batches in flight), and its pick's run
    frames/s against the best of the runs timed that are among its candidates (an int8 network the bench
    made is not one); None on CUDA, where auto follows a rule."""
    from graspbag.model.autoengine import choose
    from graspbag.model.config import Precision

    if dev.type != "cpu":
        return None
    wanted = None if len(measured) > 1 else Precision(measured[0])
    choice = choose(ckpt, dev, wanted, inputs, ckpt.config.input_px, _streams("openvino", dev, None))
    fps = {k: f["pipeline_fps"] for k, f in figures.items() if k in choice.ms_per_frame or k == choice.name}
    mine = fps.get(choice.name)
    best = max(fps, key=fps.__getitem__) if fps else None
    return {
        "choice": choice.as_dict(),
        "pipeline_fps": mine,
        "best": best,
        "best_pipeline_fps": fps.get(best) if best else None,
        "of_best": round(mine / fps[best], 3) if mine and best else None,  #: 1.0: the best of its candidates
    }


def _streams(engine: str, dev: Any, in_flight: int | None) -> int:
    """The batches a run of this engine has in flight (:func:`graspbag.run.detector.batches_in_flight`)."""
    import torch

    from graspbag.model.inference import Engine
    from graspbag.run.detector import batches_in_flight

    usable = engine == "openvino" and dev.type == "cpu"
    return batches_in_flight(Engine(engine), usable, in_flight, torch.get_num_threads(), explicit=False)[0]


def _variants(
    engine: str, measured: list[str], in_flight: tuple[int, ...] = ()
) -> tuple[dict[str, tuple[str, str, int | None]], dict[str, str]]:
    """What a pipeline bench runs: ``{label: (engine, precision, batches in flight)}`` (the label is the
    precision, or ``"engine precision"`` for ``all``: fused, openvino and onnxruntime, each at the
    precisions it has; int8 runs in OpenVINO only; an OpenVINO one once per ``in_flight`` value, labelled
    ``in flight N`` when there are several), and what was skipped, with why."""
    from graspbag.errors import ConfigError
    from graspbag.model import onnxruntime_engine, openvino_engine

    engines = ("fused", "openvino", "onnxruntime") if engine == "all" else (engine,)
    out: dict[str, tuple[str, str, int | None]] = {}
    lacking: dict[str, str] = {}
    for e in engines:
        for p in measured:
            if p == "int8" and engine == "all" and e != "openvino":
                continue  # int8 has one engine: timed once, as openvino
            e_run = "openvino" if p == "int8" else e
            try:
                if e_run == "openvino":
                    openvino_engine.check(p)
                elif e_run == "onnxruntime":
                    onnxruntime_engine.check(p)
            except ConfigError as err:
                lacking[f"{e_run} {p}"] = str(err)
                continue
            label = f"{e_run} {p}" if engine == "all" else p
            if e_run != "openvino" or not in_flight:
                out[label] = (e_run, p, None)
                continue
            for n in in_flight:
                out[f"{label} in flight {n}" if len(in_flight) > 1 else label] = (e_run, p, n)
    return out, lacking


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
