"""Commands that run or talk to the live system over Zenoh: the whole system on one machine
(``up``), a router, the topic monitor, the Foxglove live view, the health check, and MCAP
recording and replay."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from mfrpinp.cli.common import (
    ConfigOpt,
    LogLevelOpt,
    RecordOpt,
    RecordRos2Opt,
    SetOpt,
    configured,
    fail,
    setup,
)
from mfrpinp.config import Config


def _foxglove_url(options: dict[str, Any]) -> list[str]:
    """``--url`` as the ``--set`` line it stands for (``extra_sets`` of ``configured``)."""
    return [f"foxglove.url={options['url']}"] if options["url"] is not None else []


@configured("router")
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


@configured("topics", log_level="warning")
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
    from mfrpinp.apps.monitor import TopicMonitor, render_table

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


@configured("foxglove", extra_sets=_foxglove_url)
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
    from mfrpinp.apps.liveview.server import run_foxglove
    from mfrpinp.apps.liveview.topics import layout_json

    if layout is not None:
        try:
            layout.write_text(layout_json(cfg))
        except ImportError:
            fail("the layout needs foxglove-sdk: pip install 'mfrpinp[viz]'")
        except OSError as exc:
            fail(f"cannot write {layout}: {exc.strerror}")
        typer.echo(f"wrote {layout} (Foxglove: Layouts -> Import from file)")
        raise typer.Exit(0)
    raise typer.Exit(run_foxglove(cfg, typer.echo))


def _wait(duration: float) -> None:
    import threading

    threading.Event().wait(duration if duration > 0 else None)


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
    cfg = setup(config, set_, log_level, "up")
    from mfrpinp.apps.launcher import run_up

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


@configured("health", log_level="warning", log_option=False)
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


@configured("record")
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


@configured("replay")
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
    from mfrpinp.io.mcap_replay import DEFAULT_REPLAY
    from mfrpinp.io.mcap_replay import replay as play

    patterns = ["sensors/*", "sim/*", "state/*", "model/*"] if all_ else topic or DEFAULT_REPLAY
    if not recording.is_file():
        fail(f"{recording}: no such file")
    raise typer.Exit(play(cfg, recording, speed, patterns))
