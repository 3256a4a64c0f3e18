"""``mfrpinp``: the one command-line entry point; each subcommand is a thin shell over a library.

This module builds :data:`app` and registers every command, in the order ``mfrpinp --help``
lists them; the commands live in one module per group:

- :mod:`~mfrpinp.cli.common`: the options and error handling they all share;
- :mod:`~mfrpinp.cli.services`: ``mfrpinp service ...``, one service as its own process;
- :mod:`~mfrpinp.cli.system`: the live system over Zenoh (up, router, topics, foxglove,
  health, record, replay);
- :mod:`~mfrpinp.cli.configuration`: the effective config and the signing key pair;
- :mod:`~mfrpinp.cli.offline`: work on logs (sim, groundtruth, train, identify, plot);
- :mod:`~mfrpinp.cli.evaluate`: eval and bench.
"""

from __future__ import annotations

from typing import Annotated

import typer

from mfrpinp import __version__
from mfrpinp.cli import configuration, evaluate, offline, system
from mfrpinp.cli.common import Commands
from mfrpinp.cli.services import service_app

__all__ = ["app"]

app = typer.Typer(
    cls=Commands,
    help=(
        "MFR-PINP: a learned, calibrated state estimator for ground robots, over Zenoh.\n\n"
        "Start here: `mfrpinp up` runs the whole system on this machine with a simulated robot."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(service_app, name="service")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"mfrpinp {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print version.")
    ] = False,
) -> None:
    """Global options."""


for _name, _command in (
    ("sim", offline.sim),
    ("groundtruth", offline.groundtruth),
    ("router", system.router),
    ("topics", system.topics),
    ("foxglove", system.foxglove_),
    ("up", system.up),
    ("health", system.health),
    ("keys", configuration.keys),
    ("config", configuration.show_config),
    ("train", offline.train),
    ("identify", offline.identify),
    ("record", system.record),
    ("replay", system.replay),
    ("plot", offline.plot),
    ("eval", evaluate.eval_),
    ("bench", evaluate.bench),
):
    app.command(_name)(_command)
