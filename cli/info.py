"""``graspbag info``: what a recording holds, before anything runs on it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from .options import json_flag


@click.command(
    epilog="Examples:\n\n\b\n  graspbag info run.mcap\n  graspbag info ~/bags/pick_2024-05-01 --json"
)
@click.argument("input_path", metavar="INPUT", type=click.Path(exists=True, path_type=Path))
@json_flag
def info(input_path: Path, as_json: bool) -> None:
    """Container, time range and topics of a recording, and which topics are camera images."""
    from collections import Counter

    from graspbag.io.images import is_image_type
    from graspbag.io.labels import LABEL_SCHEMAS, index_labels
    from graspbag.io.recordings import open_recording, short

    with open_recording(input_path) as rec:
        stats = rec.topics()
        stopped = rec.stopped
        firsts = [s.first_ns for s in stats if s.first_ns is not None]
        lasts = [s.last_ns for s in stats if s.last_ns is not None]
        report: dict[str, Any] = {
            "path": str(input_path),
            "container": rec.container.value,
            "storage": rec.storage,
            "start_ns": min(firsts) if firsts else None,
            "end_ns": max(lasts) if lasts else None,
            "messages": sum(s.count for s in stats),
            "topics": [
                {
                    "topic": s.channel.topic,
                    "type": s.channel.msgtype,
                    "encoding": s.channel.encoding,
                    "schema_encoding": s.channel.schema_encoding,
                    "count": s.count,
                    "image": is_image_type(s.channel.msgtype),
                }
                for s in stats
            ],
            "image_topics": sorted({s.channel.topic for s in stats if is_image_type(s.channel.msgtype)}),
            "stopped": stopped,
            "damage": [loss.as_dict() for loss in rec.losses],
            "metadata": sorted(rec.metadata()),  #: the names of its metadata records
            "attachments": len(rec.attachments()),
        }
        label_topics = sorted({s.channel.topic for s in stats if s.channel.msgtype in LABEL_SCHEMAS})
        if label_topics:  # ground truth: which image topic's frames the labels cover
            index = index_labels(rec.messages(label_topics), report["image_topics"], rec.deserialise)
            report["labels"] = {
                "topics": label_topics,
                "frames_labelled": dict(Counter(topic for topic, _ in index.by_frame)),
                "problems": index.problems.as_dict(),
            }
    if as_json:
        click.echo(json.dumps(report))
        return
    click.echo(
        f"{report['path']}: {report['container']}{' (' + rec.storage + ')' if rec.storage else ''}, "
        f"{report['messages']} messages"
    )
    if report["start_ns"] is not None:
        dur = (report["end_ns"] - report["start_ns"]) / 1e9
        click.echo(f"time: {report['start_ns']} .. {report['end_ns']} ns ({dur:.3f} s)")
    width = max([len(t["topic"]) for t in report["topics"]] + [5])
    for t in report["topics"]:
        mark = "image" if t["image"] else "labels" if t["type"] in LABEL_SCHEMAS else ""
        click.echo(
            f"  {t['topic']:<{width}}  {short(t['type'], 60):<34} {t['encoding']:<9} {t['count']:>7}  {mark}"
        )
    if not report["image_topics"]:
        click.echo("no camera image topics graspbag can read")
    if report["metadata"] or report["attachments"]:
        names = ", ".join(short(n, 60) for n in report["metadata"][:8]) or "none"
        click.echo(f"metadata: {names}; {report['attachments']} attachment(s)")
    labels = report.get("labels")
    if labels:
        covered = (
            ", ".join(f"{n} frames of {t}" for t, n in sorted(labels["frames_labelled"].items()))
            or "no frame"
        )
        click.echo(f"labels on {', '.join(labels['topics'])}: {covered} (graspbag run scores them)")
        for kind, p in labels["problems"].items():
            click.echo(f"warning: labels: {p['count']} {kind} (first: {'; '.join(p['first'])})", err=True)
    for loss in report["damage"]:
        click.echo(f"warning: damaged, skipped {describe_loss(loss)}", err=True)
    if stopped:
        click.echo(f"warning: {stopped}", err=True)


def describe_loss(loss: dict[str, Any]) -> str:
    """One line for a stretch of input skipped as damaged (``info`` and ``run`` print them)."""
    a, b = loss["bytes"] or (None, None)
    when = (
        f", log time {loss['log_time_ns'][0]}..{loss['log_time_ns'][1]} ns" if loss.get("log_time_ns") else ""
    )
    count = f", {loss['messages']} messages" if loss.get("messages") is not None else ""
    where = f"bytes {a}..{b}" if a is not None else "messages"
    return f"{where}{when}{count}: {loss['reason']}"
