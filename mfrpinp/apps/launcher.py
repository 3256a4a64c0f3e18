"""``mfrpinp up``: the whole system as separate local processes, with a live dashboard.

:func:`process_specs` is the single description of what runs; later the compose file is checked
against it so the laptop and docker deployments cannot drift apart.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mfrpinp.config import Config, SecurityConfig, load_config
from mfrpinp.io.atomic import atomic_write_bytes


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    args: tuple[str, ...]  # arguments after `mfrpinp`


SERVICES = ("sensors", "groundtruth", "trainer", "calibrator", "inference")


def process_specs(
    speed: float,
    duration: float,
    with_router: bool,
    listen: str,
    state_dir: str,
    foxglove: bool = False,
) -> list[ProcessSpec]:
    """The processes of a local run, in start order (the robot starts last, once all listen).

    Each is exactly the command its compose service runs (``mfrpinp service NAME``; the live
    view ``mfrpinp foxglove`` with ``foxglove``).
    """
    specs = []
    if with_router:
        specs.append(ProcessSpec("router", ("router", "--listen", listen)))
    specs += [
        ProcessSpec("groundtruth", ("service", "groundtruth")),
        ProcessSpec("trainer", ("service", "trainer", "--state-dir", state_dir)),
        ProcessSpec("calibrator", ("service", "calibrator")),
        ProcessSpec("inference", ("service", "inference")),
        *([ProcessSpec("foxglove", ("foxglove",))] if foxglove else []),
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


def ephemeral_key_sets(sec: SecurityConfig, key_dir: Path) -> list[str]:
    """``--set`` overrides that sign a local run with a fresh key pair in ``key_dir``.

    The laptop path is signed with no setup: every ``up`` makes its own Ed25519 pair, the
    trainer and calibrator sign with it and inference trusts it, on top of any configured
    trusted keys. A configured ``security.signing_key`` is kept as it is (then nothing is made:
    the configured trusted keys must hold its public key). Remove the pair with
    :func:`remove_ephemeral_key` when the run ends.
    """
    if sec.signing_key is not None:
        return []
    from mfrpinp.io.keys import generate_keypair

    priv, pub = generate_keypair(key_dir, "model", force=True)
    trusted = [*sec.trusted_keys, str(pub.resolve())]
    return [
        f"security.signing_key={priv.resolve()}",
        f"security.trusted_keys={json.dumps(trusted)}",
    ]


def remove_ephemeral_key(key_dir: Path) -> None:
    """Delete a run's private key (the public key stays: it says who signed the run's models)."""
    (key_dir / "model.key").unlink(missing_ok=True)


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


class Supervisor:
    """Restarts a process of ``up`` that died abnormally, as compose's restart policy does.

    A process that exits with a non-zero status or is killed by a signal (``kill -9``) is
    started again with the same command after a back-off (0.5 s, doubling per restart within a
    minute, at most 30 s), and the restart is logged. A clean exit (0, e.g. the simulated robot
    reaching ``--duration``, or a service stopped with SIGTERM) is left alone. The current PIDs,
    restart counts and last exit codes are kept in ``<run>/processes.json``.
    """

    def __init__(
        self,
        specs: list[ProcessSpec],
        common: list[str],
        log_dir: Path,
        procs: dict[str, subprocess.Popen],
        state_file: Path,
        log: Callable[[str], None] = print,
    ) -> None:
        self.specs = {s.name: s for s in specs}
        self.common, self.log_dir, self.procs = common, log_dir, procs
        self.state_file, self.log = state_file, log
        self.restarts: dict[str, int] = {}
        self.last_exit: dict[str, int] = {}
        self._recent: dict[str, list[float]] = {}
        self._due: dict[str, float] = {}  # name -> when to restart it
        self.write()

    def check(self) -> list[str]:
        """Restart what is due; schedule what just died. Returns the names restarted now."""
        now = time.monotonic()
        restarted = []
        for name, p in list(self.procs.items()):
            code = p.poll()
            if code is None or code == 0 or name in self._due:
                continue
            recent = [t for t in self._recent.get(name, []) if now - t < 60.0]
            self._recent[name] = recent
            delay = min(0.5 * 2 ** len(recent), 30.0)
            self.last_exit[name] = code
            self._due[name] = now + delay
            how = f"killed by signal {-code}" if code < 0 else f"exited with status {code}"
            self.log(f"supervisor: {name} {how}; restarting in {delay:.1f} s")
        for name, due in list(self._due.items()):
            if now >= due:
                del self._due[name]
                self.procs[name] = _spawn(self.specs[name], self.common, self.log_dir)
                self.restarts[name] = self.restarts.get(name, 0) + 1
                self._recent.setdefault(name, []).append(now)
                self.log(
                    f"supervisor: restarted {name} (pid {self.procs[name].pid}, "
                    f"restart {self.restarts[name]})"
                )
                restarted.append(name)
        if restarted or self._due:
            self.write()
        return restarted

    def write(self) -> None:
        state = {
            name: {
                "pid": p.pid,
                "restarts": self.restarts.get(name, 0),
                "last_exit": self.last_exit.get(name),
                "running": p.poll() is None,
            }
            for name, p in self.procs.items()
        }
        # Atomic: readers never see half a file.
        atomic_write_bytes(self.state_file, json.dumps(state, indent=1).encode(), mode=0o644)


def stop_all(procs: dict[str, subprocess.Popen], timeout_s: float = 15.0) -> dict[str, int | None]:
    """SIGTERM every service (reverse start order), then the router once they are gone — a
    router closing under clients that are still closing their sessions was seen to hang —
    and SIGKILL what is left after the timeout (generous: the trainer checkpoints on SIGTERM)."""
    services = {n: p for n, p in procs.items() if n != "router"}
    routers = {n: p for n, p in procs.items() if n == "router"}
    for group in (services, routers):
        for p in reversed(list(group.values())):
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + timeout_s
        for p in group.values():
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
    foxglove: bool = False,
    record_ros2: Path | None = None,
) -> int:
    from rich.console import Console
    from rich.live import Live

    from mfrpinp.apps.dashboard import SystemMonitor
    from mfrpinp.io.keys import KeyFileError, load_trusted_keys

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
    if foxglove and port_open(*cfg.foxglove.host_port()):
        console.print(
            f"[red]error:[/] something already listens on {cfg.foxglove.url} (another live "
            "view?). Stop it or pick another with --set foxglove.url=ws://127.0.0.1:PORT."
        )
        return 2
    common = ["--log-level", log_level]
    if config_path is not None:
        common += ["--config", str(config_path)]
    run_dir.mkdir(parents=True, exist_ok=True)
    key_sets = ephemeral_key_sets(cfg.security, run_dir / "keys")
    for s in [*sets, *key_sets]:
        common += ["--set", s]
    # The dashboard trusts what inference trusts (the services' config, keys included).
    sec = load_config(config_path, [*sets, *key_sets]).security if key_sets else cfg.security
    try:
        trusted = load_trusted_keys(sec.trusted_keys) if sec.require_signatures else None
    except KeyFileError as exc:
        console.print(f"[red]error:[/] {exc}")
        return 2
    procs: dict[str, subprocess.Popen] = {}
    mon = None
    rec = None  # --record: every message of the run to MCAP
    rec2 = None  # --record-ros2: the streams and estimate as a ros2-profile MCAP
    try:
        specs = process_specs(
            speed, duration, with_router, endpoint, str(run_dir / "trainer"), foxglove
        )
        for spec in specs:
            if spec.name == "sensors":
                mon = SystemMonitor(cfg, run_dir, trusted)  # listen before the robot talks
                if record is not None and rec is None:
                    from mfrpinp.io.mcap_record import Recorder

                    rec = Recorder(cfg, record)
                if record_ros2 is not None and rec2 is None:
                    from mfrpinp.io.mcap_record import Recorder

                    rec2 = Recorder(cfg, record_ros2, ros2=True)
            procs[spec.name] = _spawn(spec, common, run_dir / "logs")
            if spec.name == "router" and not wait_port(host, port, 10.0, procs["router"]):
                console.print(f"[red]error:[/] the router did not start on {endpoint}")
                return 1
        console.print(
            f"mfrpinp up: {', '.join(procs)} on {endpoint}; run folder {run_dir} — Ctrl-C to stop"
        )
        if foxglove:
            console.print(
                f"Foxglove: Open connection -> Foxglove WebSocket -> {cfg.foxglove.url} "
                "(layout: docs/foxglove-layout.json)"
            )
        sup = Supervisor(
            specs, common, run_dir / "logs", procs, run_dir / "processes.json", console.log
        )
        with Live(console=console, refresh_per_second=2) as live:
            while True:
                time.sleep(0.5)  # dashboard refresh cadence
                sup.check()  # a crashed or killed process comes back (compose: restart policy)
                live.update(mon.render(procs))
                if procs["sensors"].poll() == 0:
                    break  # the simulated run is over
    except KeyboardInterrupt:
        pass
    finally:
        figs = mon.save(run_dir) if mon is not None else None
        if mon is not None:
            mon.close()
        codes = stop_all(procs)
        remove_ephemeral_key(run_dir / "keys")
        for r in (rec, rec2):
            if r is not None:
                r.close()  # after the services stopped: their last messages are in
    for r in (rec, rec2):
        if r is not None:
            console.print(f"recording: {r.path} ({sum(r.snapshot().values())} messages)")
    if figs is not None:
        console.print(f"run folder: {run_dir} (estimates.csv, metrics.json, trajectory.png, logs/)")
        console.print_json(data=figs)
    # -SIGTERM: stopped by our SIGTERM before its handler was installed (still starting up).
    bad = {n: c for n, c in codes.items() if c not in (0, None, -signal.SIGTERM)}
    if bad:
        console.print(f"[yellow]exit codes:[/] {bad} (see {run_dir / 'logs'})")
    return 0 if not bad else 1
