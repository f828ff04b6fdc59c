"""``graspbag bench``: speed measurements printed as figures, one JSON object last with ``--json``."""

from __future__ import annotations

import json

import click


@click.group()
def bench() -> None:
    """Measure speed on this machine (figures for the README, never asserted in tests)."""


@bench.command(
    "ranking",
    epilog="Examples:\n\n\b\n  graspbag bench ranking\n  graspbag bench ranking --json --repeats 50",
)
@click.option("--batch-size", default=8, show_default=True, help="Frames ranked together.")
@click.option("--repeats", default=20, show_default=True, help="Timed repeats (median reported).")
@click.option("--warmup", default=3, show_default=True, help="Untimed warm-up calls.")
@click.option("--device", default="cpu", show_default=True, help="torch device, e.g. cpu or cuda.")
@click.option("--noise", default=0.01, show_default=True, help="Std of the noise added to the test maps.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object as the last line.")
def ranking(batch_size: int, repeats: int, warmup: int, device: str, noise: float, as_json: bool) -> None:
    """Time batched GMM ranking per frame for M = 1, 5 and 10 hypotheses at 128x128."""
    from graspbag.bench import bench_ranking

    result = bench_ranking(batch_size=batch_size, repeats=repeats, warmup=warmup, device=device, noise=noise)
    click.echo(
        f"GMM ranking, {result.map_px}x{result.map_px} maps, batch {result.batch_size}, "
        f"{result.threads} threads, {result.device}"
    )
    for m, ms in result.ms_per_frame.items():
        click.echo(f"  M = {m:2d}: {ms:7.3f} ms/frame  ({result.iterations[m]} EM iterations)")
    if as_json:
        click.echo(json.dumps(result.as_dict()))
