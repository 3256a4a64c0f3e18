"""``mfrpinp``: the one command-line entry point; each subcommand is a thin shell over a library."""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, NoReturn

import numpy as np
import typer
from typer.core import TyperGroup

from mfrpinp import __version__
from mfrpinp.config import Config, load_config
from mfrpinp.errors import MfrpinpError


def _fail(message: str) -> NoReturn:
    """Bad input: ``error: MESSAGE`` on stderr and exit code 2 (the only place that maps an
    error to an exit code; click's own usage errors also exit 2)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


class _Commands(TyperGroup):
    """Every command runs inside :meth:`invoke`: any :class:`MfrpinpError` becomes
    :func:`_fail`'s one line."""

    def invoke(self, ctx: typer.Context) -> object:
        try:
            return super().invoke(ctx)
        except MfrpinpError as exc:
            # One line: the message names the field, file or key; the traceback would only
            # bury it.
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            head = lines[0] if lines else type(exc).__name__
            _fail(" ".join([head, "; ".join(lines[1:])]) if len(lines) > 1 else head)


app = typer.Typer(
    cls=_Commands,
    help=(
        "MFR-PINP: a learned, calibrated state estimator for ground robots, over Zenoh.\n\n"
        "Start here: `mfrpinp up` runs the whole system on this machine with a simulated robot."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
service_app = typer.Typer(
    cls=_Commands,
    help="Run one service of the system as its own process (what `up` and compose start).",
    no_args_is_help=True,
)
app.add_typer(service_app, name="service")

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


def _setup(config: Path | None, sets: list[str] | None, log_level: str, name: str) -> Config:
    level = getattr(logging, log_level.upper(), None)
    if not isinstance(level, int):
        raise typer.BadParameter(f"unknown log level {log_level!r}", param_hint="--log-level")
    logging.basicConfig(
        level=level, format=f"%(asctime)s {name} %(levelname)s %(message)s", stream=sys.stderr
    )
    # config=None lets load_config apply $MFRPINP_CONFIG itself; typer already did that.
    return load_config(config, sets or ())


def _configured(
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
    Logging is set up first, with ``name`` in every line (:func:`_setup`).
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
            fn(_setup(config, sets, level, name), **options)

        params = [p.replace(kind=kw) for p in own[1:]] + common
        command.__signature__ = inspect.Signature(params, return_annotation=None)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in params} | {"return": None}
        return command

    return decorate


# Options that stand for --set lines (``extra_sets`` of :func:`_configured`), from a command's
# options by name.
def _lf_only(options: dict[str, Any]) -> list[str]:
    return ["groundtruth.sources=[wheels, imu]"] if options["lf_only"] else []


def _calibrator_mode(options: dict[str, Any]) -> list[str]:
    return [f"calibrator.mode={options['mode']}"] if options["mode"] else []


def _foxglove_url(options: dict[str, Any]) -> list[str]:
    return [f"foxglove.url={options['url']}"] if options["url"] is not None else []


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


@app.command()
@_configured("sim")
def sim(
    cfg: Config,
    out: Annotated[Path, typer.Option("--out", "-o", help="Log file to write (.npz).")],
    duration: Annotated[float, typer.Option(help="Simulated seconds.", min=0.1)] = 60.0,
    seed: Annotated[int | None, typer.Option(help="Random seed (default: sim.seed).")] = None,
) -> None:
    """Simulate the robot faster than real time and write a log (truth + all sensor streams).

    The format is documented in docs/log-formats.md; replay it with
    `mfrpinp service sensors --source FILE`.
    """
    from mfrpinp.core.sim import simulate
    from mfrpinp.io.simlog import save_log

    t0 = time.perf_counter()
    log = simulate(cfg, duration, seed)
    save_log(log, out)
    counts = ", ".join(f"{k} {v}" for k, v in log.counts().items())
    typer.echo(
        f"wrote {out}: {duration:g} s simulated in {time.perf_counter() - t0:.2f} s ({counts})"
    )


@service_app.command("sensors")
@_configured("sensors")
def service_sensors(
    cfg: Config,
    source: Annotated[
        str,
        typer.Option(
            help="'sim' for the simulated robot, 'ros' for live ROS 2 topics (ros section), "
            "or a log: sim .npz, Warthog CSV, rosbag2 (.db3, .mcap or bag folder) or ROS 1 .bag "
            "(topics from ros.bag_topics)."
        ),
    ] = "sim",
    speed: Annotated[float, typer.Option(help="Playback speed (1 = real time).", min=0.01)] = 1.0,
    duration: Annotated[
        float, typer.Option(help="Seconds to simulate (with --source sim).", min=0.1)
    ] = 600.0,
    seed: Annotated[int | None, typer.Option(help="Simulator seed (default: sim.seed).")] = None,
    loop: Annotated[bool, typer.Option(help="Start again at the end of the log.")] = False,
    restamp: Annotated[
        bool | None,
        typer.Option(
            "--restamp/--keep-stamps",
            help="Shift stamps to now (default: restamp the simulator, keep a log's stamps).",
            show_default=False,
        ),
    ] = None,
    lossless: Annotated[
        bool | None,
        typer.Option(
            "--lossless/--lossy",
            help="Block instead of dropping under congestion (default: lossless for logs only).",
            show_default=False,
        ),
    ] = None,
    record: RecordOpt = None,
    record_ros2: RecordRos2Opt = None,
) -> None:
    """Publish wheels, IMU, ICP and VO streams (simulated or replayed) on the bus."""
    from mfrpinp.services.sensors.service import run

    if source not in ("sim", "ros") and not Path(source).exists():  # a bag may be a folder
        _fail(f"--source {source!r}: no such file (use 'sim' or a log path)")
    with _recording(cfg, record, record_ros2):
        code = run(cfg, source, speed, duration, seed, loop, restamp, lossless)
    raise typer.Exit(code)


@service_app.command("groundtruth")
@_configured("groundtruth", extra_sets=_lf_only)
def service_groundtruth(
    cfg: Config,
    lf_only: Annotated[
        bool, typer.Option("--lf-only", help="Fuse encoders + IMU only (groundtruth.sources).")
    ] = False,
    record: RecordOpt = None,
    record_ros2: RecordRos2Opt = None,
) -> None:
    """Fuse the sensor streams with the UKF and publish state/groundtruth at a fixed rate."""
    from mfrpinp.services.groundtruth.service import run

    with _recording(cfg, record, record_ros2):
        raise typer.Exit(run(cfg))


@service_app.command("calibrator")
@_configured("calibrator", extra_sets=_calibrator_mode)
def service_calibrator(
    cfg: Config,
    mode: Annotated[
        str | None, typer.Option(help="'split' or 'aci' (default: calibrator.mode).")
    ] = None,
    record: RecordOpt = None,
    record_ros2: RecordRos2Opt = None,
) -> None:
    """Calibrate the estimate's σ with conformal prediction; publish model/quantile."""
    from mfrpinp.services.calibrator.service import run

    with _recording(cfg, record, record_ros2):
        raise typer.Exit(run(cfg))


@service_app.command("trainer")
@_configured("trainer")
def service_trainer(
    cfg: Config,
    state_dir: Annotated[
        Path | None,
        typer.Option(help="Checkpoint folder: resume from it, save to it (none: no persistence)."),
    ] = None,
    seed_log: Annotated[
        list[Path] | None,
        typer.Option(
            help="A recorded log (sim .npz, Warthog CSV, ROS bag) to start training from at once, "
            "before online data arrive (repeatable; ignored when resuming a checkpoint).",
        ),
    ] = None,
    record: RecordOpt = None,
    record_ros2: RecordRos2Opt = None,
) -> None:
    """Learn online from wheels + state/groundtruth; publish model/weights."""
    # Before torch is imported (its thread pools inherit this thread's niceness and affinity).
    from mfrpinp.priority import lower_priority

    lower_priority(cfg.trainer.nice, cfg.trainer.cpus)
    from mfrpinp.io.warthog import LogFormatError
    from mfrpinp.services.trainer.service import load_seed_logs, run

    try:
        seeds = load_seed_logs(seed_log or [], cfg)
    except LogFormatError as exc:
        _fail(f"--seed-log: {exc}")
    with _recording(cfg, record, record_ros2):
        raise typer.Exit(run(cfg, state_dir, seed_logs=seeds))


@service_app.command("inference")
@_configured("inference")
def service_inference(
    cfg: Config,
    record: RecordOpt = None,
    record_ros2: RecordRos2Opt = None,
) -> None:
    """Publish state/estimate on every wheel sample (physics until weights arrive)."""
    from mfrpinp.services.inference.service import run

    with _recording(cfg, record, record_ros2):
        raise typer.Exit(run(cfg))


@contextlib.contextmanager
def _recording(cfg: Config, record: Path | None, record_ros2: Path | None = None) -> Iterator[None]:
    """Record every message on this robot's keys to ``record`` (MCAP), and the ROS form of the
    streams to ``record_ros2`` (ros2-profile MCAP), while the body runs."""
    from mfrpinp.io.mcap_record import Recorder

    recs = [Recorder(cfg, p, ros2=ros2) for p, ros2 in ((record, False), (record_ros2, True))
            if p is not None]  # fmt: skip
    try:
        yield
    finally:
        for rec in recs:
            rec.close()  # logs "recorded N messages" (once)


LOG_HELP = (
    "A log: sim .npz, Warthog CSV, rosbag2 (.db3, .mcap or bag folder) or ROS 1 .bag (topics "
    "from ros.bag_topics; docs/log-formats.md)."
)


@app.command()
@_configured("groundtruth", extra_sets=_lf_only)
def groundtruth(
    cfg: Config,
    log: Annotated[Path, typer.Option("--log", help=LOG_HELP)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Fused trajectory (.npz or .csv).")],
    lf_only: Annotated[
        bool, typer.Option("--lf-only", help="Fuse encoders + IMU only (the GPS-denied baseline).")
    ] = False,
) -> None:
    """Run the ground-truth UKF offline over a log and write the fused trajectory."""
    from mfrpinp.core.groundtruth import fuse_log
    from mfrpinp.io.fused import save_fused
    from mfrpinp.io.logs import open_log

    if out.suffix.lower() not in (".npz", ".csv"):
        _fail(f"--out {out}: must end in .npz or .csv")
    data = open_log(log, cfg)
    t0 = time.perf_counter()
    fused = fuse_log(data, cfg)
    save_fused(fused, out)
    span = (fused.stamp_ns[-1] - fused.stamp_ns[0]) * 1e-9
    msg = f"wrote {out}: {len(fused.stamp_ns)} states over {span:.1f} s"
    if data.truth is not None:
        from mfrpinp.core.physics import wrap_angle

        idx = np.searchsorted(data.truth.stamp_ns, fused.stamp_ns).clip(
            0, len(data.truth.stamp_ns) - 1
        )
        ref = data.truth.state[idx]
        pos = float(np.sqrt(np.mean(np.sum((fused.state[:, :2] - ref[:, :2]) ** 2, axis=1))))
        yaw = float(np.sqrt(np.mean(wrap_angle(fused.state[:, 2] - ref[:, 2]) ** 2)))
        msg += f"; vs truth: position RMSE {pos:.3f} m, yaw RMSE {yaw:.3f} rad"
    typer.echo(msg + f" ({time.perf_counter() - t0:.1f} s)")


@app.command()
@_configured("router")
def router(
    cfg: Config,
    listen: Annotated[
        list[str] | None,
        typer.Option(
            help="Endpoint(s) to listen on (default: zenoh.listen, else zenoh.connect, the "
            "endpoint the services dial)."
        ),
    ] = None,
    connect: Annotated[
        list[str] | None,
        typer.Option(help="Other router(s) to join, e.g. the workstation's (split deployment)."),
    ] = None,
) -> None:
    """Run a Zenoh router in this process (zenohd does the same job in production).

    TLS, user/password and access control come from the zenoh section (docs/deployment.md).
    """
    from mfrpinp.bus.router import run_router

    listen = listen or list(cfg.zenoh.listen) or list(cfg.zenoh.connect)
    raise typer.Exit(run_router(cfg, listen, connect))


@app.command()
@_configured("topics", log_level="warning")
def topics(
    cfg: Config,
    duration: Annotated[
        float, typer.Option(help="Stop after this many seconds (0: until Ctrl-C).", min=0)
    ] = 0.0,
    window: Annotated[float, typer.Option(help="Rate window [s].", min=0.2)] = 2.0,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON summary at the end instead of a table.")
    ] = False,
) -> None:
    """Show the keys being published, their rates and the services alive (like `ros2 topic hz`)."""
    from mfrpinp.monitor import TopicMonitor, render_table

    mon = TopicMonitor(cfg.zenoh, cfg.key_prefix, window)
    t0 = time.monotonic()
    try:
        if as_json:
            _wait(duration)
        else:
            from rich.live import Live

            with Live(render_table([], [], 0.0), refresh_per_second=2) as live:
                while duration == 0 or time.monotonic() - t0 < duration:
                    time.sleep(0.5)  # display refresh cadence, not synchronisation
                    live.update(
                        render_table(mon.rows(), mon.alive(), time.monotonic() - t0, cfg.key_prefix)
                    )
    except KeyboardInterrupt:
        pass
    finally:
        rows, alive = mon.rows(), mon.alive()
        mon.close()
    if as_json:
        typer.echo(
            json.dumps(
                {
                    "elapsed_s": time.monotonic() - t0,
                    "alive": alive,
                    "topics": [r.__dict__ for r in rows],
                },
                indent=2,
            )
        )


@app.command("foxglove")
@_configured("foxglove", extra_sets=_foxglove_url)
def foxglove_(
    cfg: Config,
    url: Annotated[
        str | None,
        typer.Option(
            help="ws://HOST:PORT to listen on (default: foxglove.url).", show_default=False
        ),
    ] = None,
    layout: Annotated[
        Path | None,
        typer.Option(
            "--layout",
            help="Write a Foxglove layout for this config's topics to this file and exit "
            "(docs/foxglove-layout.json is the default config's).",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Serve the robot live to Foxglove: estimate pose and covariance, ground truth, (sim) true
    pose, trajectories with the calibrated position ellipse, q-hat, coverage, weights version.

    In Foxglove: Open connection -> Foxglove WebSocket -> the URL (default ws://127.0.0.1:8765);
    docs/foxglove-layout.json is a ready layout. Needs the `viz` extra (foxglove-sdk).
    """
    from mfrpinp.liveview import layout_json, run_foxglove

    if layout is not None:
        try:
            layout.write_text(layout_json(cfg))
        except ImportError:
            _fail("the layout needs foxglove-sdk: pip install 'mfrpinp[viz]'")
        except OSError as exc:
            _fail(f"cannot write {layout}: {exc.strerror}")
        typer.echo(f"wrote {layout} (Foxglove: Layouts -> Import from file)")
        raise typer.Exit(0)
    raise typer.Exit(run_foxglove(cfg, typer.echo))


def _wait(duration: float) -> None:
    import threading

    threading.Event().wait(duration if duration > 0 else None)


@app.command()
def up(
    speed: Annotated[float, typer.Option(help="Simulation speed (1 = real time).", min=0.01)] = 1.0,
    duration: Annotated[float, typer.Option(help="Seconds of robot to simulate.", min=1)] = 600.0,
    router_: Annotated[
        bool,
        typer.Option("--router/--no-router", help="Start a local router (off: use one running)."),
    ] = True,
    run_dir: Annotated[
        Path | None,
        typer.Option(
            help="Run folder (default: runs/<date-time>): logs, estimates, metrics, plot."
        ),
    ] = None,
    record: RecordOpt = None,
    record_ros2: RecordRos2Opt = None,
    deny_hf: Annotated[
        str | None,
        typer.Option(
            "--deny-hf",
            metavar="PERIOD:LENGTH",
            help="Withhold LiDAR ICP and VO for the last LENGTH s of every PERIOD s of robot "
            "time (e.g. 60:15); the dashboard compares the last denial's position error "
            "(learned, LF-only UKF, physics) and the band's coverage of the truth.",
        ),
    ] = None,
    foxglove: Annotated[
        bool,
        typer.Option(
            "--foxglove",
            help="Also serve the live view to Foxglove on foxglove.url (`mfrpinp foxglove`).",
        ),
    ] = False,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    log_level: LogLevelOpt = "info",
) -> None:
    """Run the whole system on this machine with a simulated robot, with a live dashboard.

    Every part is its own process on loopback, meeting at the config's connect endpoint
    (tcp/127.0.0.1:7447 by default). Ctrl-C stops everything.
    """
    set_ = list(set_ or [])
    if deny_hf is not None:
        try:
            period, length = (float(v) for v in deny_hf.split(":"))
        except ValueError:
            raise typer.BadParameter("use PERIOD:LENGTH in seconds, e.g. 60:15") from None
        if not 0 < length < period:
            raise typer.BadParameter("need 0 < LENGTH < PERIOD", param_hint="--deny-hf")
        set_ += [f"sim.deny_hf_period_s={period:g}", f"sim.deny_hf_s={length:g}"]
    cfg = _setup(config, set_, log_level, "up")
    from mfrpinp.launcher import run_up

    if run_dir is None:
        run_dir = Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    raise typer.Exit(
        run_up(
            cfg,
            config,
            set_ or [],
            speed,
            duration,
            router_,
            log_level,
            run_dir,
            record,
            foxglove,
            record_ros2,
        )  # fmt: skip
    )


@app.command()
@_configured("health", log_level="warning", log_option=False)
def health(
    cfg: Config,
    services: Annotated[
        list[str] | None, typer.Argument(help="Services that must be alive (default: any one).")
    ] = None,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for answers.", min=0.1)] = 3.0,
) -> None:
    """Exit 0 when the named services hold their liveliness token (a container healthcheck)."""
    from mfrpinp.bus.session import open_session
    from mfrpinp.schemas import Keys

    keys = Keys(cfg.key_prefix, cfg.robot_id)
    session = open_session(cfg.zenoh)
    try:
        alive = {
            str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(keys.liveliness_all(), timeout=timeout)
            if r.ok is not None
        }
    finally:
        session.close()
    missing = [s for s in services or [] if s not in alive]
    typer.echo(f"alive: {', '.join(sorted(alive)) or 'none'}")
    if missing or not alive:
        typer.echo(f"not alive: {', '.join(missing) or 'any service'}", err=True)
        raise typer.Exit(1)


@app.command()
def keys(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the key pair.")],
    name: Annotated[str, typer.Option(help="File name stem: NAME.key and NAME.pub.")] = "model",
    force: Annotated[bool, typer.Option(help="Replace an existing pair.")] = False,
    owner: Annotated[
        int | None,
        typer.Option(help="chown both files to this uid (1000: the containers' user)."),
    ] = None,
) -> None:
    """Make an Ed25519 key pair that signs weights and quantiles (security section).

    NAME.key (mode 0600) goes to the trainer and calibrator as security.signing_key; NAME.pub
    goes to every inference as one of security.trusted_keys. `mfrpinp up` makes its own pair
    per run; this is for compose and the split deployment (docs/deployment.md).
    """
    from mfrpinp.io.keys import generate_keypair, key_id_of_file

    try:
        priv, pub = generate_keypair(out, name, force)
        if owner is not None:
            for p in (priv, pub):
                os.chown(p, owner, -1)  # the key stays mode 600, readable by that uid only
    except OSError as exc:  # cannot write or chown (a KeyFileError is mapped like any other)
        _fail(str(exc))
    typer.echo(f"wrote {priv} (private, mode 600) and {pub} (key id {key_id_of_file(pub)})")
    typer.echo(f"trainer, calibrator: --set security.signing_key={priv}")
    typer.echo(f"inference:           --set 'security.trusted_keys=[\"{pub}\"]'")


@app.command("config")
@_configured("config", log_level="warning", log_option=False)
def show_config(cfg: Config) -> None:
    """Print the effective configuration (defaults + file + env + --set) as YAML."""
    import yaml

    typer.echo(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    typer.echo(f"# fingerprint: {cfg.fingerprint()}")


@app.command()
@_configured("train")
def train(
    cfg: Config,
    log: Annotated[list[Path], typer.Option("--log", help=LOG_HELP + " Repeatable.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output directory.")],
    iterations: Annotated[
        int | None, typer.Option(help="Training iterations (default: train.iterations).", min=0)
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed (default: train.seed).", min=0)] = None,
    hf: Annotated[
        str,
        typer.Option(
            help="High-fidelity states: auto (ground-truth UKF if available, else the log's "
            "truth), ukf, or truth."
        ),
    ] = "auto",
    progress: Annotated[
        bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")
    ] = True,
) -> None:
    """Train the MFR-PINP model offline on logs; write a checkpoint, curves.csv and PNG plots."""
    if hf not in ("auto", "ukf", "truth"):
        raise typer.BadParameter("use auto, ukf or truth", param_hint="--hf")
    from mfrpinp.training_run import run_training

    s = run_training(cfg, log, out, iterations, seed, hf, progress)  # type: ignore[arg-type]
    f, b = s["final"], s["baselines"]
    typer.echo(
        f"wrote {out}: {s['iterations']} iterations in {s['seconds']:.1f} s; held-out one-step "
        f"RMSE {f['rmse']:.4g} (LF NP {f['rmse_low']:.4g}, g1 {b['g1']['rmse']:.4g}, "
        f"g2 {b['g2']['rmse']:.4g}), NLL {f['nll']:.4g}"
    )


@app.command()
@_configured("identify")
def identify(
    cfg: Config,
    log: Annotated[Path, typer.Option("--log", help=LOG_HELP)],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Config snippet to write (YAML, the robot section)."),
    ] = None,
    hf: Annotated[
        str,
        typer.Option(help="Fused states to fit: auto (ground-truth UKF), ukf, or truth (sim)."),
    ] = "auto",
    horizon: Annotated[float, typer.Option(help="g2 rollout window [s].", min=0.01)] = 1.0,
) -> None:
    """Fit g1/g2's robot parameters (r_w, L, C_t, C_alpha, I_z; mass given) to a log's fused
    states by least squares; print them with 1-sigma and write a config snippet."""
    if hf not in ("auto", "ukf", "truth"):
        raise typer.BadParameter("use auto, ukf or truth", param_hint="--hf")
    from mfrpinp.core.identify import PARAMS
    from mfrpinp.core.identify import identify as fit
    from mfrpinp.io.logs import open_log
    from mfrpinp.training_run import hf_states

    data = open_log(log, cfg)
    stamp, state, source = hf_states(data, cfg, hf, str(log))  # type: ignore[arg-type]
    res = fit(
        data.wheels.stamp_ns,
        data.wheels.omega,
        stamp,
        state,
        cfg.robot,
        horizon_s=horizon,
        max_step_s=cfg.model.max_step_s,
    )
    typer.echo(
        f"identified from {log} ({source} states, {res.n_windows} windows of "
        f"{res.horizon_steps} steps, {res.iterations} LM iterations; normalised velocity "
        f"residual RMS {res.rms_before:.4g} -> {res.rms_after:.4g}); mass {res.mass:g} kg given"
    )
    for k in PARAMS:
        v, sd, v0 = res.params[k], res.std[k], res.initial[k]
        typer.echo(f"  {k:8s} {v:12.6g}  +- {sd:.2g}  (start {v0:.4g})")
    for note in res.notes:
        typer.echo(f"  note: {note}")
    snippet = res.yaml_snippet()
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(snippet)
        typer.echo(f"wrote {out} (use with --config or merge into your robot's YAML)")
    else:
        typer.echo(snippet, nl=False)


@app.command()
@_configured("record")
def record(
    cfg: Config,
    out: Annotated[Path, typer.Argument(help="MCAP file to write (opens in Foxglove).")],
    duration: Annotated[
        float, typer.Option(help="Stop after this many seconds (0: until Ctrl-C).", min=0)
    ] = 0.0,
    ros2: Annotated[
        bool,
        typer.Option(
            "--ros2",
            help="A ros2-profile file: the sensor streams and estimate as ROS types in CDR "
            "(ros2 bag play, rosbags, `--source FILE`); without it, JSON channels (Foxglove).",
        ),
    ] = False,
) -> None:
    """Record every message on this robot's keys to MCAP until Ctrl-C (or --duration)."""
    from mfrpinp.bus.service import ServiceRuntime
    from mfrpinp.io.mcap_record import Recorder

    with ServiceRuntime(cfg, "recorder") as rt:
        rec = Recorder(cfg, out, session=rt.bus.session, counters=rt.bus.counters, ros2=ros2)
        rt.extra_counters.append(lambda: {"recorded": sum(rec.snapshot().values())})
        rt.status = "ok"
        rt.stop.wait(duration if duration > 0 else None)
        rec.close()
    typer.echo(f"wrote {out}: {sum(rec.snapshot().values())} messages")


@app.command()
@_configured("replay")
def replay(
    cfg: Config,
    recording: Annotated[Path, typer.Argument(help="MCAP recording (from --record).")],
    speed: Annotated[float, typer.Option(help="Playback speed (1 = real time).", min=0.01)] = 1.0,
    topic: Annotated[
        list[str] | None,
        typer.Option(
            "--topic",
            help="Key suffixes to play (fnmatch, repeatable; default: sensors/* and sim/*, so "
            "the running services recompute everything else).",
            show_default=False,
        ),
    ] = None,
    all_: Annotated[
        bool, typer.Option("--all", help="Play every recorded key except health/*.")
    ] = False,
) -> None:
    """Play an MCAP recording back into the system, paced as recorded, stamps kept."""
    from mfrpinp.io.mcap_record import DEFAULT_REPLAY
    from mfrpinp.io.mcap_record import replay as play

    patterns = ["sensors/*", "sim/*", "state/*", "model/*"] if all_ else topic or DEFAULT_REPLAY
    if not recording.is_file():
        _fail(f"{recording}: no such file")
    raise typer.Exit(play(cfg, recording, speed, patterns))


@app.command()
@_configured("plot", log_level="warning", log_option=False)
def plot(
    cfg: Config,
    run: Annotated[
        Path,
        typer.Argument(
            help="Run folder of `up`, an MCAP recording, or a sensor log (ROS bag .db3/.mcap/"
            ".bag or folder, Warthog CSV, sim .npz)."
        ),
    ],
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Folder for the PNGs (default: next to it).")
    ] = None,
) -> None:
    """A run: trajectory with uncertainty band, per-state error and coverage over time. A sensor
    log: its streams (wheel speeds, IMU yaw rate, ICP/VO/truth paths), one line each. To PNG."""
    from mfrpinp.plot import PlotInputError, describe_log, is_run, plot_log, plot_run

    if not run.exists():
        raise PlotInputError(f"{run}: no such file or folder")
    if is_run(run):
        out = out or (run if run.is_dir() else run.with_suffix("").with_name(run.stem + "-plots"))
        files = plot_run(run, out, alpha=cfg.calibrator.alpha)
    else:
        from mfrpinp.io.logs import open_log

        data = open_log(run, cfg)
        for line in describe_log(data):
            typer.echo(line)
        out = out or run.parent / f"{run.name if run.is_dir() else run.stem}-plots"
        files = plot_log(data, out)
    typer.echo("wrote " + ", ".join(str(f) for f in files))


@app.command("eval")
def eval_(
    scenario: Annotated[
        str,
        typer.Option(
            help="sim-stationary, sim-terrain-change, sim-hf-denied, warthog or bag (your "
            "robot's log: --log, --config).",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output directory.")],
    log: Annotated[
        Path | None,
        typer.Option(
            "--log",
            help="warthog and bag: the real robot's log, any format (ROS bag .db3/.mcap/.bag, "
            "Warthog CSV, sim .npz; warthog's default: the Warthog CSV in ../shared/datasets); "
            "bag reads it with --config (default config/default.yaml) and --set.",
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed: simulator, weights, batches.", min=0)] = 0,
    seeds: Annotated[
        int,
        typer.Option(
            help="Run seeds seed … seed+N−1 (each in OUT/seed<k>/) and write OUT/seeds.json: "
            "mean and spread of the headline ratios.",
            min=1,
        ),
    ] = 1,
    iterations: Annotated[
        int | None,
        typer.Option(help="Iterations per learned model (default: train.iterations).", min=0),
    ] = None,
    duration: Annotated[
        float | None, typer.Option(help="Simulated log length [s] (sim scenarios).", min=1.0)
    ] = None,
    labels: Annotated[
        str, typer.Option(help="Training/one-step labels: ukf (fused states) or truth (sim).")
    ] = "ukf",
    quick: Annotated[
        bool, typer.Option("--quick", help="Short log, short segments (smoke tests).")
    ] = False,
    progress: Annotated[
        bool, typer.Option("--progress/--no-progress", help="Show progress bars.")
    ] = True,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    log_level: LogLevelOpt = "info",
) -> None:
    """Train every learned comparator on a scenario under one budget, run all comparators on
    its held-out part; write report.json, report.md, PNG plots and TUM trajectories."""
    _setup(None, None, log_level, "eval")  # logging only: the scenario builds its own config
    if labels not in ("ukf", "truth"):
        raise typer.BadParameter("use ukf or truth", param_hint="--labels")
    from mfrpinp.evaluation.report import seed_summary
    from mfrpinp.evaluation.runner import run_eval
    from mfrpinp.evaluation.scenarios import build_scenario

    reports = []  # a ScenarioError / EvalInputError (MfrpinpErrors) exits 2 with its message
    for k in range(seed, seed + seeds):
        sc = build_scenario(scenario, k, quick, log, tuple(set_ or ()), config, duration)
        where = out if seeds == 1 else out / f"seed{k}"
        reports.append(run_eval(sc, where, k, iterations, progress, labels))
    if seeds > 1:
        import json

        summary = seed_summary(reports)
        (out / "seeds.json").write_text(json.dumps(summary, indent=2) + "\n")
        for name, v in summary["ratios"].items():
            typer.echo(f"{name}: mean {v['mean']:.3f}, std {v['std']:.3f} over seeds {v['seeds']}")
    r = reports[-1]
    m = r["models"]
    tp = {k: m[k].get("trajectory_rmse_position") or float("nan") for k in m}
    typer.echo(
        f"wrote {out}/report.md: one-step RMSE MFR-PINP {m['mfrpinp']['rmse_one_step']:.4g}, "
        f"DKF {m['dkf']['rmse_one_step']:.4g}, g2 {m['g2']['rmse_one_step']:.4g}; trajectory "
        f"position RMSE MFR-PINP {tp['mfrpinp']:.4g} m, DKF {tp['dkf']:.4g} m, LF-only UKF "
        f"{tp['ukf_lf']:.4g} m ({r['seconds']:.0f} s)"
    )


@app.command()
def bench(
    out: Annotated[Path, typer.Option("--out", "-o", help="JSON file to write.")],
    only: Annotated[
        list[str] | None,
        typer.Option(help="Sections: inference, max_rate, train, system (repeatable)."),
    ] = None,
    seconds: Annotated[
        float, typer.Option(help="Measurement window of the timed sections [s].", min=1.0)
    ] = 30.0,
    log_level: LogLevelOpt = "warning",
) -> None:
    """Benchmarks (not tests): per-step inference compute (MFR-PINP, DKF, UKF; one thread), the
    highest sustained sensor rate, training it/s at batch 2000, and the five services over
    Zenoh at 50 Hz while the trainer trains (sensor->estimate latency, resident memory)."""
    _setup(None, None, log_level, "bench")
    from mfrpinp.benchmark import SECTIONS, run_bench

    bad = [s for s in (only or []) if s not in SECTIONS]
    if bad:
        known = ", ".join(SECTIONS)
        _fail(f"unknown section(s) {', '.join(bad)}; use {known}")
    run_bench(out, tuple(only or ()), seconds, typer.echo)
    typer.echo(f"wrote {out}")
