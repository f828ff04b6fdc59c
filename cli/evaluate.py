"""``graspbag evaluate``: top-1, lower and upper accuracy on a dataset (paper Tables 1 and 2), or an
output of ``graspbag run`` scored against the labels it carries."""

from __future__ import annotations

from pathlib import Path

import click

from graspbag.datasets.splits import HALVES
from graspbag.io.files import write_atomic

from .model import SPLITS
from .options import (
    device_option,
    engine_option,
    force_option,
    hypotheses_option,
    json_file_option,
    markdown_option,
    max_opening_option,
    mcap_option,
    model_option,
    precision_option,
    refit_option,
    require_precision,
    tta_option,
)


@click.command(
    epilog="Examples:\n\n\b\n"
    "  graspbag evaluate --oracle ~/data/cornell --split image --fold all\n"
    "  graspbag evaluate data/synth --model m5-f0.pt --model m5-f1.pt --split shape --fold all --json out.json\n"
    "  graspbag evaluate data/synth --figures figs/ --mcap eval.mcap   # the demo model\n\n"
    "Each model is used for the fold it was trained for (its checkpoint says which).",
)
@click.argument("data", type=click.Path(exists=True, path_type=Path))
@model_option(multiple=True, onnx=True)
@click.option(
    "--oracle", is_flag=True, help="Evaluate decode(encode(ground truth)): the representation's ceiling."
)
@click.option(
    "--split", type=SPLITS, default=None, help="Default: the model's own split (image for --oracle)."
)
@click.option(
    "--fold",
    default=None,
    help="A fold number, 'all', or with --holdout 'estimate' (the held-out half). Default: the model's "
    "own fold (all for --oracle; estimate for a model trained on all of a held-out half's complement).",
)
@click.option(
    "--holdout",
    type=click.IntRange(0, HALVES - 1),
    default=None,
    help="Nested cross-validation: the half of the objects held out (default: the model's own); "
    "--fold then picks inner folds of the rest, or the held-out half itself.",
)
@click.option(
    "--whole", is_flag=True, help="Evaluate every image of DATA, with no split (data the model never saw)."
)
@click.option(
    "--every-fold",
    is_flag=True,
    help="Use the one --model for every fold's test images: it was trained on none of DATA "
    "(synthetic data only, say), so it can be compared fold by fold with models that were.",
)
@click.option(
    "--score",
    type=click.Choice(["nll", "peak", "template", "consensus", "learned", "local"]),
    default="template",
    show_default=True,
    help="Ranking score for top-1 (top-1 under every score is reported too; learned: for models that "
    "carry a learned ranking).",
)
@refit_option
@click.option(
    "--batch-size",
    type=int,
    default=None,
    help="Images per forward pass [default: 8 on the CPU, at most 16 inputs a pass with test-time views "
    "(x4: 4 images, x8: 2); 32 on CUDA].",
)
@json_file_option("Write the results as JSON.")
@markdown_option("Write the table as Markdown.")
@click.option(
    "--figures",
    type=click.Path(file_okay=False, path_type=Path),
    help="Save PNG figures of predictions here.",
)
@click.option("--figures-count", default=12, show_default=True, help="How many images get a figure.")
@mcap_option("Write predictions against ground truth as MCAP for the viewer.")
@max_opening_option
@tta_option
@hypotheses_option
@click.option(
    "--tta-pool/--tta-average",
    default=True,
    show_default=True,
    help="With --tta N > 1: rank all M x N mapped-back hypotheses together (as graspbag run does; lower "
    "and upper limits are then over M x N), or average each head's maps over the transforms and rank M.",
)
@device_option
@precision_option()
@engine_option(
    "Forward pass (the figures in the docs: fused; auto: as graspbag run's, at --precision):", auto=True
)
@force_option
def evaluate(
    data: Path,
    models: tuple[Path, ...],
    oracle: bool,
    split: str | None,
    fold: str | None,
    holdout: int | None,
    whole: bool,
    every_fold: bool,
    score: str,
    refit_no_grasp: bool | None,
    batch_size: int | None,
    json_path: Path | None,
    markdown: Path | None,
    figures: Path | None,
    figures_count: int,
    mcap_path: Path | None,
    max_opening_px: float | None,
    tta: int | None,
    hypotheses: int | None,
    tta_pool: bool,
    device: str,
    precision: str,
    engine: str,
    force: bool,
) -> None:
    """Top-1, lower- and upper-limit accuracy on DATA (paper Tables 1 and 2), per fold and mean; or,
    when DATA is an output of graspbag run, its hypotheses scored against the labels it carries."""
    from graspbag.errors import ConfigError
    from graspbag.review.evaluation import EvalRequest, run_evaluation
    from graspbag.review.scoring import is_run_output

    if is_run_output(data):
        _score_output(data, models, oracle, json_path, markdown, force)
        return

    if oracle and models:
        raise click.UsageError("--oracle and --model exclude each other")
    if fold is not None and fold not in ("all", "estimate") and not fold.isdigit():
        raise click.BadParameter(f"{fold!r}: a fold number (0, 1, ...), all or estimate", param_hint="--fold")
    require_precision(device, precision, engine)
    try:
        report, notes = run_evaluation(
            EvalRequest(
                data,
                tuple(models),
                oracle=oracle,
                split=split,
                fold=fold,
                holdout=holdout,
                whole=whole,
                every_fold=every_fold,
                score=score,
                refit_no_grasp=refit_no_grasp,
                batch_size=batch_size,
                device=device,
                precision=precision,
                engine=engine,
                max_opening_px=max_opening_px,
                tta=tta,
                hypotheses=hypotheses,
                tta_pool=tta_pool,
                figures=figures,
                figures_count=figures_count,
                mcap_path=mcap_path,
                force=force,
            ),
            progress=lambda n: None,
        )
    except ConfigError as err:
        if "--fold" in str(err):
            raise click.BadParameter(str(err), param_hint="--fold") from err
        if "--whole" in str(err):  # a final model without --whole: the options, not the data
            raise click.UsageError(str(err)) from err
        raise
    for line in notes:
        click.echo(line)
    click.echo(report.markdown())
    if json_path:
        from graspbag.review.evaluation import write_json

        write_json(report, json_path)
        click.echo(f"wrote {json_path}")
    if markdown:
        write_atomic(markdown, report.markdown() + "\n", "report")
        click.echo(f"wrote {markdown}")


def _score_output(
    data: Path,
    models: tuple[Path, ...],
    oracle: bool,
    json_path: Path | None,
    markdown: Path | None,
    force: bool,
) -> None:
    """``evaluate OUT.mcap``: what the run wrote, scored without running again."""
    import json

    from graspbag.errors import refuse_to_overwrite
    from graspbag.review.scoring import score_output

    if models or oracle:
        raise click.UsageError(
            f"{data} is an output of graspbag run: it is scored as it is (drop --model/--oracle), or "
            "evaluate the recording it was made from"
        )
    for path in (json_path, markdown):
        refuse_to_overwrite(path, force)
    scored = score_output(data)
    if not scored.total.frames:
        raise click.UsageError(
            f"{data}: no frame of this output is labelled (label topics: graspbag.GraspLabels or "
            "graspbag.CornellLabel, copied from its input); run graspbag run on a labelled recording"
        )
    click.echo(f"{data}: {scored.total.frames} labelled frames, {scored.unlabelled_frames} unlabelled")
    for line in scored.problems.lines():
        click.echo(f"labels: {line}", err=True)
    click.echo(scored.markdown())
    if json_path:
        write_atomic(json_path, json.dumps(scored.as_dict(), indent=2) + "\n", "report")
        click.echo(f"wrote {json_path}")
    if markdown:
        write_atomic(markdown, scored.markdown() + "\n", "report")
        click.echo(f"wrote {markdown}")
