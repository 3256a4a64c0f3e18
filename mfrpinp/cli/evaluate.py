"""Measurements: the comparator evaluation on a scenario (``eval``) and the benchmarks
(``bench``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mfrpinp.cli.common import ConfigOpt, LogLevelOpt, SetOpt, fail, setup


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
    setup(None, None, log_level, "eval")  # logging only: the scenario builds its own config
    if labels not in ("ukf", "truth"):
        raise typer.BadParameter("use ukf or truth", param_hint="--labels")
    from mfrpinp.apps.evaluation.report import seed_summary
    from mfrpinp.apps.evaluation.runner import run_eval
    from mfrpinp.apps.evaluation.scenarios import build_scenario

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
    setup(None, None, log_level, "bench")
    from mfrpinp.apps.benchmark.report import SECTIONS, run_bench

    bad = [s for s in (only or []) if s not in SECTIONS]
    if bad:
        known = ", ".join(SECTIONS)
        fail(f"unknown section(s) {', '.join(bad)}; use {known}")
    run_bench(out, tuple(only or ()), seconds, typer.echo)
    typer.echo(f"wrote {out}")
