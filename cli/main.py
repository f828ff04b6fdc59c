"""The ``graspbag`` command: a thin click layer over the library.

Exit codes: 0 success; 1 a graspbag error (bad input, bad configuration), its message printed;
2 a usage error (click); 4 interrupted (Ctrl-C or SIGTERM; ``run`` finishes a valid output marked
incomplete, every other command stops where it is, its temporary files removed).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

import click

from graspbag import __version__
from graspbag.errors import ExitCode, GraspbagError, Interrupted

from .bench import bench
from .compare import baseline, compare
from .data import convert, synth
from .detectors import declare, train_ggcnn
from .evaluate import evaluate
from .info import info
from .model import export, train
from .models import models
from .run import run
from .view import layout, preview


class _Group(click.Group):
    """Turns graspbag errors into one clear line and exit code 1, and Ctrl-C or SIGTERM into one line
    and exit code 4, never a traceback (``run`` handles its signals itself, to finish its output)."""

    def invoke(self, ctx: click.Context) -> object:
        try:
            with _sigterm_interrupts():
                return super().invoke(ctx)
        except GraspbagError as err:
            click.echo(f"graspbag: error: {err}", err=True)
            ctx.exit(1)
        except (KeyboardInterrupt, Interrupted) as err:
            click.echo(
                f"\ngraspbag: {str(err) or 'interrupted'}: stopped, no file left half-written", err=True
            )
            ctx.exit(ExitCode.INTERRUPTED)


@contextlib.contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """SIGTERM raises :class:`KeyboardInterrupt` as Ctrl-C does, so a command's ``finally`` blocks run
    (a temporary output removed) instead of the process dying where it stands."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signals reach the main thread only (a test runner's worker thread)
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"interrupted by {signal.Signals(signum).name}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@click.group(
    cls=_Group,
    epilog="Exit codes: 0 success, 1 graspbag error (message on stderr), 2 usage error, 4 interrupted.",
)
@click.version_option(__version__, prog_name="graspbag")
def cli() -> None:
    """Offline evaluation of multi-hypothesis grasp detection over robot recordings."""


cli.add_command(bench)
cli.add_command(synth)
cli.add_command(convert)
cli.add_command(train)
cli.add_command(train_ggcnn)
cli.add_command(declare)
cli.add_command(evaluate)
cli.add_command(export)
cli.add_command(models)
cli.add_command(info)
cli.add_command(run)
cli.add_command(layout)
cli.add_command(compare)
cli.add_command(baseline)
cli.add_command(preview)


def main() -> None:
    cli()


if __name__ == "__main__":  # torchrun -m graspbag.cli.main train ...
    main()
