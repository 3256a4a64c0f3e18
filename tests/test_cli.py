"""The command line as a user meets it: help, clear errors, deterministic sim, `up` end to end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import free_port, mfrpinp_cmd, wait_for
from mfrpinp.io.simlog import load_log


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(mfrpinp_cmd(*args), capture_output=True, text=True, timeout=timeout)


def test_help_lists_commands():
    out = run("--help")
    assert out.returncode == 0
    for cmd in ("up", "sim", "topics", "service", "router", "config"):
        assert cmd in out.stdout
    out = run("service", "sensors", "--help")
    assert out.returncode == 0 and "--speed" in out.stdout and "--source" in out.stdout


def test_invalid_config_fails_at_start_naming_the_field(tmp_path):
    out = run("config", "--set", "robot.r_w=-0.1")
    assert out.returncode == 2
    assert "robot.r_w" in out.stderr
    bad = tmp_path / "c.yaml"
    bad.write_text("rates:\n  imu_hz: fast\n")
    out = run("sim", "--out", str(tmp_path / "x.npz"), "--config", str(bad))
    assert out.returncode == 2 and "rates.imu_hz" in out.stderr
    assert not (tmp_path / "x.npz").exists()


def test_bad_input_to_any_command_exits_2_with_one_line_naming_it(tmp_path):
    """Every MfrpinpError (config, recording, plot input, key file, log format) reaches the
    user the same way: exit code 2, one ``error:`` line on stderr, no traceback."""
    from typer.testing import CliRunner

    from mfrpinp.cli import app

    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_bytes(b"not an mcap file")
    bad_csv = tmp_path / "log.csv"
    bad_csv.write_text("this,is\nnot,a warthog log\n")
    keys = tmp_path / "keys"
    assert CliRunner().invoke(app, ["keys", "--out", str(keys)]).exit_code == 0
    cases = {
        ("config", "--set", "robot.m=-1"): "robot.m",
        ("replay", str(not_mcap)): "not a readable MCAP recording",
        ("plot", str(tmp_path / "nothing")): "no such file or folder",
        ("plot", str(bad_csv)): "neither a sim .npz log",
        ("keys", "--out", str(keys)): "exists",
        ("groundtruth", "--log", str(bad_csv), "--out", str(tmp_path / "f.npz")): str(bad_csv),
        ("eval", "--scenario", "nope", "--out", str(tmp_path / "ev")): "unknown scenario",
        ("eval", "--scenario", "bag", "--out", str(tmp_path / "ev")): "--log",
    }
    for args, named in cases.items():
        res = CliRunner().invoke(app, list(args))
        assert res.exit_code == 2, (args, res.output)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, res.stderr)
        assert named in lines[0], (args, lines[0])
        assert "Traceback" not in res.output
    assert not (tmp_path / "f.npz").exists()
    # The same through a real process (the installed entry point's path).
    out = run("replay", str(not_mcap))
    assert out.returncode == 2 and out.stderr.strip().startswith("error: ")
    assert len(out.stderr.strip().splitlines()) == 1


def test_config_command_prints_effective_values():
    out = run("config", "--set", "robot.m=12.5")
    assert out.returncode == 0 and "m: 12.5" in out.stdout and "fingerprint" in out.stdout


def test_sim_command_is_deterministic(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    for p in (a, b):
        out = run("sim", "--duration", "5", "--seed", "11", "--out", str(p))
        assert out.returncode == 0, out.stderr
        assert "wheels 250" in out.stdout
    la, lb = load_log(a), load_log(b)
    np.testing.assert_array_equal(la.imu.gyro, lb.imu.gyro)
    np.testing.assert_array_equal(la.truth.state, lb.truth.state)


def _thread_nice_and_cpus(pid: int) -> list[tuple[int, set[int]]]:
    """(niceness, allowed CPUs) of every thread of a running process, from /proc."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        out.append((int(fields[16]), os.sched_getaffinity(int(task.name))))  # stat field 19
    return out


@pytest.mark.slow
def test_up_runs_the_system_and_stops_cleanly(tmp_path):
    port = free_port()
    ep = f'zenoh.connect=["tcp/127.0.0.1:{port}"]'
    # The trainer at a configured niceness (7, not the default, so the config is what counts)
    # and, where this machine lets us use two CPUs, pinned to the last of them.
    avail = sorted(os.sched_getaffinity(0))
    pin = [avail[-1]] if len(avail) >= 2 else None
    sets = ["--set", ep, "--set", "trainer.nice=7"]
    if pin:
        sets += ["--set", f"trainer.cpus={json.dumps(pin)}"]
    run_dir = tmp_path / "run"
    up = subprocess.Popen(
        mfrpinp_cmd("up", *sets, "--duration", "60", "--run-dir", str(run_dir)),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        seen: dict = {}

        def wheels_flowing() -> bool:
            out = run("topics", "--duration", "1.5", "--json", "--set", ep)
            seen.update(json.loads(out.stdout))
            return any(
                t["key"].endswith("sensors/wheels") and t["hz_wall"] > 40 for t in seen["topics"]
            )

        wait_for(wheels_flowing, 40, "wheels published through the router started by `up`")
        assert "mfrpinp/sim0/alive/sensors" in seen["alive"]
        # Priorities on a shared machine: every thread of the trainer (torch's included) at
        # the configured niceness and on its CPUs; the robot's path (inference) untouched.
        procs = json.loads((run_dir / "processes.json").read_text())
        own = os.getpriority(os.PRIO_PROCESS, 0)
        trainer = _thread_nice_and_cpus(procs["trainer"]["pid"])
        assert len(trainer) >= 2, "the trainer should be running its threads by now"
        assert {n for n, _ in trainer} == {max(7, own)}, trainer
        if pin:
            assert all(c == set(pin) for _, c in trainer), trainer
        inference = _thread_nice_and_cpus(procs["inference"]["pid"])
        assert {n for n, _ in inference} == {own}
        assert all(c == set(avail) for _, c in inference)
        # A second `up` on the same port refuses clearly instead of fighting over it.
        second = run("up", "--set", ep, timeout=30)
        assert second.returncode == 2 and "already listens" in second.stdout
    finally:
        up.send_signal(signal.SIGINT)
        # up stops five services; the trainer may finish a batch-2000 step and checkpoint first.
        code = up.wait(60)
    assert code == 0, up.stdout.read().decode()[-2000:]
