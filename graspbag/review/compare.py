"""``graspbag compare``: two runs over the same recordings, frame by frame — what changed, and gates.

Inputs are ``graspbag run`` outputs (two files, or two directories whose ``*.graspbag.mcap`` files are
paired by relative path) or, on the BASE side, a baseline JSON from ``graspbag baseline``. Frames are
paired by (source topic, image stamp). For each pair:

- **top-1 agreement**: both top-ranked hypotheses are grasps that match under the rectangle metric
  (IoU > 0.25 and angle difference <= 30 degrees: :func:`graspbag.core.metric.match_grasp`, the code of
  evaluation), or both are "no grasp"; the agreement is over every BASE frame, so a frame missing
  from NEW counts against it;
- for pairs with two grasps: IoU, angle difference and centre shift;
- validity flips (grasp → no grasp, no grasp → grasp) with the "no grasp" reasons;
- hypotheses: how many are valid per frame, and rank changes of the hypotheses that match;
- latency per stage (from ``/graspbag/latency``), and what differs in the run metadata.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from graspbag.core.grasp import Grasp, angle_difference
from graspbag.core.metric import MetricConfig, polygon_iou
from graspbag.errors import ConfigError, RecordingError
from graspbag.io.files import write_atomic
from graspbag.io.recordings import short

BASELINE_FORMAT = "graspbag-baseline 1"
Key = tuple[str, int]  #: (source topic, image stamp ns)
#: run metadata worth naming when it differs (nested keys flattened with dots)
RUN_KEYS = (
    "graspbag_version",
    "checkpoint_sha256",
    "model_config",
    "ranking",
    "preprocess",
    "precision",
    "device",
    "engine",
    "batch_size",
    "model_label",
)


@dataclass(frozen=True, slots=True)
class Hyp:
    rank: int
    grasp: Grasp | None
    reason: str | None


@dataclass(slots=True)
class Frame:
    """One frame of one side: the top-1 grasp (None: "no grasp", with its reason), how many
    hypotheses were valid, all of them best first (a baseline keeps only the top), stage times."""

    top: Grasp | None
    reason: str
    n_valid: int
    hyps: list[Hyp] = field(default_factory=list)
    latency_ms: dict[str, float] = field(default_factory=dict)

    @staticmethod
    def of(hyps: list[Hyp]) -> Frame:
        top = hyps[0].grasp if hyps else None
        reason = (hyps[0].reason or "no grasp") if hyps else "no hypotheses"
        return Frame(top, reason if top is None else "", sum(h.grasp is not None for h in hyps), hyps)


@dataclass(slots=True)
class Side:
    """Everything compare needs of one run: frames by (topic, stamp), metadata, summary."""

    path: Path
    frames: dict[Key, Frame]
    run: dict[str, Any]
    summary: dict[str, Any]
    recording: str = ""  #: relative path within a fleet directory ("" for a single file)
    baseline: bool = False  #: read from a baseline JSON (no latency, only the metadata it keeps)


def _grasp(record: dict[str, Any] | None) -> Grasp | None:
    if not record:
        return None
    return Grasp(record["x_px"], record["y_px"], record["theta_rad"], record["h_px"], record["w_px"])


def _loads(value: str) -> Any:
    try:
        return json.loads(value)
    except (ValueError, TypeError):
        return value


def read_output(path: Path, recording: str = "") -> Side:
    """A ``graspbag run`` output's hypotheses, latency and metadata."""
    from graspbag.io.outputs import HYPOTHESES, LATENCY, records, run_metadata

    meta = run_metadata(path)
    if "graspbag.run" not in meta:
        raise RecordingError(
            f"{path}: no graspbag.run metadata; compare reads outputs of graspbag run (or a baseline JSON)"
        )
    run = {k: _loads(v) for k, v in meta["graspbag.run"].items()}
    summary = {k: _loads(v) for k, v in meta.get("graspbag.summary", {}).items()}
    frames: dict[Key, Frame] = {}
    latency: dict[Key, dict[str, float]] = {}
    for _, _, r in records(path, LATENCY):
        latency[(r["source_topic"], int(r["stamp_ns"]))] = {
            k[:-3]: float(v) for k, v in r.items() if k.endswith("_ms")
        }
    for _, _, r in records(path, HYPOTHESES):
        hyps = [
            Hyp(int(h["rank"]), _grasp(h.get("grasp")) if h["valid"] else None, h.get("reason"))
            for h in r["hypotheses"]
        ]
        frames[(r["source_topic"], int(r["stamp_ns"]))] = Frame.of(hyps)
    for key, times in latency.items():
        if key in frames:
            frames[key].latency_ms = times
    return Side(path, frames, run, summary, recording)


def read_baseline(path: Path) -> list[Side]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise RecordingError(f"{path}: not a readable baseline JSON ({err})") from err
    if not isinstance(doc, dict) or doc.get("format") != BASELINE_FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise RecordingError(
            f"{path}: not a graspbag baseline (format {found!r}, expected {BASELINE_FORMAT!r})"
        )
    recordings = doc.get("recordings")
    if not isinstance(recordings, list) or not all(isinstance(r, dict) for r in recordings):
        raise RecordingError(f"{path}: a baseline's 'recordings' is a list of objects")
    sides = []
    for rec in recordings:
        topics = rec.get("topics")
        if not isinstance(topics, dict):
            raise RecordingError(f"{path}: recording {rec.get('recording', '')!r} has no 'topics' object")
        frames: dict[Key, Frame] = {}
        for topic, rows in topics.items():
            for i, row in enumerate(rows if isinstance(rows, list) else [rows]):
                stamp, frame = _baseline_frame(row, f"{path}: topic {short(topic, 80)} row {i}")
                frames[(topic, stamp)] = frame
        run = rec.get("run", {})
        sides.append(
            Side(
                path,
                frames,
                run if isinstance(run, dict) else {},
                {},
                str(rec.get("recording", "")),
                baseline=True,
            )
        )
    return sides


def _baseline_frame(row: Any, where: str) -> tuple[int, Frame]:
    """One row of a baseline: ``[stamp, valid, reason]`` or ``[stamp, valid, x, y, theta, h, w]``."""
    try:
        stamp, valid, *rest = row
        if len(rest) == 1:
            return int(stamp), Frame(None, str(rest[0]), int(valid))
        if len(rest) != 5:
            raise ValueError(f"{len(rest) + 2} values")
        return int(stamp), Frame(Grasp(*map(float, rest)), "", int(valid))
    except (TypeError, ValueError, OverflowError) as err:
        raise RecordingError(
            f"{where}: not a baseline row ([stamp, valid, reason] or [stamp, valid, x, y, theta, h, w]): {err}"
        ) from err


def baseline_of(outputs: Sequence[Side]) -> dict[str, Any]:
    """The committed form of one or more outputs: per topic, one row per frame in stamp order,
    ``[stamp_ns, valid, x_px, y_px, theta_rad, h_px, w_px]`` for a top-1 grasp (0.01 px, 1e-4 rad) or
    ``[stamp_ns, valid, reason]`` for "no grasp"; ``valid`` counts the valid hypotheses."""
    recordings = []
    for side in outputs:
        topics: dict[str, list[list[Any]]] = defaultdict(list)
        for (topic, stamp), f in sorted(side.frames.items()):
            g = f.top
            row: list[Any] = [stamp, f.n_valid]
            if g is None:
                row.append(f.reason)
            else:
                row += [
                    round(g.x_px, 2),
                    round(g.y_px, 2),
                    round(g.theta_rad, 4),
                    round(g.h_px, 2),
                    round(g.w_px, 2),
                ]
            topics[topic].append(row)
        run = {k: side.run[k] for k in RUN_KEYS if k in side.run and k != "device"}
        recordings.append({"recording": side.recording, "run": run, "topics": dict(topics)})
    return {"format": BASELINE_FORMAT, "recordings": recordings}


def dump_baseline(doc: dict[str, Any]) -> str:
    """Sorted, stable JSON with one frame per line: small, and a changed frame is a one-line diff."""
    parts = ["{", f' "format": {json.dumps(doc["format"])},', ' "recordings": [']
    for i, rec in enumerate(doc["recordings"]):
        parts.append("  {")
        parts.append(f'   "recording": {json.dumps(rec["recording"])},')
        parts.append(f'   "run": {json.dumps(rec["run"], sort_keys=True)},')
        parts.append('   "topics": {')
        topics = sorted(rec["topics"].items())
        for k, (topic, rows) in enumerate(topics):
            parts.append(f"    {json.dumps(topic)}: [")
            parts += [
                f"     {json.dumps(r)}" + ("," if m + 1 < len(rows) else "") for m, r in enumerate(rows)
            ]
            parts.append("    ]" + ("," if k + 1 < len(topics) else ""))
        parts.append("   }")
        parts.append("  }" + ("," if i + 1 < len(doc["recordings"]) else ""))
    parts += [" ]", "}"]
    return "\n".join(parts) + "\n"


def load_sides(path: Path) -> list[Side]:
    """A baseline JSON, one output file, or a directory of outputs (paired by relative path)."""
    if path.is_dir():
        files = sorted(path.rglob("*.graspbag.mcap"))
        if not files:
            raise RecordingError(f"{path}: no *.graspbag.mcap outputs in this directory")
        return [read_output(f, str(f.relative_to(path))) for f in files]
    if path.suffix == ".json":
        return read_baseline(path)
    return [read_output(path)]


# --- the comparison --------------------------------------------------------------------------------------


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


def _match(a: Grasp, b: Grasp, metric: MetricConfig) -> tuple[bool, float, float]:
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
class Comparison:
    overall: Tally
    recordings: dict[str, Tally]
    topics: dict[str, Tally]
    disagreements: list[Disagreement]
    metadata: dict[str, dict[str, list[Any]]]  #: recording → key → [base, new]
    fps: dict[str, float | None]
    seconds: dict[str, float]

    def as_dict(self) -> dict[str, Any]:
        return {
            "overall": self.overall.report(),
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


def _compare_pair(
    key: Key,
    b: Frame | None,
    n: Frame | None,
    rec: str,
    tallies: Iterable[Tally],
    out: list[Disagreement],
    metric: MetricConfig,
) -> None:
    tallies = list(tallies)
    for t in tallies:
        t.base_frames += b is not None
        t.new_frames += n is not None
    topic, stamp = key
    if b is None or n is None:
        if b is not None:
            out.append(Disagreement(rec, topic, stamp, "missing", b.top, None, 0.0, "frame not in NEW"))
        return
    gb, gn = b.top, n.top
    agree, iou, d_angle, detail, kind = False, 0.0, 0.0, "", ""
    if gb is not None and gn is not None:
        agree, iou, d_angle = _match(gb, gn, metric)
        shift = math.hypot(gb.x_px - gn.x_px, gb.y_px - gn.y_px)
        kind, detail = "moved", f"IoU {iou:.2f}, angle {d_angle:.1f} deg, centre {shift:.1f} px"
    elif gb is None and gn is None:
        agree = True
    elif gb is not None:
        kind, detail = "lost", f"grasp -> no grasp ({n.reason})"
    else:
        kind, detail = "gained", f"no grasp ({b.reason}) -> grasp"
    matched, changed = 0, 0
    for hb in b.hyps:
        if hb.grasp is None:
            continue
        for hn in n.hyps:
            if hn.grasp is not None and _match(hb.grasp, hn.grasp, metric)[0]:
                matched += 1
                changed += hb.rank != hn.rank
                break
    for t in tallies:
        t.paired += 1
        t.agree += agree
        t.valid_base.append(b.n_valid)
        t.valid_new.append(n.n_valid)
        t.matched_hypotheses += matched
        t.rank_changes += changed
        for stage, ms in b.latency_ms.items():
            t.latency_base[stage].append(ms)
        for stage, ms in n.latency_ms.items():
            t.latency_new[stage].append(ms)
        if gb is not None and gn is not None:
            t.both_grasp += 1
            t.ious.append(iou)
            t.angles.append(d_angle)
            t.shifts.append(math.hypot(gb.x_px - gn.x_px, gb.y_px - gn.y_px))
        elif gb is None and gn is None:
            t.both_none += 1
        elif gb is not None:
            t.lost[n.reason] += 1
        else:
            t.gained[b.reason] += 1
    if not agree:
        out.append(Disagreement(rec, topic, stamp, kind, gb, gn, iou, detail))


def pair_sides(base: list[Side], new: list[Side]) -> list[tuple[str, Side | None, Side | None]]:
    """Recordings paired by relative path (single files pair with each other whatever their names)."""
    if len(base) == 1 and len(new) == 1:
        return [(new[0].recording or base[0].recording or new[0].path.name, base[0], new[0])]
    by_b = {s.recording: s for s in base}
    by_n = {s.recording: s for s in new}
    return [(k, by_b.get(k), by_n.get(k)) for k in sorted(set(by_b) | set(by_n))]


def compare(base: list[Side], new: list[Side], metric: MetricConfig = MetricConfig()) -> Comparison:
    t0 = time.perf_counter()
    overall = Tally()
    recordings: dict[str, Tally] = {}
    topics: dict[str, Tally] = defaultdict(Tally)
    disagreements: list[Disagreement] = []
    metadata: dict[str, dict[str, list[Any]]] = {}
    fps: dict[str, float | None] = {"base": None, "new": None}
    for rec, b, n in pair_sides(base, new):
        tally = recordings[rec] = Tally()
        bf = b.frames if b else {}
        nf = n.frames if n else {}
        for key in sorted(set(bf) | set(nf)):
            _compare_pair(
                key, bf.get(key), nf.get(key), rec, (overall, tally, topics[key[0]]), disagreements, metric
            )
        if b is not None and n is not None:
            diff = metadata_diff(b.run, n.run, only_shared=b.baseline or n.baseline)
            if diff:
                metadata[rec] = diff
    for name, sides in (("base", base), ("new", new)):
        values = [float(s.summary["fps"]) for s in sides if isinstance(s.summary.get("fps"), (int, float))]
        fps[name] = round(float(np.mean(values)), 2) if values else None
    # The worst first: lost and gained grasps, then moved ones by IoU, then missing frames.
    order = {"lost": 0, "gained": 0, "moved": 1, "missing": 2}
    disagreements.sort(key=lambda d: (order[d.kind], d.iou, d.recording, d.topic, d.stamp_ns))
    return Comparison(
        overall,
        recordings,
        dict(topics),
        disagreements,
        metadata,
        fps,
        {"compare": round(time.perf_counter() - t0, 4)},
    )


# --- gates -----------------------------------------------------------------------------------------------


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


# --- reports ---------------------------------------------------------------------------------------------


def markdown(c: Comparison, strip: str | None = None) -> str:
    r = c.overall.report()
    lines = [
        "# graspbag compare",
        "",
        f"- frames: {r['frames']['paired']} paired, {r['frames']['only_in_base']} only in BASE, {r['frames']['only_in_new']} only in NEW",
        f"- top-1 agreement: **{100 * r['top1_agreement']:.1f} %** ({r['top1_agree']} of {r['frames']['base']} BASE frames)",
        f"- both with a grasp: {r['both_grasp']}; IoU mean {r['iou']['mean']}, p5 {r['iou']['p5']}; angle median {r['angle_deg']['median']} deg, p95 {r['angle_deg']['p95']}; centre shift median {r['centre_shift_px']['median']} px, p95 {r['centre_shift_px']['p95']}",
        f"- validity flips: {r['flips']['total']} (grasp -> no grasp {r['flips']['grasp_to_no_grasp']}, no grasp -> grasp {r['flips']['no_grasp_to_grasp']})",
        f"- hypotheses valid per frame: {r['hypotheses']['valid_per_frame']['base']} -> {r['hypotheses']['valid_per_frame']['new']}; {r['hypotheses']['matched']} matched, {r['hypotheses']['rank_changed']} changed rank",
        f"- frames/s: {c.fps['base']} -> {c.fps['new']}",
        "",
        "| stage | BASE p50 ms | NEW p50 ms | ratio |",
        "|---|---|---|---|",
    ]
    for stage, v in r["latency_ms"]["base"].items():
        nv = r["latency_ms"]["new"].get(stage, {})
        lines.append(
            f"| {stage} | {v['p50']} | {nv.get('p50')} | {r['latency_ms']['p50_ratio'].get(stage)} |"
        )
    if c.metadata:
        lines += [
            "",
            "## What differs in the run metadata",
            "",
            "| recording | key | BASE | NEW |",
            "|---|---|---|---|",
        ]
        for rec, diff in c.metadata.items():
            for k, (a, b) in diff.items():
                lines.append(f"| {rec} | `{k}` | `{a}` | `{b}` |")
    if len(c.recordings) > 1 or len(c.topics) > 1:
        lines += [
            "",
            "## Per recording and topic",
            "",
            "| group | paired | only BASE | only NEW | agreement | flips |",
            "|---|---|---|---|---|---|",
        ]
        for prefix, group in (("recording", c.recordings), ("topic", c.topics)):
            for name, t in sorted(group.items()):
                lines.append(
                    f"| {prefix} {name} | {t.paired} | {t.only_base} | {t.only_new} | {100 * t.agreement:.1f} % | {t.flips} |"
                )
    if c.disagreements:
        lines += [
            "",
            f"## Disagreements ({len(c.disagreements)}, worst first)",
            "",
            "| recording | topic | stamp ns | what |",
            "|---|---|---|---|",
        ]
        for d in c.disagreements[:50]:
            lines.append(f"| {d.recording} | {d.topic} | {d.stamp_ns} | {d.kind}: {d.detail} |")
    if strip:
        lines += ["", f"![BASE (orange) against NEW (cyan), worst disagreements first]({strip})"]
    return "\n".join(lines) + "\n"


# --- the diff to scrub in Foxglove, and the strip of the worst -----------------------------------------

ORANGE = (1.0, 0.55, 0.0, 1.0)
DISAGREEMENTS_TOPIC = "/graspbag/compare/disagreements"
STRIP_WIDTH_PX = 640  #: BASE and NEW side by side, each 320 px wide


def _images(side: Side) -> Iterable[tuple[Key, Any, Any]]:
    """(key, raw message, decoded) of the input images copied into an output."""
    from graspbag.io.images import is_image_type
    from graspbag.io.recordings import open_recording

    copies = side.run.get("copies") or {}
    if not copies:
        return
    with open_recording(side.path) as rec:
        source_of = {copy: src for src, copy in copies.items()}
        for m in rec.messages(sorted(source_of)):
            if not is_image_type(m.channel.msgtype):
                continue
            decoded = rec.deserialise(m)
            from graspbag.io.images import fields_of

            stamp = fields_of(m, decoded).stamp_ns or m.log_time_ns
            yield (source_of[m.channel.topic], stamp), m, decoded


def _annotations(stamp_ns: int, base: Grasp | None, new: Grasp | None, status: str) -> Any:
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    from graspbag.io.annotate import CYAN, line_loop, text

    loops = []
    if base is not None:
        loops.append(line_loop(base.corners(), ORANGE, stamp_ns, 3.0))
    if new is not None:
        loops.append(line_loop(new.corners(), CYAN, stamp_ns, 2.0))
    return ImageAnnotations(points=loops, texts=[text(4.0, 4.0, status, stamp_ns, size=10.0)])


def _paired_frames(base: list[Side], new: list[Side]) -> Iterator[tuple[str, Key, Any, Any, Frame, Frame]]:
    """(recording, key, raw image message, decoded, BASE frame, NEW frame) of every frame both sides
    have, with the image from whichever side copied its input (NEW first)."""
    for rec, b, n in pair_sides(base, new):
        source = n if n is not None and n.run.get("copies") else b
        if source is None or b is None or n is None:
            continue
        for key, message, decoded in _images(source):
            fb, fn = b.frames.get(key), n.frames.get(key)
            if fb is not None and fn is not None:
                yield rec, key, message, decoded, fb, fn


class _DiffMcap:
    """The diff MCAP: each input image under ``/graspbag/compare/...`` with both top-1 grasps drawn,
    and a record per disagreeing frame; removed unless :meth:`close` is told to keep it."""

    def __init__(self, path: Path, force: bool, several: bool) -> None:
        from graspbag.io.mcapwriter import McapOutput

        self.out = McapOutput(path, force=force)
        self.disagreements = self.out.json_channel(DISAGREEMENTS_TOPIC, "compare_disagreement")
        self.overlays: dict[str, str] = {}
        self.several = several  #: several recordings: topics are prefixed by the recording
        self.written = 0

    def add(self, rec: str, topic: str, stamp: int, message: Any, ann: Any, d: Disagreement | None) -> None:
        from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

        prefix = f"/{rec}" if self.several else ""
        image_topic = f"/graspbag/compare{prefix}{topic if topic.startswith('/') else '/' + topic}"
        ch = message.channel
        img_ch = self.out.raw_channel(
            f"{image_topic}/image", ch.encoding, ch.written_schema_name, ch.schema_encoding, ch.schema_data
        )
        ann_ch = self.out.protobuf_channel(f"{image_topic}/annotations", ImageAnnotations)
        self.overlays[f"{image_topic}/annotations"] = f"{image_topic}/image"
        self.out.write(img_ch, message.log_time_ns, message.data)
        self.out.write(ann_ch, message.log_time_ns, ann.SerializeToString())
        if d is not None:
            record = {
                "recording": rec, "source_topic": topic, "stamp_ns": stamp, "kind": d.kind,
                "iou": round(d.iou, 4), "detail": d.detail,
            }  # fmt: skip
            self.out.write(self.disagreements, message.log_time_ns, json.dumps(record).encode())
        self.written += 1

    def close(self, c: Comparison | None) -> None:
        """Finish with the overlays and the comparison's report (``c``), or remove it (``None``)."""
        if c is None:
            self.out.close(keep=False)
            return
        self.out.metadata("graspbag.overlays", self.overlays)
        self.out.metadata(
            "graspbag.review.compare", {"overall": c.overall.report(), "metadata_differences": c.metadata}
        )
        self.out.close(keep=True)


def _side_by_side(message: Any, decoded: Any, topic: str, stamp: int, fb: Frame, fn: Frame, kind: str) -> Any:
    """One tile of the strip: the image with BASE's top-1 left and NEW's right."""
    from graspbag.io.images import to_frame
    from graspbag.review.preview import draw_annotations

    bgr = np.ascontiguousarray(to_frame(message, decoded).rgb[:, :, ::-1])
    left = draw_annotations(bgr, [_annotations(stamp, fb.top, None, f"BASE: {topic} {stamp / 1e9:.3f} s")])
    right = draw_annotations(bgr, [_annotations(stamp, None, fn.top, f"NEW: {kind}")])
    return np.hstack([left, right])


def _write_strip(rows: list[Any], path: Path) -> None:
    """The tiles stacked at one width (at most :data:`STRIP_WIDTH_PX`) into a PNG."""
    import cv2

    if not rows:
        raise RecordingError("no disagreeing frame has its image in the outputs (run with --copy-input)")
    width = min(STRIP_WIDTH_PX, max(r.shape[1] for r in rows))
    rows = [
        cv2.resize(r, (width, round(r.shape[0] * width / r.shape[1])), interpolation=cv2.INTER_AREA)
        for r in rows
    ]
    ok, data = cv2.imencode(".png", np.vstack(rows))
    if ok:
        write_atomic(path, data.tobytes(), "strip")


def write_diff(
    c: Comparison,
    base: list[Side],
    new: list[Side],
    mcap_path: Path | None,
    strip_path: Path | None,
    force: bool = False,
    strip_count: int = 6,
) -> int:
    """The images with BASE's top-1 (orange) and NEW's (cyan) and a status per frame, plus one
    message per disagreeing frame on ``/graspbag/compare/disagreements``; and/or a PNG strip of the
    worst disagreements side by side. Returns the number of frames written."""
    shown = [d for d in c.disagreements if d.kind != "missing"]
    worst = {(d.recording, d.topic, d.stamp_ns): d for d in shown}
    wanted_strip = [(d.recording, d.topic, d.stamp_ns) for d in shown][:strip_count]
    tiles: dict[tuple[str, str, int], Any] = {}
    diff = _DiffMcap(mcap_path, force, len(c.recordings) > 1) if mcap_path is not None else None
    try:
        for rec, (topic, stamp), message, decoded, fb, fn in _paired_frames(base, new):
            d = worst.get((rec, topic, stamp))
            if diff is not None:
                status = "agree" if d is None else f"{d.kind}: {d.detail}"
                ann = _annotations(stamp, fb.top, fn.top, f"BASE orange, NEW cyan: {status}")
                diff.add(rec, topic, stamp, message, ann, d)
            if strip_path is not None and (rec, topic, stamp) in wanted_strip:
                tile = _side_by_side(message, decoded, topic, stamp, fb, fn, d.kind if d else "")
                tiles[(rec, topic, stamp)] = tile
    except BaseException:
        if diff is not None:
            diff.close(None)
        raise
    if diff is not None:
        diff.close(c)
    if strip_path is not None:
        _write_strip([tiles[k] for k in wanted_strip if k in tiles], strip_path)
    return diff.written if diff is not None else 0
