"""What a run is told (:class:`RunConfig`, checked on construction) and what it reports
(:class:`RunSummary`), with the renderings the CLI prints."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graspbag.core.ranking import RankingConfig
from graspbag.errors import ConfigError
from graspbag.io.choices import Compression, Copy, Heatmaps, choice
from graspbag.model.config import Precision
from graspbag.model.inference import TTA_TRANSFORMS, Engine
from graspbag.run.status import Status

MAX_INFLIGHT_BYTES = 512 * 2**20  #: default bound on the frames held between the stages
TTA_COUNT = len(TTA_TRANSFORMS)  #: the most test-time transforms a frame can have


@dataclass(frozen=True, slots=True)
class RunConfig:
    input: Path
    output: Path
    checkpoint: Path | None = None  #: None: the shipped demo weights
    topics: tuple[str, ...] = ()  #: empty: every image topic
    #: None: :func:`~graspbag.model.inference.default_batch_size` of the device
    batch_size: int | None = None
    device: str = "auto"
    #: None: :func:`~graspbag.model.precision.default_precision` of the device
    precision: Precision | None = None
    roi: tuple[int, int, int] | None = None  #: square crop (x0, y0, side) in image pixels
    copy: Copy = Copy.IMAGES  #: the input topics copied into the output (``--copy``)
    start_ns: int | None = None
    end_ns: int | None = None
    force: bool = False
    engine: Engine = Engine.FUSED  #: how the forward pass runs (:class:`~graspbag.model.inference.Engine`)
    ranking: RankingConfig = field(default_factory=RankingConfig)
    max_inflight_bytes: int = MAX_INFLIGHT_BYTES
    #: the too-wide gate (pixels at the training crop's scale); None: the checkpoint's
    max_opening_px: float | None = None
    heatmaps: Heatmaps = Heatmaps.ALL
    #: JPEG frames decoded at their full size even where the network's crop needs fewer pixels (the
    #: default decodes those at 1/2, 1/4 or 1/8: :meth:`PreprocessConfig.decode_scale`)
    full_decode: bool = False
    #: hypotheses labelled on the annotations topic, top-ranked first (the rest drawn thin, unlabelled;
    #: every one stays on the hypotheses topic); 0: no labels
    labels: int = 3
    compression: Compression = Compression.LZ4  #: the output is mostly JPEG bytes: lz4 is the cheap one
    io_threads: int | None = None  #: threads building the output messages; None: the cores the network leaves
    #: test-time transforms per frame, their M x N hypotheses ranked together (1: the single pass);
    #: None: the inference the model carries (``graspbag models``)
    tta: int | None = None
    #: a quality-map model's hypotheses per frame, its strongest peaks (None: the model's, 5)
    hypotheses: int | None = None
    #: batches through the network at once (OpenVINO's streams; None: 2 for OpenVINO on 2+ threads)
    in_flight: int | None = None
    #: the depth image topic paired with the colour frames by stamp, for models that see depth
    depth_topic: str | None = None
    depth_tolerance_ns: int = 20_000_000  #: the furthest a depth stamp may be from its colour frame's

    def __post_init__(self) -> None:
        if str(self.output) in ("", "."):
            raise ConfigError("the output path is empty; name an output file with -o")
        if self.batch_size is not None and self.batch_size < 1:
            raise ConfigError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.roi is not None:
            x0, y0, side = self.roi
            if side < 2 or x0 < 0 or y0 < 0:
                raise ConfigError(f"--roi {x0},{y0},{side}: X0 and Y0 must be >= 0 and SIDE >= 2 pixels")
        for name, value in (("--start", self.start_ns), ("--end", self.end_ns)):
            if value is not None and not 0 <= value < 2**63:
                raise ConfigError(f"{name} is outside the range of recording times (0 .. 2**63 ns)")
        if self.start_ns is not None and self.end_ns is not None and self.start_ns >= self.end_ns:
            raise ConfigError(f"--start ({self.start_ns} ns) must be before --end ({self.end_ns} ns)")
        if self.max_inflight_bytes < 1:
            raise ConfigError("the in-flight byte budget must be positive")
        object.__setattr__(self, "heatmaps", choice(Heatmaps, self.heatmaps, "--heatmaps"))
        object.__setattr__(self, "copy", choice(Copy, self.copy, "--copy"))
        object.__setattr__(self, "compression", choice(Compression, self.compression, "--compression"))
        if self.tta is not None and not 1 <= self.tta <= TTA_COUNT:
            raise ConfigError(f"--tta must be 1..{TTA_COUNT}, got {self.tta}")
        if self.labels < 0:
            raise ConfigError(f"--labels must be >= 0, got {self.labels}")
        if self.hypotheses is not None and self.hypotheses < 1:
            raise ConfigError(f"--hypotheses must be >= 1, got {self.hypotheses}")
        if self.depth_tolerance_ns < 0:
            raise ConfigError("--depth-tolerance must be >= 0")
        if self.io_threads is not None and self.io_threads < 1:
            raise ConfigError(f"--io-threads must be >= 1, got {self.io_threads}")

    @property
    def copy_input(self) -> bool:
        """Whether the input images (and their labels) are copied."""
        return self.copy is not Copy.NONE


@dataclass(slots=True)
class RunSummary:
    frames_in: int = 0
    frames_ok: int = 0
    frames_failed: int = 0
    complete: bool = False
    status: str = Status.OK.value
    wall_s: float = 0.0
    fps: float = 0.0
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    per_topic: dict[str, dict[str, int]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)  #: the first few, one line each
    stopped: str | None = None  #: where a damaged input stopped being readable
    damage: list[dict[str, Any]] = field(default_factory=list)  #: stretches of the input skipped as damaged
    output: str = ""  #: the file written; empty when none was (aborted, or cancelled before it existed)
    device: str = ""
    precision: str = ""
    tta: int = 1  #: test-time transforms per frame (1: the single pass)
    #: how the views are pooled: "ranked together" (every view's hypotheses), "maps averaged" (a
    #: quality-map model's views averaged, then its peaks); empty for the single pass
    tta_pooling: str = ""
    refit_no_grasp: bool = False  #: frames whose every hypothesis decoded to no grasp fitted again locally
    in_flight: int = 1  #: batches through the network at once (OpenVINO's streams)
    engine_choice: dict[str, Any] | None = None  #: ``--engine auto``: the engine it chose, and why
    #: over the frames the recording labels (graspbag.io.labels): counts, and top-1 / lower / upper
    accuracy: dict[str, Any] = field(default_factory=dict)
    accuracy_per_topic: dict[str, dict[str, Any]] = field(default_factory=dict)
    label_topics: list[str] = field(default_factory=list)
    copied_topics: list[str] = field(default_factory=list)  #: ``--copy all``: the other topics copied
    label_problems: dict[str, Any] = field(default_factory=dict)  #: what was wrong with the labels
    image_sizes: dict[str, list[int]] = field(default_factory=dict)  #: (w, h) of each topic's first frame
    warnings: list[str] = field(default_factory=list)
    inflight_peak_bytes: int = 0  #: the most frame memory held between the stages at once
    cpu_ms_per_frame: dict[str, float] = field(default_factory=dict)  #: thread CPU time outside the network
    live: dict[str, Any] = field(
        default_factory=dict
    )  #: ``--live``: the address and the clients that watched
    depth: dict[str, Any] = field(default_factory=dict)  #: ``--depth-topic``: messages, frames paired and not

    @property
    def exit_code(self) -> int:
        return int(Status(self.status).exit_code)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__slots__}


def percentile_table(summary: RunSummary) -> list[str]:
    rows = [f"{'stage':<11}{'p50 ms':>10}{'p95 ms':>10}{'p99 ms':>10}"]
    for stage, v in summary.latency_ms.items():
        rows.append(f"{stage:<11}{v['p50']:>10.2f}{v['p95']:>10.2f}{v['p99']:>10.2f}")
    return rows


def finite_seconds_to_ns(seconds: float, name: str) -> int:
    """``--start``/``--end`` seconds → ns, refusing NaN, infinities and times no recording has."""
    if not math.isfinite(seconds) or not 0 <= seconds < 2**63 / 1e9:
        raise ConfigError(f"{name} {seconds!r} is not a time in seconds since the epoch (0 .. 9.2e9)")
    return round(seconds * 1e9)
