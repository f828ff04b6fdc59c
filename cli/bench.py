"""``graspbag bench``: speed measurements printed as figures, one JSON object last with ``--json``."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import click

from graspbag.io.choices import Compression, Heatmaps, values
from graspbag.model.config import BACKBONES

from .options import (
    FC,
    ModelRef,
    batch_size_by_device_option,
    engine_option,
    for_the_run_path,
    json_flag,
    model_option,
    precision_option,
    require_precision,
    tta_option,
)

_precision = click.option(
    "--precision",
    type=click.Choice(["auto", "fp32", "bf16", "fp16", "int8", "all"]),
    default="auto",
    show_default=True,
    help="auto: the device's default (bf16 on CPUs with native bf16, fp16 on CUDA, else fp32); all: every "
    "one of fp32, bf16 and int8 the device computes, in one run (int8: the model calibrated on the bench's "
    "own inputs unless it carries an int8 network); one the device lacks is reported as skipped, with the "
    "reason.",
)


def _scene(help_text: str) -> Callable[[FC], FC]:
    """``--scene``: the generated frames' kind."""
    return click.option(
        "--scene",
        type=click.Choice(["textured", "cornell"]),
        default="textured",
        show_default=True,
        help=help_text,
    )


_SCENES = (
    "The generated frames: synthetic objects on the demo model's textured backgrounds, or on the "
    "Cornell-like table of graspbag synth --scene cornell (the images cornell-sample is for)."
)


def _capability(r: dict[str, object]) -> str:
    """The CPU's generation and vector capability, for a bench's first line (``family 25 model 1, Zen
    3; CPU capability AVX2``): figures differ between generations that share a model name."""
    machine = r["machine"]
    assert isinstance(machine, dict)
    family = machine.get("cpu_family")
    generation = f"family {family} model {machine.get('cpu_model_number')}" if family is not None else ""
    if machine.get("cpu_generation") and not str(machine["cpu_generation"]).startswith("family"):
        generation += f", {machine['cpu_generation']}"
    return (f"{generation}; " if generation else "") + f"CPU capability {machine['cpu_capability']}"


def _skipped(r: dict[str, object], as_json: bool) -> bool:
    """Print what a bench skipped and why; True when it timed nothing (exit 0 all the same)."""
    skipped = r.get("skipped") or {}
    assert isinstance(skipped, dict)
    for precision, reason in skipped.items():
        click.echo(f"skipped {precision}: {reason}")
    if r.get("measured"):
        return False
    if as_json:
        click.echo(json.dumps(r))
    return True


@click.group()
def bench() -> None:
    """Measure speed on this machine (figures for the README, never asserted in tests)."""


@bench.command(
    "ranking",
    epilog="Examples:\n\n\b\n  graspbag bench ranking\n  graspbag bench ranking --map-px 64\n"
    "  graspbag bench ranking --json --repeats 50\n"
    "  graspbag bench ranking --model cornell-sample-x4 --scene cornell",
)
@click.option(
    "--model",
    "model",
    type=ModelRef(),
    default=None,
    help="Rank this model's own maps of generated frames (--scene) at 1, 4 and 8 test-time views, with "
    "its own ranking (score, gate, refit), instead of synthetic maps: demo, cornell-sample, "
    "cornell-sample-x4 or a checkpoint.",
)
@_scene("With --model, the frames whose maps are ranked. " + _SCENES)
@click.option("--batch-size", default=8, show_default=True, help="Frames ranked together.")
@click.option("--repeats", default=20, show_default=True, help="Timed repeats (median reported).")
@click.option("--warmup", default=3, show_default=True, help="Untimed warm-up calls.")
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="Where the maps start (ranking runs on the CPU; a CUDA device adds the copy back).",
)
@click.option("--noise", default=0.01, show_default=True, help="Std of the noise added to the test maps.")
@click.option(
    "--map-px",
    default=128,
    show_default=True,
    type=click.IntRange(16, 512),
    help="Side of the maps: 128 is the paper model's (256 px input), 64 the shipped models' (128 px).",
)
@json_flag
def ranking(
    model: Path | None,
    scene: str,
    batch_size: int,
    repeats: int,
    warmup: int,
    device: str,
    noise: float,
    map_px: int,
    as_json: bool,
) -> None:
    """Time batched GMM ranking per frame for 1, 5, 10, 20 and 40 hypotheses, and each ranking score
    alone (20 and 40: M = 5 at 4 and 8 test-time transforms ranked together); with --model, on that
    model's own maps at 1, 4 and 8 views a frame."""
    if model is not None:
        _model_ranking(model, scene, batch_size, repeats, warmup, as_json)
        return
    from graspbag.bench.ranking import bench_ranking

    result = bench_ranking(
        batch_size=batch_size, map_px=map_px, repeats=repeats, warmup=warmup, device=device, noise=noise
    )
    r = result.as_dict()
    click.echo(
        f"GMM ranking, {result.map_px}x{result.map_px} maps, batch {result.batch_size}, "
        f"{result.threads} threads, {result.device} ({r['machine']['cpu']}, {_capability(r)})"  # type: ignore[index]
    )
    for m, ms in result.ms_per_frame.items():
        each = ", ".join(f"{s} {v[m]:.3f}" for s, v in result.score_ms_per_frame.items())
        click.echo(
            f"  M = {m:2d}: {ms:7.3f} ms/frame  ({result.iterations[m]} EM iterations; the score alone: {each} ms)"
        )
    if as_json:
        click.echo(json.dumps(r))


def _model_ranking(
    model: Path, scene: str, batch_size: int, repeats: int, warmup: int, as_json: bool
) -> None:
    from graspbag.bench.ranking import bench_model_ranking

    result = bench_model_ranking(model, scene, batch_size=batch_size, repeats=repeats, warmup=warmup)
    r = result.as_dict()
    click.echo(f"{result.headline()}; {result.threads} threads ({r['machine']['cpu']}, {_capability(r)})")  # type: ignore[index]
    click.echo("\n".join(result.lines()))
    if as_json:
        click.echo(json.dumps(r))


@bench.command(
    "model",
    epilog="Examples:\n\n\b\n  graspbag bench model --json\n  graspbag bench model --precision fp32 --batch-size 1",
)
@click.option("--batch-size", default=4, show_default=True)
@_precision
@click.option("--hypotheses", default=10, show_default=True)
@click.option(
    "--backbone",
    type=click.Choice(BACKBONES),
    default="resnet50",
    show_default=True,
    help="The FCRN's encoder (resnet50: the paper's; the bare ResNet-50 is timed beside it either way).",
)
@click.option(
    "--encoder-stages",
    type=click.Choice(["3", "4"]),
    default="4",
    show_default=True,
    help="The encoder cut: 4 at stride 32 (the paper), 3 at stride 16 (the shipped models).",
)
@click.option("--input-px", default=256, show_default=True)
@click.option("--channels-last/--no-channels-last", default=True, show_default=True)
@engine_option(
    "How every timed module runs (the same for all of them; with openvino or all, fused, and the FCRN in "
    "the peer runtimes too; auto: as all, and what run --engine auto chooses for this network here, "
    "against the best of all in the same run):",
    every=True,
    auto=True,
)
@click.option("--repeats", default=5, show_default=True)
@click.option("--warmup", default=2, show_default=True)
@click.option("--device", default="auto", show_default=True)
@json_flag
def model(
    batch_size: int,
    precision: str,
    hypotheses: int,
    backbone: str,
    encoder_stages: str,
    input_px: int,
    channels_last: bool,
    engine: str,
    repeats: int,
    warmup: int,
    device: str,
    as_json: bool,
) -> None:
    """ResNet-50 FCRN (M heads) against a bare ResNet-50, and the fast decoder against the naive one."""
    from graspbag.bench.model import bench_model

    r = bench_model(
        batch_size=batch_size,
        precision=precision,
        hypotheses=hypotheses,
        backbone=backbone,
        encoder_stages=int(encoder_stages),
        input_px=input_px,
        channels_last=channels_last,
        engine=engine,
        repeats=repeats,
        warmup=warmup,
        device=device,
    )
    if _skipped(r, as_json):
        return
    precision = r["precision"]
    click.echo(
        f"{r['device_name']} ({r['device']}, {r['threads']} threads, {_capability(r)}), {precision}, "
        f"batch {batch_size}, {input_px} px, {engine} engine"
    )
    click.echo(f"  ResNet-50 forward     {r['resnet50_ms_per_frame']:9.2f} ms/frame")
    click.echo(
        f"  FCRN M={hypotheses:<3d} forward    {r['fcrn_ms_per_frame']:9.2f} ms/frame  ({backbone}) "
        f"({r['ratio']:.2f}x ResNet-50)"
    )
    click.echo(f"  decoder, fast form    {r['decoder_fast_ms']:9.2f} ms/frame")
    click.echo(
        f"  decoder, naive form   {r['decoder_naive_ms']:9.2f} ms/frame  ({r['decoder_speedup']:.2f}x slower)"
    )
    if engine != "eager":
        click.echo(
            f"  decoder, naive, eager {r['decoder_naive_eager_ms']:9.2f} ms/frame  "
            f"({r['decoder_speedup_vs_eager_naive']:.2f}x slower than the fast {engine} decoder)"
        )
    for p, ms in r["fcrn_ms_per_frame_by_precision"].items():
        if p != precision:
            click.echo(
                f"  FCRN forward, {p:<7} {ms:9.2f} ms/frame  ({r['speedup_over_first'][p]:.2f}x {precision})"
            )
    for name, each in r["fcrn_ms_per_frame_by_engine"].items():
        for p, ms in each.items() if name != "fused" else ():
            ratio = r["speedup_over_fused_fp32"].get(f"{name} {p}")
            against = f"{ratio:.2f}x fused fp32" if ratio is not None else "fused fp32 not measured"
            click.echo(f"  FCRN forward, {name} {p:<5} {ms:9.2f} ms/frame  ({against})")
    if r.get("auto"):
        a = r["auto"]
        click.echo(
            f"  auto chose {a['choice']['engine']} {a['choice']['precision']}: {a['ms_per_frame']:.2f} ms/frame "
            f"in these turns, {a['of_best']:.2f}x the best of its candidates ({a['best']}; of every engine "
            f"timed: {a['best_of_all']})"
        )
    for p, why in r["skipped"].items():
        click.echo(f"  skipped {p}: {why}")
    if as_json:
        click.echo(json.dumps(r))


@bench.command(
    "pipeline",
    epilog="Examples:\n\n\b\n  graspbag bench pipeline --json\n  graspbag bench pipeline --model m5.pt --batch-size 16",
)
@model_option()
@click.option(
    "--frames", default=64, show_default=True, help="Frames in the generated 640x480 JPEG recording."
)
@batch_size_by_device_option
@_precision
@click.option("--device", default="auto", show_default=True)
@click.option("--repeats", default=3, show_default=True, help="Pipeline runs (the best is reported).")
@click.option(
    "--paper-model",
    is_flag=True,
    help="Time the paper's ResNet-50 FCRN with M = 10: the model `graspbag bench paper-model` "
    "cached (maps like a trained model's), else random weights (the same forward speed, noise maps).",
)
@engine_option("How the forward pass runs, in both measurements:", every=True)
@click.option(
    "--io-threads",
    "io_threads",
    default="1,2",
    show_default=True,
    help="Output-stage thread counts to time, comma-separated.",
)
@click.option("--heatmaps", type=click.Choice(values(Heatmaps)), default="all", show_default=True)
@click.option("--compression", type=click.Choice(values(Compression)), default="lz4", show_default=True)
@click.option(
    "--full-decode", is_flag=True, help="Decode the JPEG frames at full size (graspbag run --full-decode)."
)
@_scene(_SCENES)
@tta_option
@click.option(
    "--in-flight",
    "in_flight",
    default=None,
    help="run --in-flight for the OpenVINO runs: batches through the network at once; several, "
    "comma-separated, each timed in the same turns (an A/B) [default: the run's own].",
)
@json_flag
def pipeline(
    models: Path | None,
    frames: int,
    batch_size: int | None,
    precision: str,
    device: str,
    repeats: int,
    paper_model: bool,
    engine: str,
    io_threads: str,
    heatmaps: str,
    compression: str,
    full_decode: bool,
    scene: str,
    tta: int | None,
    in_flight: str | None,
    as_json: bool,
) -> None:
    """graspbag run's frames/s on a generated recording against the model's forward-only frames/s."""
    for_the_run_path()  # as graspbag run has them: both measurements run under the same settings
    from graspbag.bench.pipeline import bench_pipeline

    r = bench_pipeline(
        models,
        frames=frames,
        batch_size=batch_size,
        precision=precision,
        device=device,
        repeats=repeats,
        paper_model=paper_model,
        engine=engine,
        io_threads=_counts(io_threads, "--io-threads", "output-stage threads"),
        heatmaps=heatmaps,
        compression=compression,
        full_decode=full_decode,
        scene=scene,
        tta=tta,
        in_flight=() if in_flight is None else _counts(in_flight, "--in-flight", "batches in flight"),
    )
    if _skipped(r, as_json):
        return
    precision = r["precision"]
    click.echo(
        f"{r['device_name']} ({r['device']}, {r['threads']} threads, {_capability(r)}), {precision}, "
        f"batch {r['batch_size']}, {r['tta']} test-time transform(s) per frame, "
        f"{frames} frames 640x480 JPEG ({scene} scenes), {engine} engine; maps from a {r['maps_from']}"
    )
    click.echo(f"  model forward only  {r['model_fps']:8.1f} frames/s")
    click.echo(
        f"  graspbag run        {r['pipeline_fps']:8.1f} frames/s  ({100 * r['ratio']:.0f}% of forward-only, "
        "the median over runs of each run's ratio to the forward pass timed just before and after it)"
    )
    for n, fps in r["io_threads_fps"].items():
        click.echo(
            f"    with {n} output-stage thread(s): {fps:8.1f} frames/s ({100 * r['io_threads_ratio'][n]:.0f}%)"
        )
    for stage, v in r["latency_ms"].items():
        click.echo(f"    {stage:<11} p50 {v['p50']:8.2f} ms  p95 {v['p95']:8.2f} ms")
    click.echo(
        f"  CPU time outside the network: {r['overhead_cpu_ms_per_frame']:.2f} ms per frame "
        f"(the machine now: {r['yardstick_jpeg_decode_ms']:.2f} ms to decode one frame alone; "
        f"OMP_WAIT_POLICY {r['omp_wait_policy']}, {r['compression']} chunks)"
    )
    for stage, ms in r["overhead_cpu_ms_by_stage"].items():
        click.echo(f"    {stage:<24} {ms:7.3f} ms")
    for i, (p, f) in enumerate(r["by_precision"].items()):
        if i > 0:  # the first is the figures above
            click.echo(
                f"  {p}: graspbag run {f['pipeline_fps']:8.1f} frames/s, forward only {f['model_fps']:8.1f} "
                f"({100 * f['ratio']:.0f}%), CPU outside the network {f['overhead_cpu_ms_per_frame']:.2f} ms/frame"
            )
    if (a := r.get("auto")) and a["of_best"] is not None:
        click.echo(f"  auto picks {a['choice']['engine']} {a['choice']['precision']} here: {a['of_best']:.2f}x "
                   f"the run frames/s of the best of its candidates ({a['best']})")  # fmt: skip
    for p, ab in r["in_flight_paired"].items():
        click.echo(
            f"  {p} against the first, turn by turn: {ab['geomean']:.3f}x frames/s (geometric mean), "
            f"faster in {ab['turns_won']} of {len(ab['per_turn'])} turns"
        )
    for p, why in r["skipped"].items():
        click.echo(f"  skipped {p}: {why}")
    if as_json:
        click.echo(json.dumps(r))


@bench.command(
    "precision",
    epilog="Examples:\n\n\b\n  graspbag bench precision --json\n  graspbag bench precision --model m5.pt --data data/synth",
)
@model_option()
@click.option(
    "--data",
    type=click.Path(exists=True),
    default=None,
    help="Evaluation set (default: a fresh synthetic one, seed 77).",
)
@click.option(
    "--recording",
    type=click.Path(exists=True),
    default=None,
    help="Recording (default: the shipped fixture).",
)
@click.option(
    "--precision",
    type=click.Choice(["auto", "bf16", "fp16", "int8"]),
    default="auto",
    show_default=True,
    help="The reduced precision compared with fp32 (auto: fp16 on CUDA, bf16 on the CPU; int8 needs a "
    "--model exported with graspbag export --int8); one the device "
    "lacks is reported as skipped, with the reason.",
)
@click.option(
    "--generated-frames",
    default=160,
    show_default=True,
    help="Also compare on a generated 640x480 JPEG recording of this many frames (0: skip).",
)
@click.option("--device", default="auto", show_default=True)
@json_flag
def precision_cmd(
    models: Path | None,
    data: str | None,
    recording: str | None,
    precision: str,
    generated_frames: int,
    device: str,
    as_json: bool,
) -> None:
    """Top-1 grasps in reduced precision against fp32, and the evaluation accuracy in both."""
    from graspbag.bench.precision import bench_precision

    r = bench_precision(
        models, data, recording, precision=precision, device=device, synthetic_frames=generated_frames
    )
    if _skipped(r, as_json):
        return
    precision = r["precision"]
    click.echo(f"{precision} against fp32 on {r['device']} ({r['machine']['cpu']}, {_capability(r)})")
    click.echo(
        f"  evaluation set: {r['eval_images']} images, top-1 agreement {100 * r['eval_agreement']:.1f}%, "
        f"top-1 {100 * r['eval_top1_fp32']:.1f}% (fp32) vs {100 * r[f'eval_top1_{precision}']:.1f}% "
        f"({precision}), {r['eval_top1_delta_points']:+.1f} points"
    )
    click.echo(
        f"  recording: {r['recording_frames']} frames, top-1 agreement {100 * r['recording_agreement']:.1f}%"
    )
    if generated_frames:
        click.echo(
            f"  generated recording: {r['generated_recording_frames']} frames, top-1 agreement "
            f"{100 * r['generated_recording_agreement']:.1f}%"
        )
    if as_json:
        click.echo(json.dumps(r))


@bench.command(
    "fleet",
    epilog="Examples:\n\n\b\n  graspbag bench fleet\n  graspbag bench fleet --json --no-ray --frames 24",
)
@model_option()
@click.option("--frames", default=48, show_default=True, help="Frames per synthetic recording.")
@click.option("--recordings", default=4, show_default=True, help="Recordings in the fleet.")
@click.option("--ray/--no-ray", default=True, show_default=True, help="Also time a local Ray cluster.")
@json_flag
def fleet(models: Path | None, frames: int, recordings: int, ray: bool, as_json: bool) -> None:
    """The same recordings through each executor (one process, 1 and 2 worker processes, Ray), and 1, 2, 4,
    8 copies of a recording: frames/s, each executor's fixed cost, and linearity in frames."""
    for_the_run_path()
    from graspbag.bench.fleet import bench_fleet

    if ray:
        try:
            import ray as _ray  # noqa: F401
        except ImportError as err:
            raise click.UsageError("Ray is not installed: pip install -e '.[ray]', or pass --no-ray") from err
    result = bench_fleet(models, frames=frames, recordings=recordings, ray=ray)
    click.echo(
        f"{recordings} recordings x {frames} frames (640x480 JPEG), model load {result['model_load_s']} s, {result['cpu']}"
    )
    for name, r in result["executors"].items():
        click.echo(
            f"  {name:12s} {r['frames_per_s']:7.1f} frames/s, {r['wall_s']:6.1f} s wall, executor overhead {r['overhead_s']:5.1f} s"
        )
    click.echo(
        "  copies of one recording (s): " + ", ".join(f"{k}: {v}" for k, v in result["copies_wall_s"].items())
    )
    click.echo(f"  s per copy, 8 copies against 1: {result['linearity']}")
    if as_json:
        click.echo(json.dumps(result))


@bench.command(
    "paper-model",
    epilog="Examples:\n\n\b\n  graspbag bench paper-model\n  graspbag bench paper-model --device cuda --force",
)
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), help="Default: the cache.")
@click.option(
    "--steps",
    default=None,
    type=int,
    help="Training steps (batch 5; about 17 minutes on 2 CPU cores).  [default: 740]",
)
@click.option("--device", default="auto", show_default=True)
@click.option("--force", is_flag=True, help="Make it again though it exists.")
def paper_model(output: Path | None, steps: int | None, device: str, force: bool) -> None:
    """Make, once, the paper-size model that `bench pipeline --paper-model` ranks the maps of: the
    ResNet-50 FCRN with M = 10 trained a few minutes on synthetic data (for timing, not for grasping).
    It is cached in $GRASPBAG_CACHE_DIR or ~/.cache/graspbag."""
    from graspbag.bench.papermodel import PAPER_MODEL_STEPS, make_paper_model, paper_model_path
    from graspbag.model.training import StepEvent

    target = output or paper_model_path()
    if target.exists() and not force:
        click.echo(f"{target} exists (pass --force to make it again)")
        return
    total = steps or PAPER_MODEL_STEPS

    done = [0]

    def report(event: object) -> None:
        if isinstance(event, StepEvent):
            done[0] += 1
            if done[0] % 20 == 0:
                click.echo(f"  step {done[0]}/{total}, loss {event.loss:.1f}", err=True)

    path = make_paper_model(target, steps=total, device=device, callback=report)
    click.echo(f"wrote {path}")


@bench.command(
    epilog="Examples:\n\n\b\n  graspbag bench startup\n  graspbag bench startup --json --warm 3",
)
@click.option(
    "--recording",
    type=click.Path(exists=True, path_type=Path),
    help="Default: the shipped fixture (what a bare graspbag run reads).",
)
@model_option()
@click.option(
    "--warm", default=2, show_default=True, help="Warm processes after the cold one (median reported)."
)
@engine_option(
    "The runs' forward pass (openvino: the cold run converts and compiles, warm ones read the cache):"
)
@precision_option(default="auto", auto=True)
@json_flag
def startup(
    recording: Path | None, models: Path | None, warm: int, engine: str, precision: str, as_json: bool
) -> None:
    """Time graspbag's start in fresh processes: graspbag run on a recording, cold (every compile cache
    empty, as on a fresh install) then warm, with the imports, model load, first frame and whole
    recording of each."""
    from graspbag.bench.startup import bench_startup

    require_precision("cpu", precision, engine)  # the runs are on the CPU: refused here, not in them
    r = bench_startup(recording, models, warm, engine, precision)
    click.echo(
        f"graspbag startup on {r['machine']['cpu']} ({_capability(r)}), {r['recording']}, {engine} engine, "
        f"{precision}"
    )
    for row in r["runs"]:
        click.echo(
            f"  {row['state']:<4}  graspbag run {row['graspbag_run_s']:6.2f} s   | probe: import {row['import_s']:5.2f} s, "
            f"model {row['model_load_s']:5.2f} s, first frame {row['first_frame_s']:5.2f} s, "
            f"{row['frames']} frames {row['whole_recording_s']:5.2f} s"
        )
    click.echo(f"  first run / second run: {r['first_over_second']}")
    if as_json:
        click.echo(json.dumps(r))


def _counts(text: str, option: str, what: str) -> tuple[int, ...]:
    """``1,2`` → (1, 2): the comma-separated counts an option times in turns; anything else, or a count
    under 1, is a usage error."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or min(values) < 1:
        raise click.BadParameter(f"{text!r}: {what}, at least 1 each, comma-separated", param_hint=option)
    return values
