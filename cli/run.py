"""``graspbag info`` and ``graspbag run``: recordings in, annotated MCAP out."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from .options import (
    batch_size_by_device_option,
    device_option,
    engine_option,
    force_option,
    model_option,
    precision_option,
)

EXIT_CODES = (
    "Exit codes: 0 every frame processed; 1 error (bad input or output, message on stderr); 2 usage error; "
    "3 finished, but some frames failed (error records in the output) or the input was damaged; "
    "4 interrupted (Ctrl-C): the output is valid and marked incomplete."
)


def _fixture() -> Path:
    from graspbag.fixtures_path import shipped_fixture

    return shipped_fixture()


@click.command(
    epilog="Examples:\n\n\b\n  graspbag info run.mcap\n  graspbag info ~/bags/pick_2024-05-01 --json"
)
@click.argument("input_path", metavar="INPUT", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def info(input_path: Path, as_json: bool) -> None:
    """Container, time range and topics of a recording, and which topics are camera images."""
    from graspbag.images import is_image_type
    from graspbag.recordings import open_recording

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
            "image_topics": [s.channel.topic for s in stats if is_image_type(s.channel.msgtype)],
            "stopped": stopped,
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
        mark = "image" if t["image"] else ""
        click.echo(f"  {t['topic']:<{width}}  {t['type']:<34} {t['encoding']:<9} {t['count']:>7}  {mark}")
    if not report["image_topics"]:
        click.echo("no camera image topics graspbag can read")
    if stopped:
        click.echo(f"warning: {stopped}", err=True)


@click.command(
    epilog="Examples:\n\n\b\n  graspbag run                        # the shipped fixture with the demo model\n"
    "  graspbag run pick.mcap -o pick.graspbag.mcap --model m5.pt\n"
    "  graspbag run ~/bags/pick --topic /camera/color/image_raw --batch-size 16 --precision bf16\n"
    "  graspbag run run.bag --roi 200,100,300 --start 1700000000.5 --summary-json s.json\n\n" + EXIT_CODES
)
@click.argument("input_path", metavar="[INPUT]", required=False, type=click.Path(exists=True, path_type=Path))
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Output MCAP (default: INPUT's name + .graspbag.mcap, in the current directory).",
)
@model_option()
@click.option(
    "--topic",
    "topics",
    multiple=True,
    help="Image topic to process (repeatable; default: every image topic).",
)
@batch_size_by_device_option
@device_option
@precision_option(default="auto", auto=True)
@click.option(
    "--roi",
    help="Square region of interest X0,Y0,SIDE in image pixels (default: the training crop, centred).",
)
@click.option(
    "--copy-input/--no-copy-input",
    default=True,
    show_default=True,
    help="Copy the input images into the output.",
)
@click.option("--start", type=float, help="Start time, seconds since the epoch (log time).")
@click.option("--end", type=float, help="End time, seconds since the epoch (log time).")
@click.option(
    "--score",
    type=click.Choice(["template", "nll", "peak"]),
    default="template",
    show_default=True,
    help="Ranking score (template: misfit to the re-rendered belief map, measured best).",
)
@engine_option()
@click.option(
    "--summary-json", type=click.Path(dir_okay=False, path_type=Path), help="Write the run summary as JSON."
)
@force_option
def run(
    input_path: Path | None,
    output: Path | None,
    models: Path | None,
    topics: tuple[str, ...],
    batch_size: int | None,
    device: str,
    precision: str,
    roi: str | None,
    copy_input: bool,
    start: float | None,
    end: float | None,
    score: str,
    engine: str,
    summary_json: Path | None,
    force: bool,
) -> None:
    """Run grasp detection over every camera frame of INPUT (MCAP, ROS 1 bag, ROS 2 bag) into an annotated MCAP."""
    from graspbag.inference import Engine, Precision
    from graspbag.pipeline import RunConfig, percentile_table
    from graspbag.pipeline import run as run_pipeline
    from graspbag.ranking import RankingConfig, Score

    if input_path is None:
        input_path = _fixture()
        click.echo(
            f"no INPUT: running the shipped fixture {input_path.name} with the demo model "
            "(synthetic-data demo weights, not for real robots)"
        )
    if output is None:
        output = Path(input_path.name.removesuffix(".mcap").removesuffix(".bag") + ".graspbag.mcap")
    roi_box = None
    if roi:
        try:
            x0, y0, side = (int(v) for v in roi.split(","))
        except ValueError as err:
            raise click.BadParameter("expected X0,Y0,SIDE, three integers", param_hint="--roi") from err
        roi_box = (x0, y0, side)
    config = RunConfig(
        input=input_path,
        output=output,
        checkpoint=models,
        topics=topics,
        batch_size=batch_size,
        device=device,
        precision=None if precision == "auto" else Precision(precision),
        roi=roi_box,
        copy_input=copy_input,
        start_ns=None if start is None else int(start * 1e9),
        end_ns=None if end is None else int(end * 1e9),
        force=force,
        engine=Engine(engine),
        ranking=RankingConfig(score=Score(score)),
    )
    state: dict[str, Any] = {}

    def progress(done: int, total: int | None) -> None:
        bar = state.get("bar")
        if bar is None and total:
            bar = click.progressbar(
                length=total,
                label="frames",
                show_eta=True,
                show_pos=True,
                file=click.get_text_stream("stderr"),
            )
            bar.__enter__()
            state["bar"], state["done"] = bar, 0
        if bar is not None:
            bar.update(done - int(state["done"]))
            state["done"] = done

    code = 0
    try:
        summary = run_pipeline(config, progress)
    except KeyboardInterrupt:
        click.echo(f"\ninterrupted: {output} is valid and marked incomplete", err=True)
        sys.exit(4)
    finally:
        if state.get("bar") is not None:
            state["bar"].__exit__(None, None, None)
    click.echo(
        f"wrote {summary.output}: {summary.frames_ok} frames ok, {summary.frames_failed} failed "
        f"of {summary.frames_in}, {summary.fps:.1f} frames/s on {summary.device} ({summary.precision})"
    )
    for line in percentile_table(summary):
        click.echo("  " + line)
    for line in summary.errors[:5]:
        click.echo(f"frame error: {line}", err=True)
    if summary.stopped:
        click.echo(f"input damaged: {summary.stopped}", err=True)
    if summary_json:
        summary_json.write_text(json.dumps(summary.as_dict(), indent=2) + "\n", encoding="utf-8")
    if summary.frames_failed or summary.stopped:
        code = 3
    sys.exit(code)
