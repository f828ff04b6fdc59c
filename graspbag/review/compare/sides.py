"""The two sides of a comparison as frames of top-ranked hypotheses: read from ``graspbag run``
outputs, or from a baseline JSON (``graspbag baseline``, small and diff-friendly, to commit)."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graspbag.core.grasp import Grasp
from graspbag.errors import RecordingError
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
    "inference",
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
    top1_correct: bool | None = None  #: a labelled frame's verdict (None: not labelled)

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
        frame = frames[(r["source_topic"], int(r["stamp_ns"]))] = Frame.of(hyps)
        if "labels" in r:
            frame.top1_correct = bool(r["labels"]["top1_correct"])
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
