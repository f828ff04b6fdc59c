"""The fleet report people read: ``OUT/fleet.md`` and its chart ``fleet.png``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from graspbag.core.metric import Accuracy
from graspbag.fleet.manifest import FleetSummary
from graspbag.io.files import write_atomic, write_image
from graspbag.run.status import Status


def write_report(summary: FleetSummary, out_dir: Path) -> Path:
    """``fleet.md``: a row per recording, totals, the slowest and most failing recordings, "no grasp"
    rates per topic, and ``fleet.png``: throughput per recording and the stage latency distributions."""
    rows = summary.entries
    total_in = sum(int(e.get("frames_in") or 0) for e in rows)
    total_ok = sum(int(e.get("frames_ok") or 0) for e in rows)
    lines = [
        "# graspbag fleet",
        "",
        f"{len(rows)} recordings: "
        + ", ".join(
            f"{summary.count(s)} {s}"
            for s in (Status.OK, Status.DAMAGED, Status.FAILED, Status.INTERRUPTED, Status.SKIPPED)
            if summary.count(s)
        )
        + f"; {total_ok} of {total_in} frames ok; {summary.wall_s:.1f} s.",
        "",
        "| recording | status | frames in | ok | failed | frames/s | p50 inference ms | error |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in rows:
        p50 = (e.get("latency_ms") or {}).get("inference", {}).get("p50", "")
        lines.append(
            f"| {e['recording']} | {e['status']} | {e.get('frames_in', '')} | {e.get('frames_ok', '')} | {e.get('frames_failed', '')} | {e.get('fps', '')} | {p50} | {(e.get('error') or '')[:120]} |"
        )
    ran = [e for e in rows if e.get("fps")]
    if ran:
        slow = sorted(ran, key=lambda e: e["fps"])[:3]
        lines += ["", "Slowest: " + ", ".join(f"{e['recording']} ({e['fps']} frames/s)" for e in slow)]
    failing = sorted((e for e in rows if e.get("frames_failed")), key=lambda e: -int(e["frames_failed"]))[:3]
    if failing:
        lines.append(
            "Most failing: " + ", ".join(f"{e['recording']} ({e['frames_failed']} frames)" for e in failing)
        )
    lines += _accuracy_table(rows)
    topics: dict[str, list[int]] = {}
    for e in rows:
        for topic, t in (e.get("per_topic") or {}).items():
            acc = topics.setdefault(topic, [0, 0])
            acc[0] += int(t.get("no_grasp", 0))
            acc[1] += int(t.get("frames_ok", 0))
    if topics:
        lines += ["", "| topic | frames ok | no grasp |", "|---|---|---|"]
        for topic, (none, ok) in sorted(topics.items()):
            lines.append(f"| {topic} | {ok} | {100 * none / ok:.1f} % |" if ok else f"| {topic} | 0 | |")
    png = _chart(rows, out_dir / "fleet.png")
    if png is not None:
        lines += ["", f"![throughput and stage latency]({png.name})"]
    path = out_dir / "fleet.md"
    write_atomic(path, "\n".join(lines) + "\n", "fleet report")
    return path


def _accuracy_table(rows: list[dict[str, Any]]) -> list[str]:
    """Accuracy over the labelled frames, per recording that has some and in total (the counts add up)."""
    labelled = [e for e in rows if (e.get("accuracy") or {}).get("labelled_frames")]
    if not labelled:
        return []
    total = Accuracy()
    out = ["", "| recording | labelled frames | top-1 | lower | upper |", "|---|---|---|---|---|"]
    for e in labelled:
        acc = Accuracy.of(e["accuracy"])
        total.merge(acc)
        out.append(_accuracy_row(e["recording"], acc))
    out.append(_accuracy_row("**all**", total))
    problems = sum(int(p["count"]) for e in rows for p in (e.get("label_problems") or {}).values())
    if problems:
        out.append(f"\n{problems} label problems (each recording's are in fleet.json)")
    return out


def _accuracy_row(name: str, acc: Accuracy) -> str:
    d = acc.as_dict()
    return (
        f"| {name} | {acc.frames} | "
        + " | ".join(f"{100 * float(d[k]):.1f} %" for k in ("top1", "lower", "upper"))
        + " |"
    )


def _chart(rows: list[dict[str, Any]], path: Path) -> Path | None:
    """Two panels drawn with OpenCV: frames/s per recording, and p50/p95 per stage over recordings."""
    import cv2
    import numpy as np

    ran = [e for e in rows if e.get("fps")]
    if not ran:
        return None
    w, h = 900, 260 + 24 * len(ran)
    img = np.full((h, w, 3), 255, np.uint8)
    top = max(e["fps"] for e in ran)
    cv2.putText(
        img, "frames/s per recording", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA
    )
    for i, e in enumerate(ran):
        y = 32 + 24 * i
        bar = int(560 * e["fps"] / top)
        cv2.rectangle(img, (300, y), (300 + bar, y + 16), (200, 120, 40), -1)
        cv2.putText(
            img,
            f"{e['recording'][:38]}",
            (10, y + 13),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        cv2.putText(
            img,
            f"{e['fps']:.1f}",
            (305 + bar, y + 13),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    y0 = 50 + 24 * len(ran)
    cv2.putText(
        img,
        "stage latency over recordings, ms (p50 dark, p95 light)",
        (10, y0),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    stages = sorted({s for e in ran for s in (e.get("latency_ms") or {})})
    worst = max((v.get("p95", 0) for e in ran for v in (e.get("latency_ms") or {}).values()), default=1) or 1
    for k, stage in enumerate(stages):
        x = 20 + k * (w - 40) // max(1, len(stages))
        p50 = [e["latency_ms"][stage]["p50"] for e in ran if stage in (e.get("latency_ms") or {})]
        p95 = [e["latency_ms"][stage]["p95"] for e in ran if stage in (e.get("latency_ms") or {})]
        base = h - 30
        for values, colour, dx in ((p95, (240, 200, 160), 0), (p50, (160, 80, 20), 14)):
            for v in values:
                y = base - int(150 * v / worst)
                cv2.circle(img, (x + 30 + dx, y), 3, colour, -1, cv2.LINE_AA)
        cv2.putText(img, stage, (x, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    write_image(path, img, "fleet chart")
    return path
