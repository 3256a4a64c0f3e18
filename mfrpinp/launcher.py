"""``mfrpinp up``: the whole system as separate local processes, with a live dashboard.

:func:`process_specs` is the single description of what runs; later the compose file is checked
against it so the laptop and docker deployments cannot drift apart.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from mfrpinp.config import Config


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    args: tuple[str, ...]  # arguments after `mfrpinp`


SERVICES = ("sensors", "groundtruth", "trainer", "calibrator", "inference")


def process_specs(
    speed: float, duration: float, with_router: bool, listen: str, state_dir: str
) -> list[ProcessSpec]:
    """The processes of a local run, in start order (the robot starts last, once all listen).

    Each is exactly the ``mfrpinp service NAME`` command a compose service runs.
    """
    specs = []
    if with_router:
        specs.append(ProcessSpec("router", ("router", "--listen", listen)))
    specs += [
        ProcessSpec("groundtruth", ("service", "groundtruth")),
        ProcessSpec("trainer", ("service", "trainer", "--state-dir", state_dir)),
        ProcessSpec("calibrator", ("service", "calibrator")),
        ProcessSpec("inference", ("service", "inference")),
        ProcessSpec(
            "sensors",
            (
                "service",
                "sensors",
                "--source",
                "sim",
                "--speed",
                f"{speed:g}",
                "--duration",
                f"{duration:g}",
            ),
        ),
    ]
    return specs


def tcp_host_port(endpoint: str) -> tuple[str, int]:
    """``tcp/127.0.0.1:7447`` → ``("127.0.0.1", 7447)``."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or not port.isdigit():
        raise ValueError(f"`up` needs a tcp/host:port endpoint, got {endpoint!r}")
    return host.strip("[]"), int(port)


def port_open(host: str, port: int) -> bool:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def wait_port(host: str, port: int, timeout_s: float, proc: subprocess.Popen | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if port_open(host, port):
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.05)  # polling a TCP port: there is no event to wait on
    return False


def _spawn(spec: ProcessSpec, common: list[str], log_dir: Path) -> subprocess.Popen:
    log_dir.mkdir(parents=True, exist_ok=True)
    with (log_dir / f"{spec.name}.log").open("ab") as fh:
        return subprocess.Popen(
            [sys.executable, "-m", "mfrpinp", *spec.args, *common],
            stdout=fh,
            stderr=subprocess.STDOUT,
        )


def stop_all(procs: dict[str, subprocess.Popen], timeout_s: float = 15.0) -> dict[str, int | None]:
    """SIGTERM every child (reverse start order), then SIGKILL what is left after the timeout
    (generous: the trainer writes its checkpoint on SIGTERM)."""
    for p in reversed(list(procs.values())):
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + timeout_s
    for p in procs.values():
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(max(0.0, deadline - time.monotonic()))
        if p.poll() is None:
            p.kill()
            p.wait()
    return {name: p.returncode for name, p in procs.items()}


def run_up(
    cfg: Config,
    config_path: Path | None,
    sets: list[str],
    speed: float,
    duration: float,
    with_router: bool,
    log_level: str,
    run_dir: Path,
    record: Path | None = None,
) -> int:
    from rich.console import Console
    from rich.live import Live

    from mfrpinp.dashboard import SystemMonitor

    console = Console()
    endpoint = cfg.zenoh.connect[0]
    host, port = tcp_host_port(endpoint)
    if with_router and port_open(host, port):
        console.print(
            f"[red]error:[/] something already listens on {endpoint} (another `mfrpinp up`?). "
            "Stop it, use --no-router to join it, or pick another port with "
            f"--set 'zenoh.connect=[\"tcp/127.0.0.1:{port + 1}\"]'."
        )
        return 2
    common = ["--log-level", log_level]
    if config_path is not None:
        common += ["--config", str(config_path)]
    for s in sets:
        common += ["--set", s]
    run_dir.mkdir(parents=True, exist_ok=True)
    procs: dict[str, subprocess.Popen] = {}
    mon = None
    rec = None  # --record: every message of the run to MCAP
    try:
        specs = process_specs(speed, duration, with_router, endpoint, str(run_dir / "trainer"))
        for spec in specs:
            if spec.name == "sensors":
                mon = SystemMonitor(cfg, run_dir)  # listen before the robot starts talking
                if record is not None and rec is None:
                    from mfrpinp.io.mcap_record import Recorder

                    rec = Recorder(cfg, record)
            procs[spec.name] = _spawn(spec, common, run_dir / "logs")
            if spec.name == "router" and not wait_port(host, port, 10.0, procs["router"]):
                console.print(f"[red]error:[/] the router did not start on {endpoint}")
                return 1
        console.print(
            f"mfrpinp up: {', '.join(procs)} on {endpoint}; run folder {run_dir} — Ctrl-C to stop"
        )
        with Live(console=console, refresh_per_second=2) as live:
            while True:
                time.sleep(0.5)  # dashboard refresh cadence
                live.update(mon.render(procs))
                if procs["sensors"].poll() is not None:
                    break  # the simulated run is over
    except KeyboardInterrupt:
        pass
    finally:
        figs = mon.save(run_dir) if mon is not None else None
        if mon is not None:
            mon.close()
        codes = stop_all(procs)
        if rec is not None:
            rec.close()  # after the services stopped: their last messages are in
    if rec is not None:
        console.print(f"recording: {record} ({sum(rec.snapshot().values())} messages)")
    if figs is not None:
        console.print(f"run folder: {run_dir} (estimates.csv, metrics.json, trajectory.png, logs/)")
        console.print_json(data=figs)
    bad = {n: c for n, c in codes.items() if c not in (0, None)}
    if bad:
        console.print(f"[yellow]exit codes:[/] {bad} (see {run_dir / 'logs'})")
    return 0 if not bad else 1
