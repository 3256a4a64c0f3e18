"""``mfrpinp service ...``: each service of the system as its own process (what ``up`` and
compose start). The robot-side ones (``sensors``, ``inference``) import no torch."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from mfrpinp.bus.teardown import exit_process
from mfrpinp.cli.common import Commands, RecordOpt, RecordRos2Opt, configured, fail, lf_only_sets
from mfrpinp.config import Config

service_app = typer.Typer(
    cls=Commands,
    help="Run one service of the system as its own process (what `up` and compose start).",
    no_args_is_help=True,
)


def _calibrator_mode(options: dict[str, Any]) -> list[str]:
    """``--mode`` as the ``--set`` line it stands for (``extra_sets`` of ``configured``)."""
    return [f"calibrator.mode={options['mode']}"] if options["mode"] else []


@service_app.command("sensors")
@configured("sensors")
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
        fail(f"--source {source!r}: no such file (use 'sim' or a log path)")
    with _recording(cfg, record, record_ros2):
        code = run(cfg, source, speed, duration, seed, loop, restamp, lossless)
    exit_process(code)


@service_app.command("groundtruth")
@configured("groundtruth", extra_sets=lf_only_sets)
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
        code = run(cfg)
    exit_process(code)


@service_app.command("calibrator")
@configured("calibrator", extra_sets=_calibrator_mode)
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
        code = run(cfg)
    exit_process(code)


@service_app.command("trainer")
@configured("trainer")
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
        fail(f"--seed-log: {exc}")
    with _recording(cfg, record, record_ros2):
        code = run(cfg, state_dir, seed_logs=seeds)
    exit_process(code)


@service_app.command("inference")
@configured("inference")
def service_inference(
    cfg: Config,
    record: RecordOpt = None,
    record_ros2: RecordRos2Opt = None,
) -> None:
    """Publish state/estimate on every wheel sample (physics until weights arrive)."""
    from mfrpinp.services.inference.service import run

    with _recording(cfg, record, record_ros2):
        code = run(cfg)
    exit_process(code)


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
