"""What a comparison writes: the Markdown report, the diff MCAP to scrub in Foxglove, and the strip of
the worst frames side by side."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from graspbag.core.grasp import Grasp
from graspbag.errors import RecordingError
from graspbag.io.files import write_atomic
from graspbag.review.compare.metrics import Comparison, Disagreement
from graspbag.review.compare.pairing import pair_sides
from graspbag.review.compare.sides import Frame, Key, Side


def _accuracy_lines(c: Comparison) -> list[str]:
    a = c.accuracy.report()
    if not (a["base"]["labelled_frames"] or a["new"]["labelled_frames"]):
        return []

    def side(s: dict[str, Any]) -> str:
        share = f"{100 * s['top1']:.1f} %" if "top1" in s else "-"
        return f"{share} ({s['top1_correct']} of {s['labelled_frames']} labelled frames)"

    return [
        f"- top-1 against the labels: BASE {side(a['base'])}, NEW {side(a['new'])}; right only in BASE "
        f"{a['right_only_in_base']}, right only in NEW {a['right_only_in_new']}"
    ]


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
        *_accuracy_lines(c),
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
