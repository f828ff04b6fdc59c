"""``graspbag layout`` and ``graspbag preview``: looking at outputs, with and without Foxglove."""

from __future__ import annotations

from pathlib import Path

import click

from .options import force_option, viewer_option


@click.command(
    epilog="Examples:\n\n\b\n  graspbag layout pick.graspbag.mcap -o pick.layout.json\n"
    "  graspbag layout pick.graspbag.mcap -o pick.lichtblick.json --viewer lichtblick\n\n"
    "Foxglove: Layouts, Import from file. Lichtblick: the layout menu, Import from file. Then open the MCAP."
)
@click.argument(
    "output_mcap", metavar="OUT.mcap", type=click.Path(exists=True, dir_okay=False, path_type=Path)
)
@click.option(
    "-o",
    "--out",
    "layout_path",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Layout JSON to write.",
)
@viewer_option
@force_option
def layout(output_mcap: Path, layout_path: Path, viewer: str, force: bool) -> None:
    """A Foxglove or Lichtblick layout for a graspbag run output: an Image panel per camera topic with
    the grasp annotations and the heatmap (an overlay in Foxglove, a panel of its own in Lichtblick), a
    Plot of the stage latencies, the hypotheses as raw messages."""
    from graspbag.review.layout import write_layout
    from graspbag.run.paths import check_output_path

    check_output_path(layout_path, force, [output_mcap], "layout")
    write_layout(output_mcap, layout_path, viewer)
    click.echo(f"wrote {layout_path}")


@click.command(
    epilog="Examples:\n\n\b\n  graspbag preview pick.graspbag.mcap -o sheet.png\n"
    "  graspbag preview pick.graspbag.mcap -o sheet.png --every 10 --topic /camera/color/image_raw\n"
    "  graspbag preview cornell.mcap -o labels.png --limit 12"
)
@click.argument(
    "output_mcap", metavar="OUT.mcap", type=click.Path(exists=True, dir_okay=False, path_type=Path)
)
@click.option(
    "-o",
    "--out",
    "sheet",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="PNG (or .jpg) to write.",
)
@click.option(
    "--every",
    default=1,
    show_default=True,
    type=click.IntRange(min=1),
    help="Every N-th frame of each topic.",
)
@click.option(
    "--topic", "topics", multiple=True, help="Image topic to show (repeatable; default: every annotated one)."
)
@click.option(
    "--limit", default=24, show_default=True, type=click.IntRange(min=1), help="At most this many frames."
)
@click.option("--columns", default=4, show_default=True, type=click.IntRange(min=1), help="Frames per row.")
@force_option
def preview(
    output_mcap: Path, sheet: Path, every: int, topics: tuple[str, ...], limit: int, columns: int, force: bool
) -> None:
    """A contact sheet (PNG) of annotated frames, drawn as Foxglove's Image panel draws them: for
    people without a viewer, CI artefacts and reports. Reads outputs of run, convert, evaluate, compare."""
    from graspbag.review.preview import write_preview
    from graspbag.run.paths import check_output_path

    check_output_path(sheet, force, [output_mcap], "preview")
    n = write_preview(output_mcap, sheet, topics, every, limit, columns)
    click.echo(f"wrote {sheet}: {n} frames")
