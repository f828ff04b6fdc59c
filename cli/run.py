"""``graspbag run``: recordings in, annotated MCAP out."""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click

from graspbag.io.choices import Compression, Copy, Heatmaps, values

from .info import describe_loss
from .options import (
    ProgressLines,
    batch_size_by_device_option,
    device_option,
    engine_option,
    for_the_run_path,
    force_option,
    hypotheses_option,
    in_flight_option,
    max_opening_option,
    model_option,
    on_a_terminal,
    precision_option,
    refit_option,
    require_precision,
    tta_option,
    viewer_option,
)

EXIT_CODES = (
    "Exit codes: 0 every frame processed; 1 error (bad input or output, message on stderr); 2 usage error; "
    "3 finished, but some frames failed (error records in the output) or the input was damaged (what "
    "was skipped is on stderr and in the summary), or nothing could be read; 4 interrupted (Ctrl-C, "
    "SIGTERM): the output is valid and marked incomplete, or, after a second signal, no output was left."
)


def _fixture() -> Path:
    from graspbag.datasets.fixtures import shipped_fixture

    return shipped_fixture()


def _parse_roi(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[int, int, int] | None:
    if value is None:
        return None
    try:
        x0, y0, side = (int(v) for v in value.split(","))
    except ValueError as err:
        raise click.BadParameter("expected X0,Y0,SIDE, three integers", ctx, param) from err
    if x0 < 0 or y0 < 0 or side < 2:
        raise click.BadParameter(f"{value}: X0 and Y0 must be >= 0 and SIDE >= 2 pixels", ctx, param)
    return (x0, y0, side)


def _parse_time(ctx: click.Context, param: click.Parameter, value: float | None) -> int | None:
    if value is None:
        return None
    from graspbag.errors import ConfigError
    from graspbag.run.config import finite_seconds_to_ns

    try:
        return finite_seconds_to_ns(value, f"--{param.name}")
    except ConfigError as err:
        raise click.BadParameter(str(err), ctx, param) from err


class _Signals:
    """SIGINT and SIGTERM during a run: the first cancels (the output is finished, valid and marked
    incomplete), the second aborts (no output is left)."""

    def __init__(self, cancel: Any) -> None:
        self.cancel, self.count = cancel, 0
        self.previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        self.count += 1
        name = signal.Signals(signum).name
        if self.count == 1:
            self.cancel.cancel(f"interrupted by {name}")
            click.echo(f"\n{name}: finishing the output (again to abort and leave no output)", err=True)
        else:
            self.cancel.abort(f"aborted by a second {name}")

    def __enter__(self) -> _Signals:
        if threading.current_thread() is not threading.main_thread():
            return self  # signals reach the main thread only (a test runner's worker thread)
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)


@click.command(
    epilog="Examples:\n\n\b\n  graspbag run                        # the shipped fixture with the demo model\n"
    "  graspbag run pick.mcap -o pick.graspbag.mcap --model m5.pt\n"
    "  graspbag run ~/bags/pick --topic /camera/color/image_raw --batch-size 16 --precision bf16\n"
    "  graspbag run run.bag --roi 200,100,300 --start 1700000000.5 --summary-json s.json\n\n"
    "  graspbag run ~/logs/week32 -o out/ --workers 2 --resume   # a fleet: every recording found\n"
    "  graspbag run --from runs.txt -o out/ --ray auto           # on an existing Ray cluster\n\n"
    "Several INPUTs, a directory of recordings (searched by content; a ROS 2 bag directory is one "
    "recording) or --from make a fleet: -o is then a directory with one <relative path>.graspbag.mcap per "
    "recording, fleet.json (written after each recording; --resume skips what is finished and unchanged) "
    "and fleet.md. With --ray, inputs and outputs must be paths every node of the cluster sees.\n\n"
    "Ctrl-C or SIGTERM stops the run and finishes a valid output marked incomplete; a second one aborts "
    "and leaves no output.\n\n" + EXIT_CODES + " A fleet: 0 all ok, 3 some damaged or failed, 1 none "
    "could run, 4 interrupted."
)
@click.argument("inputs", metavar="[INPUT]...", nargs=-1, type=click.Path(exists=True, path_type=Path))
@click.option(
    "-o",
    "--output",
    type=click.Path(path_type=Path),
    help="Output MCAP (default: INPUT's name + .graspbag.mcap, in the current directory); for a fleet, "
    "the output directory (default: graspbag-out).",
)
@click.option(
    "--from",
    "list_file",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="A file listing recordings, one path per line (a fleet).",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=None,
    help="Worker processes for a fleet, each holding the model once (CPU threads are split between them).",
)
@click.option(
    "--ray",
    "ray_address",
    is_flag=False,
    flag_value="",
    default=None,
    metavar="[ADDRESS]",
    help="Process the fleet as Ray actors: --ray alone starts a local Ray, --ray auto joins RAY_ADDRESS, or give an address (pip install -e '.[ray]').",
)
@click.option(
    "--resume",
    is_flag=True,
    help="A fleet: skip recordings whose fingerprint and finished output match fleet.json.",
)
@model_option(onnx=True)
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
    callback=_parse_roi,
    help="Square region of interest X0,Y0,SIDE in image pixels (default: the training crop, centred).",
)
@click.option(
    "--copy",
    type=click.Choice(values(Copy)),
    default=None,
    help="Input topics copied into the output: images (the default: the camera images and their labels), "
    "all (every topic: the whole recording plus the annotations) or none.",
)
@click.option(
    "--copy-input/--no-copy-input",
    default=None,
    help="The same as --copy images / --copy none.",
)
@click.option(
    "--start", type=float, callback=_parse_time, help="Start time, seconds since the epoch (log time)."
)
@click.option("--end", type=float, callback=_parse_time, help="End time, seconds since the epoch (log time).")
@click.option(
    "--score",
    type=click.Choice(["template", "nll", "peak", "consensus", "learned", "local"]),
    default="template",
    show_default=True,
    help="Ranking score (template: misfit to the re-rendered belief map, measured best; consensus: the "
    "mean misfit of a hypothesis and those that match it, the test-time transforms' agreement; learned: "
    "the log-odds that it is right, learned on synthetic scenes, for models that carry it; local: the "
    "template misfit over the fitted pixels only, faint mass elsewhere not counted).",
)
@engine_option(auto=True, default="auto")
@click.option(
    "--heatmaps",
    type=click.Choice(values(Heatmaps)),
    default="all",
    show_default=True,
    help="Heatmap topic: the valid hypotheses' maps, the top one's, or no heatmap topic.",
)
@click.option(
    "--full-decode",
    is_flag=True,
    help="Decode JPEG frames at their full size. By default a JPEG whose network crop needs fewer pixels "
    "is decoded at 1/2, 1/4 or 1/8 of its size (libjpeg-turbo's DCT scaling; the crop keeps at least the "
    "network's input size), and its heatmap is blended at that scale; the copied image is untouched.",
)
@click.option(
    "--labels",
    type=click.IntRange(min=0),
    default=3,
    show_default=True,
    help="Hypotheses labelled on the annotations topic, top-ranked first; the rest are drawn thin and "
    "unlabelled (at M x N hypotheses every label stacks into unreadable text). Every hypothesis stays on "
    "the hypotheses topic. 0: none.",
)
@click.option(
    "--compression",
    type=click.Choice(values(Compression)),
    default="lz4",
    show_default=True,
    help="MCAP chunk compression. The output is mostly JPEG bytes, which neither compresses: lz4 spends "
    "half to two thirds of zstd's CPU time for about 2 % more bytes.",
)
@click.option(
    "--io-threads",
    type=click.IntRange(min=1),
    default=None,
    help="Threads building the output messages [default: 1 on the CPU, where the network uses every core; the cores left over on CUDA, up to 8].",
)
@max_opening_option
@refit_option
@tta_option
@in_flight_option
@hypotheses_option
@click.option(
    "--depth-topic",
    help="Depth image topic (16UC1/mono16 millimetres, 32FC1 metres; ROS Image or foxglove.RawImage) "
    "paired with each colour frame by the nearest stamp, for ONNX models that see depth or RGB-D; a frame "
    "with no depth image within --depth-tolerance is an error record, never dropped.",
)
@click.option(
    "--depth-tolerance",
    type=click.FloatRange(min=0),
    default=20.0,
    show_default=True,
    help="With --depth-topic: the furthest, in milliseconds, a depth stamp may be from its colour frame's.",
)
@click.option(
    "--summary-json", type=click.Path(dir_okay=False, path_type=Path), help="Write the run summary as JSON."
)
@click.option(
    "--layout",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Also write a layout for the output (Image panels with the overlays, latency plot, hypotheses).",
)
@click.option(
    "--live",
    metavar="[HOST:]PORT",
    help="Also serve what is written, as it is written, over the Foxglove WebSocket protocol (open a "
    "Foxglove WebSocket connection in Foxglove or Lichtblick to ws://HOST:PORT); on 127.0.0.1 unless a host "
    "is named; 0 picks a free port. Needs pip install 'graspbag[live]'. The output file is unchanged.",
)
@click.option(
    "--live-wait",
    type=click.FloatRange(min=0),
    default=0.0,
    help="With --live: wait up to SECONDS for a first viewer before reading the input, so a short "
    "recording can be watched from its start [default: do not wait].",
)
@click.option(
    "--live-backlog",
    type=click.IntRange(min=1),
    default=64,
    show_default=True,
    help="With --live: messages queued per viewer; when a slow viewer's queue is full the oldest is "
    "dropped (the run never waits for a viewer).",
)
@viewer_option
@force_option
def run(**opts: Any) -> None:
    """Run grasp detection over every camera frame of INPUT (MCAP, ROS 1 bag, ROS 2 bag) into an annotated MCAP."""
    for_the_run_path()
    from graspbag.run.cancel import Cancel

    inputs, output = opts["inputs"], opts["output"]
    if opts["batch_size"] is not None and opts["batch_size"] < 1:
        raise click.BadParameter(f"must be at least 1, got {opts['batch_size']}", param_hint="--batch-size")
    if opts["start"] is not None and opts["end"] is not None and opts["start"] >= opts["end"]:
        raise click.BadParameter("--start must be before --end", param_hint="--start/--end")
    if output is not None and str(output) in ("", "."):
        raise click.BadParameter("the output path is empty", param_hint="-o/--output")
    fleet = (
        len(inputs) > 1
        or any(opts[k] for k in ("list_file", "workers", "resume"))
        or opts["ray_address"] is not None
    )
    fleet = fleet or any(p.is_dir() and not (p / "metadata.yaml").is_file() for p in inputs)
    if fleet and output is not None and output.exists() and not output.is_dir():
        raise click.BadParameter(
            f"{output}: with several recordings -o names a directory", param_hint="-o/--output"
        )
    if not opts["live"] and (opts["live_wait"] or opts["live_backlog"] != 64):
        raise click.UsageError("--live-wait and --live-backlog are for --live")
    if opts["live"] and fleet and (opts["workers"] or opts["ray_address"] is not None):
        raise click.UsageError(
            "--live serves from this process, and with --workers or --ray the recordings are written in "
            "other processes: run without them (the recordings then run here in turn, on one server)"
        )
    cancel = Cancel()
    # The handlers go in before torch is imported: a signal during start-up cancels, never a traceback.
    with _Signals(cancel), _live(opts) as live:
        opts["live_view"] = live
        sys.exit(_run_fleet(opts, cancel) if fleet else _run(opts, cancel))


@contextlib.contextmanager
def _live(opts: dict[str, Any]) -> Iterator[Any]:
    """``--live``: the server, started before the model loads (a bad address is a usage error, exit 2),
    stopped when the command ends."""
    if not opts["live"]:
        yield None
        return
    from graspbag.errors import ConfigError
    from graspbag.run.live import LiveView, parse_address

    try:
        live = LiveView(*parse_address(opts["live"]), wait_s=opts["live_wait"], backlog=opts["live_backlog"])
    except ConfigError as err:
        raise click.UsageError(str(err)) from err
    wait = f"; waiting up to {opts['live_wait']:g} s for a viewer" if opts["live_wait"] else ""
    click.echo(
        f"live: {live.address} (Foxglove or Lichtblick: open a Foxglove WebSocket connection){wait}", err=True
    )
    try:
        yield live
    finally:
        live.close()
        click.echo(f"live: served {live.clients} client(s); closed", err=True)


def _run_config(opts: dict[str, Any], input_path: Path, output: Path, force: bool) -> Any:
    """The RunConfig of the command line's options (a usage error when one is out of range)."""
    from graspbag.core.ranking import RankingConfig, Score
    from graspbag.errors import ConfigError
    from graspbag.model.config import Precision
    from graspbag.model.inference import Engine
    from graspbag.run.config import RunConfig

    require_precision(opts["device"], opts["precision"], opts["engine"])
    try:
        return RunConfig(
            input=input_path,
            output=output,
            checkpoint=opts["models"],
            topics=opts["topics"],
            batch_size=opts["batch_size"],
            device=opts["device"],
            precision=None if opts["precision"] == "auto" else Precision(opts["precision"]),
            roi=opts["roi"],
            copy=Copy(_copy(opts)),
            start_ns=opts["start"],
            end_ns=opts["end"],
            force=force,
            engine=Engine(opts["engine"]),
            ranking=RankingConfig(score=Score(opts["score"]), refit_no_grasp=opts["refit_no_grasp"]),
            max_opening_px=opts["max_opening_px"],
            heatmaps=opts["heatmaps"],
            full_decode=opts["full_decode"],
            labels=opts["labels"],
            compression=opts["compression"],
            io_threads=opts["io_threads"],
            tta=opts["tta"],
            hypotheses=opts["hypotheses"],
            in_flight=opts["in_flight"],
            depth_topic=opts["depth_topic"],
            depth_tolerance_ns=round(opts["depth_tolerance"] * 1e6),
        )
    except ConfigError as err:
        raise click.UsageError(str(err)) from err


def _run(opts: dict[str, Any], cancel: Any) -> int:
    """One recording; returns the exit code."""
    from graspbag.errors import DamagedInput, ExitCode
    from graspbag.io.recordings import files_read
    from graspbag.run.config import percentile_table
    from graspbag.run.paths import check_output_path
    from graspbag.run.pipeline import run as run_pipeline
    from graspbag.run.status import Status

    input_path: Path | None = opts["inputs"][0] if opts["inputs"] else None
    output, summary_json, layout = opts["output"], opts["summary_json"], opts["layout"]
    if input_path is None:
        input_path = _fixture()
        model = (
            "the demo model (synthetic-data demo weights, not for real robots)"
            if opts["models"] is None
            else opts["models"]
        )
        click.echo(f"no INPUT: running the shipped fixture {input_path.name} with {model}")
    if output is None:
        output = Path(input_path.name.removesuffix(".mcap").removesuffix(".bag") + ".graspbag.mcap")
    config = _run_config(opts, input_path, output, opts["force"])
    reads = files_read(input_path)
    for extra, what in ((summary_json, "summary"), (layout, "layout")):
        if extra is not None:
            check_output_path(extra, True, [*reads, output], what)
    state: dict[str, Any] = {}
    lines = None if on_a_terminal() else ProgressLines("frames")

    def progress(done: int, total: int | None) -> None:
        if lines is not None:  # a log file: a line every few seconds instead of a bar
            lines(done, total)
            return
        bar = state.get("bar")
        if bar is None and total:
            bar = click.progressbar(
                length=total,
                label="frames",
                show_eta=True,
                show_pos=True,
                file=sys.stderr,
            )
            bar.__enter__()
            state["bar"], state["done"] = bar, 0
        if bar is not None:
            bar.update(done - int(state["done"]))
            state["done"] = done

    try:
        summary = run_pipeline(config, progress, cancel, live=opts.get("live_view"))
    except DamagedInput as err:
        click.echo(f"graspbag: input damaged: {err}", err=True)
        return ExitCode.DAMAGED
    finally:
        if state.get("bar") is not None:
            state["bar"].__exit__(None, None, None)
    if summary_json:
        from graspbag.io.files import write_atomic

        write_atomic(summary_json, json.dumps(summary.as_dict(), indent=2) + "\n", "summary")
    if summary.status == Status.ABORTED:
        click.echo(f"{cancel.reason or 'aborted'}: no output was written", err=True)
        return summary.exit_code
    click.echo(
        f"wrote {summary.output}: {summary.frames_ok} frames ok, {summary.frames_failed} failed "
        f"of {summary.frames_in}, {summary.fps:.1f} frames/s on {summary.device} ({summary.precision}), "
        f"{_inference(summary.tta, summary.tta_pooling, summary.refit_no_grasp)}"
        + (f", {summary.in_flight} batches in flight" if summary.in_flight > 1 else "")
    )
    if summary.engine_choice is not None:
        c = summary.engine_choice
        cached = "; measured on an earlier run" if c["from_cache"] else ""
        click.echo(f"engine auto: {c['engine']} {c['precision']}: {c['why']}{cached}")
    for line in percentile_table(summary):
        click.echo("  " + line)
    if summary.accuracy:
        a = summary.accuracy
        click.echo(
            f"labelled frames: {a['labelled_frames']} (labels from {', '.join(summary.label_topics)}): "
            f"top-1 {100 * a['top1']:.1f} %, lower {100 * a['lower']:.1f} %, upper {100 * a['upper']:.1f} % "
            "(rectangle metric)"
        )
    elif summary.label_topics:
        click.echo(f"no frame matched a label of {', '.join(summary.label_topics)}", err=True)
    for kind, p in summary.label_problems.items():
        click.echo(f"labels: {p['count']} {kind} (first: {'; '.join(p['first'])})", err=True)
    for line in summary.warnings:
        click.echo(f"warning: {line}", err=True)
    for line in summary.errors[:5]:
        click.echo(f"frame error: {line}", err=True)
    for loss in summary.damage[:10]:
        click.echo(f"input damaged: skipped {describe_loss(loss)}", err=True)
    if summary.stopped:
        click.echo(f"input damaged: {summary.stopped}", err=True)
    if layout is not None:
        from graspbag.review.layout import write_layout

        write_layout(Path(summary.output), layout, opts["viewer"])
        click.echo(f"wrote {layout}: a {opts['viewer'].title()} layout for {summary.output}")
    if summary.status == Status.INTERRUPTED:
        click.echo(
            f"{cancel.reason or 'interrupted'}: {summary.output} is valid and marked incomplete", err=True
        )
    return summary.exit_code


def _run_fleet(opts: dict[str, Any], cancel: Any) -> int:
    """Many recordings; returns the exit code."""
    from graspbag.errors import ConfigError, ExitCode, Interrupted
    from graspbag.fleet.manifest import FleetConfig, discover, plan
    from graspbag.fleet.runner import run_fleet
    from graspbag.run.detector import DetectorSpec
    from graspbag.run.status import Status

    resume, workers, ray_address = opts["resume"], opts["workers"] or 1, opts["ray_address"]
    out_dir = opts["output"] or Path("graspbag-out")
    try:
        found = discover(list(opts["inputs"]), opts["list_file"], cancel)
    except Interrupted:
        click.echo(f"{cancel.reason or 'interrupted'}: no output was written", err=True)
        return ExitCode.INTERRUPTED
    if not found:
        raise click.UsageError("no recordings found (MCAP files, ROS 1 bags, ROS 2 bag directories)")
    items = plan(found, out_dir)
    template = _run_config(opts, items[0].input, items[0].output, opts["force"] or resume)
    try:
        config = FleetConfig(
            out_dir,
            executor="ray" if ray_address is not None else "processes" if workers > 1 else "local",
            workers=workers,
            ray_address=ray_address or None,
            resume=resume,
            gpus_per_worker=1.0 if str(opts["device"]).startswith("cuda") else 0.0,
        )
    except ConfigError as err:
        raise click.UsageError(str(err)) from err
    if not (opts["force"] or resume):
        existing = [i.output for i in items if i.output.exists()]
        if existing:
            raise click.UsageError(
                f"{existing[0]} (and {len(existing) - 1} more) exist: pass --force, or --resume"
            )
    click.echo(f"{len(items)} recordings -> {out_dir}/ ({config.executor}, {workers} worker(s))", err=True)
    frames = [0]
    t0 = [time.perf_counter()]

    def progress(entry: dict[str, Any], done: int, total: int) -> None:
        frames[0] += int(entry.get("frames_in") or 0)
        elapsed = time.perf_counter() - t0[0]
        eta = elapsed / max(done, 1) * (total - done)
        click.echo(
            f"[{done}/{total}] {entry['recording']}: {entry['status']}, {entry.get('frames_ok', 0)} frames ok"
            f"  ({frames[0] / max(elapsed, 1e-9):.1f} frames/s overall, ETA {eta:.0f} s)",
            err=True,
        )

    # --live with --workers or --ray was refused above, before the model loaded
    summary = run_fleet(
        items, template, DetectorSpec.of(template), config, cancel, progress, live=opts.get("live_view")
    )
    counts = ", ".join(
        f"{summary.count(s)} {s}"
        for s in (Status.OK, Status.DAMAGED, Status.FAILED, Status.INTERRUPTED, Status.SKIPPED)
        if summary.count(s)
    )
    click.echo(f"wrote {out_dir}/: {counts}; {summary.manifest}, {out_dir / 'fleet.md'}")
    for e in summary.entries:
        if e["status"] in (Status.FAILED, Status.DAMAGED) and e.get("error"):
            click.echo(f"{e['recording']}: {e['status']}: {e['error']}", err=True)
    for line in summary.write_failures:
        click.echo(f"graspbag: error: {line}; free space and run again with --resume", err=True)
    return summary.exit_code


def _copy(opts: dict[str, Any]) -> str:
    """--copy, or its older spelling --copy-input/--no-copy-input."""
    if opts["copy"] is not None and opts["copy_input"] is not None:
        raise click.UsageError("--copy and --copy-input/--no-copy-input say the same thing: use --copy")
    if opts["copy"] is not None:
        return str(opts["copy"])
    return "none" if opts["copy_input"] is False else "images"


def _inference(tta: int, pooling: str, refit: bool) -> str:
    views = "single pass" if tta == 1 else f"{tta} test-time transforms per frame, {pooling}"
    return views + (", a frame with no grasp refitted about each map's peak" if refit else "")
