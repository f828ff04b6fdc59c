"""What a comparison counts: top-1 agreement and flips per topic (:class:`Tally`), the frames that
disagree, metadata differences, and the gates a CI job sets on them."""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graspbag.core.grasp import Grasp, angle_difference
from graspbag.core.metric import MetricConfig, polygon_iou
from graspbag.errors import ConfigError
from graspbag.review.compare.sides import RUN_KEYS


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def metadata_diff(
    base: dict[str, Any], new: dict[str, Any], only_shared: bool = False
) -> dict[str, list[Any]]:
    """Run metadata keys whose values differ (``only_shared``: keys both sides have, for a baseline,
    which keeps only some)."""
    a = _flatten({k: base[k] for k in RUN_KEYS if k in base})
    b = _flatten({k: new[k] for k in RUN_KEYS if k in new})
    keys = set(a) & set(b) if only_shared else set(a) | set(b)
    return {k: [a.get(k), b.get(k)] for k in sorted(keys) if a.get(k) != b.get(k)}


def match(a: Grasp, b: Grasp, metric: MetricConfig) -> tuple[bool, float, float]:
    d = math.degrees(angle_difference(a.theta_rad, b.theta_rad))
    # A cheap test first: rectangles whose centres are further apart than their sizes cannot overlap.
    reach = (math.hypot(a.w_px, a.h_px) + math.hypot(b.w_px, b.h_px)) / 2
    if math.hypot(a.x_px - b.x_px, a.y_px - b.y_px) >= reach:
        return False, 0.0, d
    iou = polygon_iou(a.corners(), b.corners())
    return iou > metric.iou_threshold and d <= metric.angle_threshold_deg + 1e-9, iou, d


@dataclass(slots=True)
class Tally:
    """The comparison of one group of frames (all, one recording, one topic)."""

    base_frames: int = 0
    new_frames: int = 0
    paired: int = 0
    agree: int = 0
    both_grasp: int = 0
    both_none: int = 0
    ious: list[float] = field(default_factory=list)
    angles: list[float] = field(default_factory=list)
    shifts: list[float] = field(default_factory=list)
    lost: Counter[str] = field(default_factory=Counter)  #: grasp → no grasp, by NEW's reason
    gained: Counter[str] = field(default_factory=Counter)  #: no grasp → grasp, by BASE's reason
    valid_base: list[int] = field(default_factory=list)
    valid_new: list[int] = field(default_factory=list)
    matched_hypotheses: int = 0
    rank_changes: int = 0
    latency_base: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    latency_new: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))

    @property
    def only_base(self) -> int:
        return self.base_frames - self.paired

    @property
    def only_new(self) -> int:
        return self.new_frames - self.paired

    @property
    def agreement(self) -> float:
        """Agreeing frames over every BASE frame (a frame missing from NEW disagrees)."""
        return self.agree / self.base_frames if self.base_frames else 1.0

    @property
    def flips(self) -> int:
        return sum(self.lost.values()) + sum(self.gained.values())

    def report(self) -> dict[str, Any]:
        def pct(values: list[float], q: float) -> float | None:
            return round(float(np.percentile(values, q)), 4) if values else None

        def stages(times: dict[str, list[float]]) -> dict[str, dict[str, float | None]]:
            return {s: {"p50": pct(v, 50), "p95": pct(v, 95)} for s, v in sorted(times.items())}

        lat_b, lat_n = stages(self.latency_base), stages(self.latency_new)
        ratio = {
            s: round(lat_n[s]["p50"] / lat_b[s]["p50"], 3)  # type: ignore[operator]
            for s in lat_b
            if s in lat_n and lat_b[s]["p50"] and lat_n[s]["p50"] is not None
        }
        return {
            "frames": {
                "base": self.base_frames,
                "new": self.new_frames,
                "paired": self.paired,
                "only_in_base": self.only_base,
                "only_in_new": self.only_new,
            },
            "top1_agreement": round(self.agreement, 4),
            "top1_agree": self.agree,
            "both_grasp": self.both_grasp,
            "both_no_grasp": self.both_none,
            "iou": {
                "mean": round(float(np.mean(self.ious)), 4) if self.ious else None,
                "p5": pct(self.ious, 5),
            },
            "angle_deg": {"median": pct(self.angles, 50), "p95": pct(self.angles, 95)},
            "centre_shift_px": {"median": pct(self.shifts, 50), "p95": pct(self.shifts, 95)},
            "flips": {
                "grasp_to_no_grasp": dict(self.lost),
                "no_grasp_to_grasp": dict(self.gained),
                "total": self.flips,
            },
            "hypotheses": {
                "valid_per_frame": {
                    "base": round(float(np.mean(self.valid_base)), 3) if self.valid_base else None,
                    "new": round(float(np.mean(self.valid_new)), 3) if self.valid_new else None,
                },
                "matched": self.matched_hypotheses,
                "rank_changed": self.rank_changes,
            },
            "latency_ms": {"base": lat_b, "new": lat_n, "p50_ratio": ratio},
        }


@dataclass(slots=True)
class Disagreement:
    recording: str
    topic: str
    stamp_ns: int
    kind: str  #: "moved", "lost", "gained", "missing"
    base: Grasp | None
    new: Grasp | None
    iou: float
    detail: str


@dataclass(slots=True)
class LabelledPairs:
    """Both sides against the ground truth their recordings carry: top-1 right on each side, over the
    frames each has labelled, and the paired frames one got right and the other did not."""

    base: list[int] = field(default_factory=lambda: [0, 0])  #: [right, labelled]
    new: list[int] = field(default_factory=lambda: [0, 0])
    only_base: int = 0
    only_new: int = 0

    def add(self, b: bool | None, n: bool | None) -> None:
        for side, verdict in ((self.base, b), (self.new, n)):
            if verdict is not None:
                side[0] += verdict
                side[1] += 1
        if b is not None and n is not None:
            self.only_base += b and not n
            self.only_new += n and not b

    def report(self) -> dict[str, Any]:
        def side(counts: list[int]) -> dict[str, Any]:
            out: dict[str, Any] = {"labelled_frames": counts[1], "top1_correct": counts[0]}
            if counts[1]:
                out["top1"] = round(counts[0] / counts[1], 4)
            return out

        return {
            "base": side(self.base),
            "new": side(self.new),
            "right_only_in_base": self.only_base,
            "right_only_in_new": self.only_new,
        }


@dataclass(slots=True)
class Comparison:
    overall: Tally
    recordings: dict[str, Tally]
    topics: dict[str, Tally]
    disagreements: list[Disagreement]
    metadata: dict[str, dict[str, list[Any]]]  #: recording → key → [base, new]
    fps: dict[str, float | None]
    seconds: dict[str, float]
    accuracy: LabelledPairs = field(default_factory=lambda: LabelledPairs())

    def as_dict(self) -> dict[str, Any]:
        return {
            "overall": self.overall.report(),
            "accuracy": self.accuracy.report(),
            "recordings": {k: t.report() for k, t in sorted(self.recordings.items())},
            "topics": {k: t.report() for k, t in sorted(self.topics.items())},
            "metadata_differences": self.metadata,
            "frames_per_s": self.fps,
            "disagreements": [
                {
                    "recording": d.recording,
                    "topic": d.topic,
                    "stamp_ns": d.stamp_ns,
                    "kind": d.kind,
                    "iou": round(d.iou, 4),
                    "detail": d.detail,
                }
                for d in self.disagreements
            ],
            "seconds": self.seconds,
        }


@dataclass(frozen=True, slots=True)
class Gates:
    min_agreement: float | None = None
    max_flips: int | None = None
    max_slowdown: float | None = None  #: NEW / BASE p50 of the whole frame (``total`` stage)

    def __post_init__(self) -> None:
        if self.min_agreement is not None and not 0 <= self.min_agreement <= 1:
            raise ConfigError(f"--min-agreement must be in [0, 1], got {self.min_agreement}")
        if self.max_flips is not None and self.max_flips < 0:
            raise ConfigError(f"--max-flips must be >= 0, got {self.max_flips}")
        if self.max_slowdown is not None and self.max_slowdown <= 0:
            raise ConfigError(f"--max-slowdown must be > 0, got {self.max_slowdown}")

    def failures(self, c: Comparison) -> list[str]:
        out = []
        t = c.overall
        if self.min_agreement is not None and t.agreement < self.min_agreement:
            out.append(
                f"--min-agreement {self.min_agreement}: top-1 agreement is {t.agreement:.4f} "
                f"({t.agree} of {t.base_frames} BASE frames; {t.only_base} missing from NEW)"
            )
        if self.max_flips is not None and t.flips > self.max_flips:
            out.append(
                f"--max-flips {self.max_flips}: {t.flips} validity flips ({dict(t.lost)} lost, {dict(t.gained)} gained)"
            )
        if self.max_slowdown is not None:
            ratio = t.report()["latency_ms"]["p50_ratio"].get("total")
            if ratio is None:
                out.append(
                    f"--max-slowdown {self.max_slowdown}: no per-frame latency on both sides (a baseline has none)"
                )
            elif ratio > self.max_slowdown:
                out.append(
                    f"--max-slowdown {self.max_slowdown}: the whole frame's p50 is {ratio:.3f}x BASE's"
                )
        return out
