"""The detector: a checkpoint made ready once (network, engine, device, preprocessing, ranking), and
the network's pass over one batch of frames."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from graspbag.core.ranking import RankingConfig
from graspbag.errors import ConfigError
from graspbag.model.autoengine import Choice, choose
from graspbag.model.config import Precision
from graspbag.model.inference import (
    TTA_TRANSFORMS,
    Engine,
    Predictor,
    check_tta,
    default_batch_size,
    resolve_device,
)
from graspbag.model.precision import default_precision
from graspbag.run.config import RunConfig
from graspbag.run.sinks import FrameResult


@dataclass(slots=True)
class Batch:
    results: list[FrameResult]
    maps: torch.Tensor  #: (B x N, M, m, m) on the model's device: each frame's N views, frame-major
    views: int = 1  #: N, the test-time transforms of each frame


def infer(predictor: Predictor, batch: list[FrameResult]) -> Batch:
    """The network on one batch (calling thread), every view of every frame in one pass; ranking
    follows in the writer thread, overlapped."""
    t0 = time.perf_counter()
    pixels = torch.from_numpy(np.concatenate([r.pixels for r in batch if r.pixels is not None]))
    maps = predictor.maps(pixels)
    if maps.is_cuda:
        torch.cuda.synchronize()
    per_frame = (time.perf_counter() - t0) * 1e3 / len(batch)
    for r in batch:
        r.batch = len(batch)
        r.times["inference"] = per_frame
    return Batch(batch, maps, len(batch[0].views))


@dataclass(frozen=True, slots=True)
class DetectorSpec:
    """What a :class:`Detector` is built from (plain values: it travels to worker processes)."""

    checkpoint: Path | None = None  #: None: the shipped demo model
    device: str = "auto"
    precision: Precision | None = None
    engine: Engine = Engine.FUSED
    ranking: RankingConfig = field(default_factory=RankingConfig)
    max_opening_px: float | None = None
    threads: int | None = None  #: intra-op threads of the forward pass (None: torch's default)
    tta: int | None = None  #: test-time transforms ranked together (1: the single pass); None: the model's
    batch_size: int | None = None  #: the batch ``--engine auto`` measures at (None: the device's default)
    hypotheses: int | None = None  #: a quality-map model's peaks per frame (None: its own)
    #: batches through the network at once (OpenVINO's streams); None: 2 for OpenVINO on 2+ threads
    in_flight: int | None = None

    @staticmethod
    def of(config: RunConfig) -> DetectorSpec:
        return DetectorSpec(
            config.checkpoint,
            config.device,
            config.precision,
            config.engine,
            config.ranking,
            config.max_opening_px,
            tta=config.tta,
            batch_size=config.batch_size,
            hypotheses=config.hypotheses,
            in_flight=config.in_flight,
        )


class Detector:
    """A checkpoint made ready once: the network in its inference engine on its device, the
    preprocessing and the ranking configuration from the checkpoint's typed provenance. Reused for
    every recording of a run, a worker process or a Ray actor."""

    def __init__(self, spec: DetectorSpec) -> None:
        from graspbag.model.checkpoint import is_quality_map_model, load_model
        from graspbag.model.shipped import demo_checkpoint, label_of

        if spec.threads is not None:
            torch.set_num_threads(spec.threads)
        self.spec = spec
        self.path = spec.checkpoint or demo_checkpoint()
        self.device = resolve_device(spec.device)
        self.ckpt = load_model(self.path)
        #: an ONNX model of the GG-CNN / GR-ConvNet convention (graspbag.model.graspmaps), not ours
        self.quality_maps = is_quality_map_model(self.ckpt)
        if self.quality_maps and spec.device == "auto":
            self.device = torch.device("cpu")  # onnxruntime and OpenVINO run it on the CPU here
        if self.quality_maps:
            self.ckpt = self.ckpt.with_peaks(spec.hypotheses)
        elif spec.hypotheses is not None:
            raise ConfigError(
                "--hypotheses sets a quality-map (ONNX) model's peaks per frame; a graspbag model has one "
                "hypothesis per head (and --tta multiplies them)"
            )
        self.ranking = self.ckpt.ranking(spec.ranking, spec.max_opening_px)  # the model's maps and gate
        #: the inference: N test-time transforms per frame, their M x N hypotheses ranked together
        self.tta = check_tta(self.ckpt.trained_with.tta if spec.tta is None else spec.tta)
        #: frames per forward pass (the network takes ``batch_size * tta`` inputs)
        self.batch_size = spec.batch_size or default_batch_size(self.device, self.tta)
        engine = spec.engine
        self.engine_choice: Choice | None = None  #: how ``--engine auto`` chose, when it did
        if self.quality_maps:
            engine, precision = self._onnx_engine(engine, spec.precision)
        elif engine is Engine.AUTO:
            streams, _ = self._in_flight(Engine.OPENVINO)  # OpenVINO timed as this run would use it
            inputs = self.batch_size * self.tta  # timed on the passes this run makes
            self.engine_choice = choose(
                self.ckpt, self.device, spec.precision, inputs, self.ckpt.config.input_px, streams
            )
            engine, precision = Engine(self.engine_choice.engine), Precision(self.engine_choice.precision)
        elif spec.precision is not None:
            precision = spec.precision
        elif engine is Engine.ONNXRUNTIME:  # the exported graph is fp32
            precision = Precision.FP32
        else:
            precision = default_precision(self.device)
        self.in_flight, self.in_flight_why = self._in_flight(Engine(engine))
        network = self.ckpt.build_for(precision, engine, streams=self.in_flight)  # streams: OpenVINO's
        self.predictor = Predictor(network, self.device, precision, self.ranking, engine=engine)
        self.pre = self.ckpt.preprocess()  #: the crop and sizes of training
        self.label = label_of(self.path, self.ckpt.provenance)
        if not self.quality_maps:
            self.predictor.rank(np.zeros((1, 1, 2, 2), np.float32))  # the kernels' library loads now

    def _in_flight(self, engine: Engine) -> tuple[int, str]:
        threads = self.spec.threads or torch.get_num_threads()
        explicit = self.spec.engine is not Engine.AUTO
        usable = engine is Engine.OPENVINO and not self.quality_maps and self.device.type == "cpu"
        return batches_in_flight(engine, usable, self.spec.in_flight, threads, explicit)

    def _onnx_engine(self, engine: Engine, precision: Precision | None) -> tuple[Engine, Precision]:
        """A quality-map ONNX's engine (:func:`graspbag.model.autoengine.choose_engine`) and precision."""
        from graspbag.model.autoengine import choose_engine

        own = self.ckpt.check_precision(precision)  # the graph's own: int8 when it is quantised
        choice = choose_engine(self.ckpt, engine.value, self.device, self.batch_size * self.tta)
        if engine.value not in ("onnxruntime", "openvino"):
            self.engine_choice = choice
        return Engine(choice.engine), own

    @property
    def pooling(self) -> str:
        """How the test-time views are pooled (:attr:`RunSummary.tta_pooling`)."""
        if self.tta == 1:
            return ""
        return "maps averaged" if self.predictor.averages_views else "ranked together"

    def model_record(self) -> dict[str, object]:
        """What kind of model the run used, and (a quality-map model) its contract."""
        if self.quality_maps:
            return {"family": "quality-maps", "contract": self.ckpt.contract.as_dict()}
        return {"family": "graspbag"}


def batches_in_flight(
    engine: Engine, usable: bool, asked: int | None, threads: int, explicit: bool = True
) -> tuple[int, str]:
    """How many batches go through the network at once, and why. OpenVINO (``usable``: graspbag's
    network on the CPU) runs two on two or more threads by default, each on its own stream with the
    threads shared out: a CPU stage then takes time from one stream's thread, where one batch on every
    thread waits at each layer for the thread the stage slowed. The other engines run one at a time;
    more asked of one named explicitly is a usage error (``auto``'s choice falls back to one)."""
    if asked is not None and asked < 1:
        raise ConfigError(f"--in-flight must be at least 1, got {asked}")
    if not usable:
        if asked not in (None, 1) and explicit:
            raise ConfigError(
                f"--in-flight {asked}: the {engine.value} engine runs one batch at a time; batches in "
                "flight are OpenVINO's streams, for graspbag's own networks (--engine openvino)"
            )
        return 1, f"the {engine.value} engine runs one batch at a time"
    if asked is not None:
        return asked, "--in-flight"
    if threads < 2:
        return 1, "OpenVINO on one thread: one stream"
    return 2, f"OpenVINO on {threads} threads: two streams, so the CPU stages slow one, not both"


def inference_record(detector: Detector) -> dict[str, object]:
    """How a run infers, for its metadata and summary: the transforms, and how they are pooled."""
    n = detector.tta
    pooling = {
        "": "none: the single pass",
        "ranked together": "the M x N mapped-back hypotheses ranked together",
        "maps averaged": "the views' maps mapped back and averaged (angles turned with them), then its peaks",
    }[detector.pooling]
    return {
        "tta": n,
        "transforms": list(TTA_TRANSFORMS[:n]),
        "pooling": pooling,
        "from": "the command line" if detector.spec.tta is not None else "the model",
    }
