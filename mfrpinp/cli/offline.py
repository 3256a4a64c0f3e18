"""Offline work on logs, with no bus: simulate a log, fuse it with the ground-truth UKF, train
the model, identify the robot's parameters, plot a run or a log."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from mfrpinp.cli.common import configured, fail, lf_only_sets
from mfrpinp.config import Config

LOG_HELP = (
    "A log: sim .npz, Warthog CSV, rosbag2 (.db3, .mcap or bag folder) or ROS 1 .bag (topics "
    "from ros.bag_topics; docs/log-formats.md)."
)


@configured("sim")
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


@configured("groundtruth", extra_sets=lf_only_sets)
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
        fail(f"--out {out}: must end in .npz or .csv")
    data = open_log(log, cfg)
    t0 = time.perf_counter()
    fused = fuse_log(data, cfg)
    save_fused(fused, out)
    span = (fused.stamp_ns[-1] - fused.stamp_ns[0]) * 1e-9
    msg = f"wrote {out}: {len(fused.stamp_ns)} states over {span:.1f} s"
    if data.truth is not None:
        from mfrpinp.core.geometry import wrap_angle
        from mfrpinp.core.stats import paper_rmse

        idx = np.searchsorted(data.truth.stamp_ns, fused.stamp_ns).clip(
            0, len(data.truth.stamp_ns) - 1
        )
        ref = data.truth.state[idx]
        pos = paper_rmse(fused.state[:, :2] - ref[:, :2])
        yaw = paper_rmse(wrap_angle(fused.state[:, 2:3] - ref[:, 2:3]))
        msg += f"; vs truth: position RMSE {pos:.3f} m, yaw RMSE {yaw:.3f} rad"
    typer.echo(msg + f" ({time.perf_counter() - t0:.1f} s)")


@configured("train")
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
    from mfrpinp.apps.training_run import run_training

    s = run_training(cfg, log, out, iterations, seed, hf, progress)  # type: ignore[arg-type]
    f, b = s["final"], s["baselines"]
    typer.echo(
        f"wrote {out}: {s['iterations']} iterations in {s['seconds']:.1f} s; held-out one-step "
        f"RMSE {f['rmse']:.4g} (LF NP {f['rmse_low']:.4g}, g1 {b['g1']['rmse']:.4g}, "
        f"g2 {b['g2']['rmse']:.4g}), NLL {f['nll']:.4g}"
    )


@configured("identify")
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
    from mfrpinp.core.log_samples import hf_states
    from mfrpinp.io.logs import open_log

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


@configured("plot", log_level="warning", log_option=False)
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
    from mfrpinp.apps.plot import PlotInputError, describe_log, is_run, plot_log, plot_run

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
