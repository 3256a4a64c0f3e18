"""Shared fixtures: free ports, a real router process, service processes, a collector."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from mfrpinp.apps.launcher import wait_port
from mfrpinp.bus.bus import Bus
from mfrpinp.config import Config, ZenohConfig, load_config

FIXTURES = Path(__file__).parent / "fixtures"
WARTHOG_HEAD = FIXTURES / "warthog-grass-a-head.csv"


def free_port() -> int:
    with contextlib.closing(socket.socket()) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``pred`` until true; fail the test with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@dataclass
class Endpoint:
    endpoint: str

    def overrides(self) -> list[str]:
        return ["--set", f'zenoh.connect=["{self.endpoint}"]']

    def config(self, *extra: str) -> Config:
        return load_config(overrides=[f'zenoh.connect=["{self.endpoint}"]', *extra], env={})

    def zenoh(self) -> ZenohConfig:
        return self.config().zenoh


def mfrpinp_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "mfrpinp", *args]


def _child_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MFRPINP")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def router() -> Iterator[Endpoint]:
    """A real router process on a free loopback port."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        mfrpinp_cmd("router", "--listen", ep, "--log-level", "warning"), env=_child_env()
    )
    try:
        assert wait_port("127.0.0.1", port, 15.0, proc), "router did not start"
        yield Endpoint(ep)
    finally:
        stop_process(proc, signal.SIGTERM, 5)


def stop_process(proc: subprocess.Popen, sig: int, timeout_s: float) -> None:
    """Send ``sig``; kill the process if it has not exited after ``timeout_s``."""
    proc.send_signal(sig)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture
def spawn() -> Iterator[Callable[..., subprocess.Popen]]:
    """Start ``mfrpinp ARGS`` processes; anything still running at teardown is killed."""
    procs: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        p = subprocess.Popen(
            mfrpinp_cmd(*args), env=_child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


@pytest.fixture
def model_keys(tmp_path_factory) -> list[str]:
    """``--set`` options that sign (trainer, calibrator) and verify (inference) with a fresh
    Ed25519 pair, as `mfrpinp up` does by itself."""
    from mfrpinp.io.keys import generate_keypair

    priv, pub = generate_keypair(tmp_path_factory.mktemp("keys"))
    return ["--set", f"security.signing_key={priv}", "--set", f'security.trusted_keys=["{pub}"]']


@dataclass
class Collected:
    """Messages received per key, with their wall-clock arrival times."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    msgs: dict[str, list] = field(default_factory=dict)
    arrivals: dict[str, list[float]] = field(default_factory=dict)

    def add(self, msg: object, key: str) -> None:
        with self.lock:
            self.msgs.setdefault(key, []).append(msg)
            self.arrivals.setdefault(key, []).append(time.monotonic())

    def count(self, key: str) -> int:
        with self.lock:
            return len(self.msgs.get(key, []))


@pytest.fixture
def collector(router: Endpoint) -> Iterator[Callable[..., Collected]]:
    """``collect(keys)`` subscribes (in this test process) to each key and records messages."""
    buses: list[Bus] = []

    def collect(keys: list[str], msg_type: type | None = None) -> Collected:
        bus = Bus(router.zenoh(), name="test-collector")
        buses.append(bus)
        out = Collected()
        for k in keys:
            bus.subscribe(k, msg_type, out.add, queue_depth=1_000_000)
        return out

    yield collect
    for b in buses:
        b.close()
