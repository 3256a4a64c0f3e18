"""The split robot/workstation deployment as real processes (helpers for the deployment tests).

Each side has its own router; the robot's router dials the workstation's over mutual TLS with
user/password, both routers enforce their access control (config/zenoh/*.json5), and each
service authenticates as itself. The processes run in a scratch folder laid out like the
repository root (``certs/`` made by scripts/gen-certs, ``keys/`` by ``mfrpinp keys``,
``config/`` linked), so the committed router configs are used exactly as docs/deployment.md
tells a user to.

Sides may live in Linux network namespaces (``ns``); the test process then reaches each router
over a Unix socket, which crosses network namespaces (it is a file).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mfrpinp.bus.bus import Bus
from mfrpinp.config import ZenohConfig
from mfrpinp.io.keys import generate_keypair
from mfrpinp.schemas import Keys

ROOT = Path(__file__).resolve().parent.parent
KEYS = Keys("mfrpinp", "sim0")
ROBOT_SERVICES = ("sensors", "inference")
WORKSTATION_SERVICES = ("groundtruth", "trainer", "calibrator")
# The committed router configs, used as they are by these tests and by compose.<side>.yaml.
ROUTER_CONFIG = {
    "robot": "config/zenoh/robot-router.yaml",
    "workstation": "config/zenoh/workstation-router.yaml",
}

# A small model and fast publication: this is about deployment, on a loaded 2-core machine.
SMALL = [
    "model.hidden=32", "model.heads=2", "model.latent_dim=8", "model.residual_persistence=false",
    "trainer.warmup_samples=300", "trainer.batch_size=128", "trainer.publish_every_iterations=10",
    "trainer.publish_every_s=1", "trainer.checkpoint_every_s=3",
    "calibrator.publish_every=10", "calibrator.window=100",
]  # fmt: skip


def gen_certs(out: Path, workstation_san: str) -> None:
    """Run scripts/gen-certs (the script a user runs) into ``out``."""
    subprocess.run(
        [str(ROOT / "scripts" / "gen-certs"), "--out", str(out), "--workstation-san",
         workstation_san],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip


@dataclass
class Side:
    """One host of the deployment: its router's local port, its namespace, its test socket."""

    name: str
    local_port: int
    ns: str | None
    sock: Path

    @property
    def local(self) -> str:
        return f"tcp/127.0.0.1:{self.local_port}"


@dataclass
class Deployment:
    """Starts and stops the deployment's processes; everything it started dies in :meth:`close`."""

    work: Path
    robot: Side
    workstation: Side
    link: str  # the robot router's connect endpoint (tls/<workstation address>:<port>)
    link_listen: str  # the workstation router's TLS listen endpoint
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    buses: list[Bus] = field(default_factory=list)
    restarts: dict[str, int] = field(default_factory=dict)

    @classmethod
    def create(
        cls,
        work: Path,
        robot: Side,
        workstation: Side,
        link: str,
        link_listen: str,
        workstation_san: str,
    ) -> Deployment:
        work.mkdir(parents=True, exist_ok=True)
        (work / "logs").mkdir(exist_ok=True)
        gen_certs(work / "certs", workstation_san)
        if not (work / "keys" / "model.key").exists():
            # As docs/deployment.md says: `mfrpinp keys --out keys`; the private key stays on
            # the workstation (trainer, calibrator), the robot gets the public key only.
            generate_keypair(work / "keys")
        if not (work / "config").exists():
            (work / "config").symlink_to(ROOT / "config")
        return cls(work, robot, workstation, link, link_listen)

    # -- processes -----------------------------------------------------------------------
    def _side(self, name: str) -> Side:
        return self.robot if name in ("robot-router", *ROBOT_SERVICES) else self.workstation

    def _popen(self, name: str, args: list[str]) -> subprocess.Popen:
        side = self._side(name)
        prefix = ["ip", "netns", "exec", side.ns] if side.ns else []
        env = {k: v for k, v in os.environ.items() if not k.startswith("MFRPINP")}
        env["PYTHONUNBUFFERED"] = "1"
        n = self.restarts.get(name, 0)
        log = (self.work / "logs" / f"{name}.{n}.log").open("wb")
        try:
            # `ip netns exec` execs the command: the PID is the service's own.
            p = subprocess.Popen(
                [*prefix, sys.executable, "-m", "mfrpinp", *args],
                cwd=self.work, env=env, stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip
        finally:
            log.close()
        self.procs[name] = p
        return p

    def start_routers(self) -> None:
        r, w = self.robot, self.workstation
        self._popen(
            "workstation-router",
            ["router", "--config", ROUTER_CONFIG["workstation"],
             "--listen", w.local, "--listen", self.link_listen,
             "--listen", f"unixsock-stream/{w.sock}", "--log-level", "info"],
        )  # fmt: skip
        self._popen(
            "robot-router",
            ["router", "--config", ROUTER_CONFIG["robot"], "--listen", r.local,
             "--listen", f"unixsock-stream/{r.sock}", "--connect", self.link,
             "--log-level", "info"],
        )  # fmt: skip
        deadline = time.monotonic() + 20
        while not (r.sock.exists() and w.sock.exists()):
            for n in ("robot-router", "workstation-router"):
                if self.procs[n].poll() is not None:
                    raise AssertionError(f"{n} exited: {self.log(n)}")
            if time.monotonic() > deadline:
                raise AssertionError("routers did not open their sockets in 20 s")
            time.sleep(0.05)  # waiting for a file to appear: there is no event to wait on

    def service_args(self, name: str, *extra: str, state_dir: Path | None = None) -> list[str]:
        side = self._side(name)
        sets = [
            f'zenoh.connect=["{side.local}"]', f"zenoh.user={name}",
            f"zenoh.password_file=certs/{name}.password", *SMALL,
        ]  # fmt: skip
        if name in ("trainer", "calibrator"):
            sets.append("security.signing_key=keys/model.key")
        if name == "inference":
            sets.append('security.trusted_keys=["keys/model.pub"]')
        args = ["service", name]
        if name == "trainer":
            args += ["--state-dir", str(state_dir or self.work / "trainer")]
        if name == "sensors":
            args += ["--source", "sim", "--speed", "2", "--duration", "600"]
        args += [*extra, "--log-level", "info"]
        for s in sets:
            args += ["--set", s]
        return args

    def start(self, name: str, *extra: str) -> subprocess.Popen:
        return self._popen(name, self.service_args(name, *extra))

    def kill9(self, name: str) -> None:
        p = self.procs[name]
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        self.restarts[name] = self.restarts.get(name, 0) + 1

    def log(self, name: str) -> str:
        n = self.restarts.get(name, 0)
        path = self.work / "logs" / f"{name}.{n}.log"
        return path.read_text()[-3000:] if path.exists() else "(no log)"

    def alive(self) -> dict[str, int | None]:
        return {n: p.poll() for n, p in self.procs.items()}

    # -- observing -----------------------------------------------------------------------
    def monitor_zenoh(self, side: Side) -> ZenohConfig:
        """The ``monitor`` identity, over the side's Unix socket (reaches into a namespace)."""
        return ZenohConfig(
            connect=(f"unixsock-stream/{side.sock}",),
            user="monitor",
            password_file=str(self.work / "certs" / "monitor.password"),
        )

    def bus(self, side: Side, name: str = "test-monitor") -> Bus:
        b = Bus(self.monitor_zenoh(side), name=name)
        self.buses.append(b)
        return b

    # -- teardown ------------------------------------------------------------------------
    def close(self) -> None:
        for b in self.buses:
            with contextlib.suppress(Exception):
                b.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 15
        for p in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(max(0.1, deadline - time.monotonic()))
            if p.poll() is None:
                p.kill()
                p.wait()


# -- network namespaces ------------------------------------------------------------------------


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=15)


def netns_unavailable() -> str | None:
    """Why namespaces cannot be used here, or None."""
    if shutil.which("ip") is None:
        return "`ip` (iproute2) is not installed"
    probe = f"mfrprobe{os.getpid()}"
    r = _ip("netns", "add", probe)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()} (needs root / CAP_SYS_ADMIN)"
    _ip("netns", "del", probe)
    return None


@dataclass
class VethPair:
    """Two fresh namespaces joined by a veth pair, names unique to this process."""

    robot_ns: str
    ws_ns: str
    robot_if: str
    ws_if: str
    robot_ip: str
    ws_ip: str

    def set_link(self, up: bool) -> None:
        r = _ip("-n", self.robot_ns, "link", "set", self.robot_if, "up" if up else "down")
        assert r.returncode == 0, r.stderr


@contextlib.contextmanager
def veth_namespaces() -> Iterator[VethPair]:
    """Create the namespaces and the veth link; always delete them (only these) afterwards."""
    pid = os.getpid()
    net = pid % 250 + 1
    pair = VethPair(
        robot_ns=f"mfrpinp-robot-{pid}", ws_ns=f"mfrpinp-ws-{pid}",
        robot_if=f"mfr{pid % 100000}r", ws_if=f"mfr{pid % 100000}w",
        robot_ip=f"10.231.{net}.1", ws_ip=f"10.231.{net}.2",
    )  # fmt: skip
    created: list[str] = []
    try:
        for ns in (pair.robot_ns, pair.ws_ns):
            r = _ip("netns", "add", ns)
            assert r.returncode == 0, r.stderr
            created.append(ns)
        steps = [
            ["link", "add", pair.robot_if, "type", "veth", "peer", "name", pair.ws_if],
            ["link", "set", pair.robot_if, "netns", pair.robot_ns],
            ["link", "set", pair.ws_if, "netns", pair.ws_ns],
            ["-n", pair.robot_ns, "addr", "add", f"{pair.robot_ip}/30", "dev", pair.robot_if],
            ["-n", pair.ws_ns, "addr", "add", f"{pair.ws_ip}/30", "dev", pair.ws_if],
            ["-n", pair.robot_ns, "link", "set", "lo", "up"],
            ["-n", pair.ws_ns, "link", "set", "lo", "up"],
            ["-n", pair.robot_ns, "link", "set", pair.robot_if, "up"],
            ["-n", pair.ws_ns, "link", "set", pair.ws_if, "up"],
        ]
        for step in steps:
            r = _ip(*step)
            assert r.returncode == 0, f"ip {' '.join(step)}: {r.stderr}"
        yield pair
    finally:
        # A veth whose peer is still in the root namespace (failure mid-setup) goes with it.
        _ip("link", "del", pair.robot_if)
        for ns in created:
            _ip("netns", "del", ns)


def health_of(msgs: list) -> dict:
    """The newest health message as a plain dict (for failure messages)."""
    return json.loads(msgs[-1].model_dump_json()) if msgs else {}
