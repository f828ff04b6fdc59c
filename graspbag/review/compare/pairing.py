"""Frames of two sides paired by (source topic, image stamp) and tallied: :func:`compare`."""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Iterable
from typing import Any

import numpy as np

from graspbag.core.metric import MetricConfig
from graspbag.review.compare.metrics import (
    Comparison,
    Disagreement,
    LabelledPairs,
    Tally,
    match,
    metadata_diff,
)
from graspbag.review.compare.sides import Frame, Key, Side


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
        agree, iou, d_angle = match(gb, gn, metric)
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
            if hn.grasp is not None and match(hb.grasp, hn.grasp, metric)[0]:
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
    labelled = LabelledPairs()
    for rec, b, n in pair_sides(base, new):
        tally = recordings[rec] = Tally()
        bf = b.frames if b else {}
        nf = n.frames if n else {}
        for key in sorted(set(bf) | set(nf)):
            fb, fn = bf.get(key), nf.get(key)
            labelled.add(fb.top1_correct if fb else None, fn.top1_correct if fn else None)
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
        labelled,
    )
