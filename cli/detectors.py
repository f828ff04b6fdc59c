"""``graspbag declare`` and ``graspbag train-ggcnn``: other people's grasp detectors (ONNX, the GG-CNN /
GR-ConvNet output convention), made runnable, and a GG-CNN-style anchor trained here."""

from __future__ import annotations

from pathlib import Path

import click

from graspbag.datasets.splits import HALVES

from .model import SPLITS
from .options import force_option

CHANNELS = click.Choice(["depth", "rgb", "rgbd"])


@click.command(
    epilog="Examples:\n\n\b\n"
    "  graspbag declare grconvnet.onnx -o grconvnet-rgbd.onnx --outputs ggcnn --input rgbd --input-px 224\n"
    "  graspbag declare ggcnn.onnx -o ggcnn-300.onnx --crop-px 300 --label 'GG-CNN, Cornell'\n\n"
    "The declaration goes into the copy's ONNX metadata (graspbag.* keys), so every command and fleet "
    "worker reads it from the file. What graspbag reads of a model: graspbag declare MODEL.onnx --show.",
)
@click.argument("model", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option(
    "-o", "--output", type=click.Path(dir_okay=False, path_type=Path), help="The declared copy to write."
)
@click.option(
    "--show", is_flag=True, help="Only say what graspbag reads of MODEL (its contract), write nothing."
)
@click.option(
    "--outputs",
    help="ggcnn: the four outputs are quality, cos 2θ, sin 2θ, width, in that order; or name each: "
    "quality=NAME,cos=NAME,sin=NAME,width=NAME [default: recognised from the output names].",
)
@click.option(
    "--input", "channels", type=CHANNELS, help="What the input is [default: from its channel count]."
)
@click.option("--input-px", type=click.IntRange(min=16), help="Input side, for a graph with a dynamic size.")
@click.option(
    "--crop-px",
    type=click.IntRange(min=16),
    help="The square cropped from the image's centre, pixels of a 480-row image [default: the input "
    "side: both projects crop without resizing].",
)
@click.option(
    "--normalise",
    type=click.Choice(["ggcnn", "none"]),
    help="ggcnn [default]: the projects' own (RGB x/255 - mean, depth clip(d - mean, -1, 1)); none: RGB "
    "0..255 and depth in metres as they are.",
)
@click.option(
    "--width-scale", "width_scale_px", type=float, help="The width map's 1.0 in output pixels [default: 150]."
)
@click.option(
    "--min-distance",
    "min_distance_px",
    type=click.IntRange(min=1),
    help="Peak spacing, output pixels [default: 20].",
)
@click.option("--threshold", type=float, help="A peak's smoothed quality must exceed this [default: 0.2].")
@click.option("--label", help="What the model is, shown with its results.")
@force_option
def declare(model: Path, output: Path | None, show: bool, force: bool, **values: object) -> None:
    """Declare how to run an ONNX grasp detector of the GG-CNN / GR-ConvNet convention (or show how
    graspbag reads it)."""
    from graspbag.errors import refuse_to_overwrite
    from graspbag.model.graspmaps import declare_onnx, load_quality_map_model

    if show:
        contract = load_quality_map_model(model).contract
        _echo_contract(model, contract)
        return
    if output is None:
        raise click.UsageError("name the declared copy with -o (or --show to only read MODEL)")
    refuse_to_overwrite(output, force)
    keys = {k: str(v) for k, v in values.items() if v is not None}
    contract = declare_onnx(model, output, {("input" if k == "channels" else k): v for k, v in keys.items()})
    _echo_contract(output, contract)


def _echo_contract(path: Path, contract: object) -> None:
    from graspbag.model.graspmaps import Contract

    assert isinstance(contract, Contract)
    c = contract
    names = ", ".join(
        f"{role} = {name}" for role, name in zip(("quality", "cos", "sin", "width"), c.outputs, strict=True)
    )
    click.echo(f"{path}: outputs {names} ({c.how})")
    click.echo(
        f"input {c.input_name!r}: {c.channels.value}, {c.input_px} px, cropped {c.crop_px} px at 480 rows, "
        f"normalised {c.normalise.value}; maps {c.map_px} px"
    )
    d = c.decode
    click.echo(
        f"decoding: quality > {d.threshold:g}, peaks {d.min_distance_px} px apart, width map x {d.width_scale_px:g} px, "
        f"{d.peaks} hypotheses a frame (--hypotheses)"
    )


@click.command(
    "train-ggcnn",
    epilog="Examples:\n\n\b\n"
    "  graspbag train-ggcnn ~/data/cornell -o ggcnn-f0.onnx --split object --fold 0\n"
    "  graspbag train-ggcnn cornell.mcap -o ggcnn-d.onnx --input depth --epochs 50\n\n"
    "The result is an ONNX of the GG-CNN convention, run like any other (--model ggcnn-f0.onnx); its "
    "metadata names the split, fold and held-out half, so evaluate matches it to its test fold.",
)
@click.argument("data", type=click.Path(exists=True, path_type=Path))
@click.option(
    "-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path), help="ONNX to write."
)
@click.option(
    "--input", "channels", type=CHANNELS, default="rgb", show_default=True, help="What the network sees."
)
@click.option("--split", type=SPLITS, default="image", show_default=True)
@click.option(
    "--fold", default=0, show_default=True, help="Test fold (left out of training); -1: every image."
)
@click.option(
    "--holdout",
    type=click.IntRange(0, HALVES - 1),
    default=None,
    help="Nested CV: the held-out half (object-wise).",
)
@click.option(
    "--input-px", default=128, show_default=True, help="Input side = output side (a multiple of 8)."
)
@click.option(
    "--crop-px", default=300, show_default=True, help="Crop at 480 rows (graspbag's standard crop)."
)
@click.option("--epochs", default=20, show_default=True)
@click.option("--batch-size", default=8, show_default=True)
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--width", default=16, show_default=True, help="Channels of the first layer.")
@click.option("--seed", default=0, show_default=True)
@click.option(
    "--rotation",
    default=60.0,
    show_default=True,
    help="Largest augmentation rotation, degrees (180: every turn).",
)
@click.option("--flip", is_flag=True, help="Mirror half of the augmented copies left-right.")
@click.option(
    "--init",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Start from the weights of a train-ggcnn ONNX (pretrained on synthetic data, say) [default: random].",
)
@force_option
def train_ggcnn(
    data: Path,
    output: Path,
    channels: str,
    split: str,
    fold: int,
    holdout: int | None,
    input_px: int,
    crop_px: int,
    epochs: int,
    batch_size: int,
    lr: float,
    width: int,
    seed: int,
    rotation: float,
    flip: bool,
    init: Path | None,
    force: bool,
) -> None:
    """Train a GG-CNN-style single-grasp network (written here) on DATA and export it as an ONNX of
    the GG-CNN convention: the anchor the paper's multi-hypothesis model is compared against."""
    from graspbag.datasets.cornell_mcap import load_dataset
    from graspbag.datasets.splits import SplitKind
    from graspbag.errors import refuse_to_overwrite
    from graspbag.model.ggcnn import QualityTrainConfig, train_and_export
    from graspbag.model.graspmaps import Channels
    from graspbag.model.training import split_samples

    refuse_to_overwrite(output, force)
    config = QualityTrainConfig(
        input_px=input_px, crop_px=crop_px, channels=Channels(channels), epochs=epochs, batch_size=batch_size,
        lr=lr, width=width, seed=seed, rotation_deg=rotation, flip=flip,
    )  # fmt: skip
    samples = load_dataset(data).samples
    train = split_samples(samples, SplitKind(split), fold, 0, holdout).train
    provenance = {
        "split": split,
        "fold": fold,
        "data": data.name,
        **({"holdout": holdout} if holdout is not None else {}),
        **({"init": init.name} if init is not None else {}),
    }
    seconds = train_and_export(
        train,
        output,
        config,
        provenance,
        lambda e, loss: click.echo(f"epoch {e + 1}/{epochs}: loss {loss:.4f}"),
        init,
    )
    click.echo(f"wrote {output}: {len(train)} training images, {seconds:.0f} s")
