"""What every command shares: the config, ``--set`` and ``--log-level`` options (declared
once, appended by :func:`configured`), the record options, and the one mapping of an error to
an exit code (:func:`fail`, :class:`Commands`)."""

from __future__ import annotations

import functools
import inspect
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from typer.core import TyperGroup

from mfrpinp.config import Config, load_config
from mfrpinp.errors import MfrpinpError


def fail(message: str) -> NoReturn:
    """Bad input: ``error: MESSAGE`` on stderr and exit code 2 (the only place that maps an
    error to an exit code; click's own usage errors also exit 2)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


class Commands(TyperGroup):
    """Every command runs inside :meth:`invoke`: any :class:`MfrpinpError` becomes
    :func:`fail`'s one line."""

    def invoke(self, ctx: typer.Context) -> object:
        try:
            return super().invoke(ctx)
        except MfrpinpError as exc:
            # One line: the message names the field, file or key; the traceback would only
            # bury it.
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            head = lines[0] if lines else type(exc).__name__
            fail(" ".join([head, "; ".join(lines[1:])]) if len(lines) > 1 else head)


ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config",
        "-c",
        help="YAML config file (default: $MFRPINP_CONFIG, else built-in defaults).",
        envvar="MFRPINP_CONFIG",
        show_default=False,
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Override one config field, e.g. --set robot.m=12.5 (repeatable).",
        show_default=False,
    ),
]
RecordOpt = Annotated[
    Path | None,
    typer.Option(
        "--record",
        help="Record every message of the run to this MCAP file (opens in Foxglove; play it "
        "back with `mfrpinp replay`).",
        show_default=False,
    ),
]
RecordRos2Opt = Annotated[
    Path | None,
    typer.Option(
        "--record-ros2",
        help="Record the run's sensor streams and estimate as a ros2-profile MCAP (ROS types in "
        "CDR: ros2 bag play, rosbags, `--source FILE` read it).",
        show_default=False,
    ),
]
LogLevelOpt = Annotated[
    str, typer.Option("--log-level", help="debug, info, warning or error.", case_sensitive=False)
]


def setup(config: Path | None, sets: list[str] | None, log_level: str, name: str) -> Config:
    """Start logging to stderr at ``log_level``, with ``name`` in every line; return the
    config (defaults + ``config`` file + env + ``sets``)."""
    level = getattr(logging, log_level.upper(), None)
    if not isinstance(level, int):
        raise typer.BadParameter(f"unknown log level {log_level!r}", param_hint="--log-level")
    logging.basicConfig(
        level=level, format=f"%(asctime)s {name} %(levelname)s %(message)s", stream=sys.stderr
    )
    # config=None lets load_config apply $MFRPINP_CONFIG itself; typer already did that.
    return load_config(config, sets or ())


def configured(
    name: str,
    *,
    log_level: str = "info",
    log_option: bool = True,
    extra_sets: Callable[[dict[str, Any]], list[str]] | None = None,
) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """The shared options of a command that runs with a config: ``--config``, ``--set`` and
    (``log_option``) ``--log-level`` (default ``log_level``; without the option, logging runs
    at ``log_level``), appended after the command's own options.

    The decorated function's first parameter is ``cfg: Config``: the loaded config (defaults +
    file + env + ``--set``, then ``extra_sets(options)`` — the ``--set`` lines a command's own
    options stand for); its other parameters are its typer options, passed on by name.
    Logging is set up first, with ``name`` in every line (:func:`setup`).
    """
    kw = inspect.Parameter.KEYWORD_ONLY
    common = [
        inspect.Parameter("config", kw, default=None, annotation=ConfigOpt),
        inspect.Parameter("set_", kw, default=None, annotation=SetOpt),
    ]
    if log_option:
        common.append(inspect.Parameter("log_level", kw, default=log_level, annotation=LogLevelOpt))

    def decorate(fn: Callable[..., None]) -> Callable[..., None]:
        own = list(inspect.signature(fn, eval_str=True).parameters.values())
        assert own and own[0].name == "cfg", f"{fn.__name__}: first parameter must be cfg"

        @functools.wraps(fn)
        def command(**options: Any) -> None:
            config, sets = options.pop("config"), list(options.pop("set_") or [])
            level = options.pop("log_level", log_level)
            if extra_sets is not None:
                sets += extra_sets(options)
            fn(setup(config, sets, level, name), **options)

        params = [p.replace(kind=kw) for p in own[1:]] + common
        command.__signature__ = inspect.Signature(params, return_annotation=None)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in params} | {"return": None}
        return command

    return decorate


def lf_only_sets(options: dict[str, Any]) -> list[str]:
    """``--lf-only`` (``service groundtruth`` and ``groundtruth``) as the ``--set`` line it
    stands for: an ``extra_sets`` of :func:`configured`."""
    return ["groundtruth.sources=[wheels, imu]"] if options["lf_only"] else []
