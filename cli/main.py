"""The ``graspbag`` command: a thin click layer over the library.

Exit codes: 0 success; 1 a graspbag error (bad input, bad configuration), its message printed;
2 a usage error (click).
"""

from __future__ import annotations

import click

from graspbag import __version__
from graspbag.errors import GraspbagError

from .bench import bench
from .compare import baseline, compare
from .data import convert, synth
from .evaluate import evaluate
from .info import info
from .model import export, models, train
from .run import run
from .view import layout, preview


class _Group(click.Group):
    """Turns graspbag errors into one clear line and exit code 1, never a traceback."""

    def invoke(self, ctx: click.Context) -> object:
        try:
            return super().invoke(ctx)
        except GraspbagError as err:
            click.echo(f"graspbag: error: {err}", err=True)
            ctx.exit(1)


@click.group(
    cls=_Group,
    epilog="Exit codes: 0 success, 1 graspbag error (message on stderr), 2 usage error.",
)
@click.version_option(__version__, prog_name="graspbag")
def cli() -> None:
    """Offline evaluation of multi-hypothesis grasp detection over robot recordings."""


cli.add_command(bench)
cli.add_command(synth)
cli.add_command(convert)
cli.add_command(train)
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
