"""The sensors service as its own process over a real Zenoh router on loopback."""

from __future__ import annotations

import csv
import signal
import time

import numpy as np
import pytest

from conftest import WARTHOG_HEAD, wait_for
from mfrpinp.schemas import Imu, Keys, Odometry, Wheels

pytestmark = pytest.mark.slow

KEYS = Keys("mfrpinp", "sim0")
ALL = [KEYS.wheels, KEYS.imu, KEYS.odom("icp"), KEYS.odom("vo")]


def _wall_rate(arrivals: list[float], skip: int = 5) -> float:
    a = arrivals[skip:]
    return (len(a) - 1) / (a[-1] - a[0])


def _stamp_rate(msgs: list) -> float:
    t = np.array([m.stamp_ns for m in msgs], dtype=np.int64)
    return (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)


@pytest.mark.parametrize("speed", [1.0, 10.0])
def test_sim_streams_arrive_at_configured_rates(router, spawn, collector, speed):
    got = collector(ALL)
    seconds = 6.0  # of wall time we measure over
    proc = spawn(
        "service",
        "sensors",
        "--source",
        "sim",
        "--speed",
        f"{speed:g}",
        "--duration",
        f"{seconds * speed + 4:g}",
        *router.overrides(),
    )
    wait_for(lambda: got.count(KEYS.wheels) >= 5, 30, "the first wheel samples")
    t0 = time.monotonic()
    wait_for(lambda: time.monotonic() - t0 > seconds or proc.poll() is not None, seconds + 5, "run")
    assert proc.poll() is None, proc.stderr.read().decode()
    for key, nominal, tol in [
        (KEYS.wheels, 50.0, 2.0),
        (KEYS.imu, 50.0, 2.0),
        (KEYS.odom("icp"), 10.0, 1.5),  # dropouts make it a little lower
        (KEYS.odom("vo"), 5.0, 1.0),
    ]:
        wall = _wall_rate(got.arrivals[key])
        stamp = _stamp_rate(got.msgs[key])
        assert abs(wall / speed - nominal) <= tol * (1 if speed == 1 else 2), (key, wall)
        assert abs(stamp - nominal) <= tol, (key, stamp)
    wheels = got.msgs[KEYS.wheels]
    assert all(isinstance(m, Wheels) for m in wheels)
    assert isinstance(got.msgs[KEYS.imu][0], Imu) and got.msgs[KEYS.imu][0].mag is not None
    icp = got.msgs[KEYS.odom("icp")][0]
    assert isinstance(icp, Odometry) and icp.source == "icp"
    assert isinstance(got.msgs[KEYS.odom("vo")][0], Odometry)
    seqs = [m.seq for m in wheels]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)

    # SIGTERM while publishing: clean exit, code 0, within 2 s.
    t_sig = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(5)
    assert code == 0, proc.stderr.read().decode()
    assert time.monotonic() - t_sig < 2.0


def _expected_warthog_counts(path) -> dict[str, int]:
    """Independent oracle: de-duplicate the CSV with a plain row loop."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    n_wheels = n_icp = n_imu = 0
    prev = None
    for r in rows:
        w = (r["wheel_left_rad_s"], r["wheel_right_rad_s"])
        imu = tuple(r[k] for k in ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"))
        if prev is None or w != prev[0]:
            n_wheels += 1
        if prev is None or imu != prev[1]:
            n_imu += 1
        if float(r["icp_index"]) != 0 and (prev is None or r["icp_index"] != prev[2]):
            n_icp += 1
        prev = (w, imu, r["icp_index"])
    return {"wheels": n_wheels, "imu": n_imu, "icp": n_icp}


def test_warthog_replay_publishes_exact_deduplicated_counts(router, spawn, collector):
    expected = _expected_warthog_counts(WARTHOG_HEAD)
    assert expected["wheels"] < 1200 and expected["icp"] < 1200  # the log really holds values
    got = collector(ALL)
    proc = spawn(
        "service", "sensors", "--source", str(WARTHOG_HEAD), "--speed", "20", *router.overrides()
    )
    assert proc.wait(30) == 0, proc.stderr.read().decode()
    keys = {"wheels": KEYS.wheels, "imu": KEYS.imu, "icp": KEYS.odom("icp")}
    wait_for(
        lambda: all(got.count(keys[k]) >= n for k, n in expected.items()),
        10,
        f"all replayed data: {expected}, got { ({k: got.count(v) for k, v in keys.items()}) }",
    )
    assert {k: got.count(v) for k, v in keys.items()} == expected
    assert got.count(KEYS.odom("vo")) == 0
    # Recorded stamps are kept and strictly increase per stream.
    with open(WARTHOG_HEAD) as fh:
        first_stamp = int(fh.readlines()[1].split(",")[0])
    wheel_stamps = [m.stamp_ns for m in got.msgs[KEYS.wheels]]
    assert wheel_stamps[0] == first_stamp
    assert all(b > a for a, b in zip(wheel_stamps, wheel_stamps[1:], strict=False))


def test_bad_source_is_a_clear_error(spawn, tmp_path, router):
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    p = spawn("service", "sensors", "--source", str(bad), *router.overrides())
    assert p.wait(20) == 2
    assert "neither a sim .npz log, a Warthog CSV nor a ROS bag" in p.stderr.read().decode()
    p = spawn("service", "sensors", "--source", str(tmp_path / "nope.npz"), *router.overrides())
    assert p.wait(20) == 2
    assert "no such file" in p.stderr.read().decode()
