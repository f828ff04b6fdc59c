"""``graspbag compare`` and ``graspbag baseline``: what changed between two runs, and CI gates."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

from graspbag.io.files import write_atomic

from .options import force_option, json_file_option, markdown_option, mcap_option

EXIT = (
    "Exit codes: 0 every gate holds (or none was given); 1 a gate fails (each failing gate is named on "
    "stderr) or an input cannot be read; 2 usage error."
)


@click.command(
    epilog="Examples:\n\n\b\n"
    "  graspbag compare old.graspbag.mcap new.graspbag.mcap\n"
    "  graspbag compare runs-m5/ runs-m10/ --markdown report.md --json report.json\n"
    "  graspbag compare fixtures/baselines/foxglove_protobuf.json out.mcap --min-agreement 0.98 --max-flips 0\n"
    "  graspbag compare old.mcap new.mcap --mcap diff.mcap --max-slowdown 1.25\n\n"
    "BASE and NEW are graspbag run outputs (files, or directories of *.graspbag.mcap paired by relative "
    "path); BASE may be a baseline JSON from graspbag baseline. Frames pair by (source topic, image stamp); "
    "top-1 agreement uses the rectangle metric (IoU > 0.25, angle <= 30 deg) and counts every BASE frame, "
    "so frames missing from NEW count against it.\n\n" + EXIT
)
@click.argument("base", type=click.Path(exists=True, path_type=Path))
@click.argument("new", type=click.Path(exists=True, path_type=Path))
@json_file_option("Write the full report as JSON.")
@markdown_option("Write the report as Markdown, with a PNG strip of the worst disagreements beside it.")
@mcap_option("Write the images with both top-1 grasps and a disagreements topic, for the viewer.")
@click.option(
    "--min-agreement", type=click.FloatRange(0, 1), help="Gate: top-1 agreement at least this (0..1)."
)
@click.option("--max-flips", type=click.IntRange(min=0), help="Gate: at most this many validity flips.")
@click.option(
    "--max-slowdown",
    type=click.FloatRange(min=0, min_open=True),
    help="Gate: NEW's whole-frame p50 at most this times BASE's.",
)
@force_option
def compare(
    base: Path,
    new: Path,
    json_path: Path | None,
    markdown: Path | None,
    mcap_path: Path | None,
    min_agreement: float | None,
    max_flips: int | None,
    max_slowdown: float | None,
    force: bool,
) -> None:
    """Compare two runs over the same recordings (or a run against a committed baseline): top-1
    agreement, validity flips, hypothesis ranks, latency, and what differs in the run metadata."""
    from graspbag.review.compare import Gates, load_sides, write_diff
    from graspbag.review.compare import compare as run_compare
    from graspbag.review.compare import markdown as render
    from graspbag.run.paths import check_output_path

    gates = Gates(min_agreement, max_flips, max_slowdown)
    inputs = [base, new]
    for path, what in ((json_path, "report"), (markdown, "report"), (mcap_path, "diff")):
        if path is not None:
            check_output_path(path, force or what == "report", inputs, what)
    t0 = time.perf_counter()
    base_sides, new_sides = load_sides(base), load_sides(new)
    read_s = time.perf_counter() - t0
    result = run_compare(base_sides, new_sides)
    result.seconds["read"] = round(read_s, 4)
    strip = markdown.with_suffix(".png") if markdown is not None else None
    if mcap_path is not None or (strip is not None and result.disagreements):
        write_diff(result, base_sides, new_sides, mcap_path, strip, force=force)
    r = result.overall.report()
    f = r["frames"]
    click.echo(
        f"{f['paired']} frames paired ({f['only_in_base']} only in BASE, {f['only_in_new']} only in NEW): "
        f"top-1 agreement {100 * r['top1_agreement']:.1f} % ({r['top1_agree']}/{f['base']}), "
        f"{r['flips']['total']} validity flips, {len(result.disagreements)} disagreements"
    )
    if r["iou"]["mean"] is not None:
        click.echo(
            f"  both with a grasp: {r['both_grasp']}, IoU mean {r['iou']['mean']:.3f} (p5 {r['iou']['p5']:.3f}), "
            f"angle median {r['angle_deg']['median']:.1f} deg, centre shift median {r['centre_shift_px']['median']:.1f} px"
        )
    acc = result.accuracy.report()
    if acc["base"]["labelled_frames"] or acc["new"]["labelled_frames"]:
        click.echo(
            f"  against the labels: top-1 right BASE {acc['base']['top1_correct']}/{acc['base']['labelled_frames']}, "
            f"NEW {acc['new']['top1_correct']}/{acc['new']['labelled_frames']}; right only in BASE "
            f"{acc['right_only_in_base']}, only in NEW {acc['right_only_in_new']}"
        )
    ratio = r["latency_ms"]["p50_ratio"].get("total")
    if ratio is not None:
        click.echo(
            f"  whole frame p50: {r['latency_ms']['base']['total']['p50']} -> {r['latency_ms']['new']['total']['p50']} ms ({ratio:.2f}x)"
        )
    for rec, diff in result.metadata.items():
        for k, (a, b) in list(diff.items())[:12]:
            click.echo(f"  {rec}: {k}: {a!r} -> {b!r}")
    for d in result.disagreements[:5]:
        click.echo(f"  {d.recording} {d.topic} @ {d.stamp_ns}: {d.kind}: {d.detail}")
    click.echo(f"  read {read_s:.2f} s, compared in {result.seconds['compare']:.3f} s")
    if json_path is not None:
        write_atomic(json_path, json.dumps(result.as_dict(), indent=2) + "\n", "report")
    if markdown is not None:
        write_atomic(
            markdown, render(result, strip.name if strip is not None and strip.exists() else None), "report"
        )
    failed = gates.failures(result)
    for line in failed:
        click.echo(f"graspbag: gate failed: {line}", err=True)
    sys.exit(1 if failed else 0)


@click.command(
    epilog="Examples:\n\n\b\n  graspbag baseline out.mcap -o fixtures/baselines/foxglove_protobuf.json\n"
    "  graspbag compare fixtures/baselines/foxglove_protobuf.json new.mcap --min-agreement 0.98"
)
@click.argument("output_mcap", metavar="OUT", type=click.Path(exists=True, path_type=Path))
@click.option(
    "-o",
    "--out",
    "baseline",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Baseline JSON to write.",
)
@force_option
def baseline(output_mcap: Path, baseline: Path, force: bool) -> None:
    """The per-frame top-1 grasps and validity of a run output (or a directory of them), as sorted,
    stable JSON to commit and gate against with graspbag compare."""
    from graspbag.review.compare import baseline_of, dump_baseline, load_sides
    from graspbag.run.paths import check_output_path

    check_output_path(baseline, force, [output_mcap], "baseline")
    doc = baseline_of(load_sides(output_mcap))
    write_atomic(baseline, dump_baseline(doc), "baseline")
    frames = sum(len(rows) for r in doc["recordings"] for rows in r["topics"].values())
    click.echo(
        f"wrote {baseline}: {frames} frames of {len(doc['recordings'])} recording(s), {baseline.stat().st_size} bytes"
    )
