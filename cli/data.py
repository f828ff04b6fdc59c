"""``graspbag synth`` and ``graspbag convert cornell``: datasets in, datasets out."""

from __future__ import annotations

from pathlib import Path

import click


@click.command(
    epilog="Examples:\n\n\b\n  graspbag synth data/synth\n"
    "  graspbag synth data/synth-big --objects-per-class 6 --views 8 --seed 1 --force\n"
    "  graspbag synth data/cornell-like --scene cornell --objects-per-class 4 --views 6"
)
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--objects-per-class", default=3, show_default=True, help="Objects per shape class.")
@click.option("--views", default=4, show_default=True, help="Views (poses) per object.")
@click.option("--seed", default=0, show_default=True, help="Random seed; the same seed gives the same bytes.")
@click.option(
    "--scene",
    type=click.Choice(["textured", "cornell"]),
    default="textured",
    show_default=True,
    help="textured: plain shapes on textured backgrounds (the demo model's data); cornell: everyday "
    "objects on a light table as Cornell's camera sees them, labelled as its annotators label.",
)
@click.option(
    "--classes",
    default=None,
    help="Comma-separated subset of the scene's classes (textured: bar,disk,ring,ell,tee,cross,box,"
    "ellipse; cornell adds tool,utensil,bottle,mug,blob,glasses,slab,carton,tape).",
)
@click.option("--force", is_flag=True, help="Replace OUT_DIR if it exists.")
def synth(
    out_dir: Path, objects_per_class: int, views: int, seed: int, scene: str, classes: str | None, force: bool
) -> None:
    """Write a synthetic grasp dataset in Cornell's exact on-disk layout to OUT_DIR."""
    from graspbag.datasets.cornell import read_cornell
    from graspbag.datasets.synth import SynthConfig, generate

    kwargs = {"classes": tuple(c.strip() for c in classes.split(","))} if classes else {}
    config = SynthConfig(objects_per_class=objects_per_class, views=views, seed=seed, scene=scene, **kwargs)  # type: ignore[arg-type]
    summary = generate(out_dir, config, force=force)
    click.echo(
        f"wrote {summary.images} images of {summary.objects} objects ({', '.join(summary.classes)}) "
        f"with {summary.positives} positive and {summary.negatives} negative rectangles"
    )
    for line in read_cornell(out_dir).report.lines():
        click.echo(f"  {line}")


@click.group()
def convert() -> None:
    """Package datasets as MCAP."""


@convert.command(
    "cornell",
    epilog="Examples:\n\n\b\n  graspbag convert cornell ~/data/cornell -o cornell.mcap\n"
    "  graspbag convert cornell data/synth -o synth.mcap --force\n"
    "  graspbag convert cornell ~/data/cornell -o cornell-jpeg.mcap --jpeg 90",
)
@click.argument("src", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "-o",
    "--output",
    "out",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Output .mcap file.",
)
@click.option(
    "--seed", default=0, show_default=True, help="Seed of the image- and object-wise fold shuffles."
)
@click.option(
    "--depth/--no-depth",
    default=True,
    show_default=True,
    help="Write each image's depth (pcdNNNNd.tiff, else the point cloud pcdNNNN.txt) on /cornell/depth "
    "(32FC1 metres), for models that see depth; images without depth go without.",
)
@click.option(
    "--jpeg",
    "jpeg_quality",
    type=click.IntRange(1, 100),
    default=None,
    help="Write the images as JPEG of this quality (4:2:0, as camera drivers record) instead of the "
    "dataset's PNG: a recording like a robot's, for measuring what JPEG frames change.",
)
@click.option("--force", is_flag=True, help="Overwrite OUT if it exists.")
def cornell(src: Path, out: Path, seed: int, depth: bool, jpeg_quality: int | None, force: bool) -> None:
    """Convert a Cornell-format directory SRC (real or synthetic) into one MCAP file."""
    from graspbag.datasets.cornell import read_cornell
    from graspbag.datasets.cornell_mcap import write_cornell_mcap
    from graspbag.errors import refuse_to_overwrite

    refuse_to_overwrite(out, force)
    dataset = read_cornell(src)
    for line in dataset.report.lines():
        click.echo(line)
    n = write_cornell_mcap(dataset, out, force=force, seed=seed, depth=depth, jpeg_quality=jpeg_quality)
    click.echo(f"wrote {out} ({n} images, {out.stat().st_size / 1e6:.1f} MB)")
