"""Ground-truth fusion: offline accuracy, output grid, causality, bad input, the service."""

from __future__ import annotations

import math
import signal
import subprocess
import time
from dataclasses import replace

import numpy as np
import pytest

from conftest import WARTHOG_HEAD, mfrpinp_cmd, wait_for
from mfrpinp.bus.bus import Bus
from mfrpinp.config import load_config
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.groundtruth import GroundTruthFuser, fuse_log, mag_heading
from mfrpinp.core.sim import simulate
from mfrpinp.io.fused import load_fused
from mfrpinp.io.logs import open_log
from mfrpinp.schemas import FusedState, Health, Keys

CFG = load_config(env={})
LF_ONLY = load_config(overrides=["groundtruth.sources=[wheels, imu]"], env={})


@pytest.fixture(scope="module")
def sim_log():
    return simulate(CFG, 60.0, seed=5)


def _errors(fused, truth):
    idx = np.searchsorted(truth.stamp_ns, fused.stamp_ns).clip(0, len(truth.stamp_ns) - 1)
    ref = truth.state[idx]
    pos = float(np.sqrt(np.mean(np.sum((fused.state[:, :2] - ref[:, :2]) ** 2, axis=1))))
    yaw = float(np.sqrt(np.mean(wrap_angle(fused.state[:, 2] - ref[:, 2]) ** 2)))
    return pos, yaw


def test_full_fusion_tracks_truth_and_beats_lf_only(sim_log):
    full = fuse_log(sim_log, CFG)
    lf = fuse_log(sim_log, LF_ONLY)
    pos, yaw = _errors(full, sim_log.truth)
    lf_pos, _ = _errors(lf, sim_log.truth)
    assert pos < 0.1 and yaw < 0.03, (pos, yaw)
    assert lf_pos > 3 * pos  # dead reckoning drifts without ICP/VO
    for f in (full, lf):
        assert np.all(np.isfinite(f.state)) and np.all(np.isfinite(f.cov))
        assert np.all(np.linalg.eigvalsh(0.5 * (f.cov + np.swapaxes(f.cov, 1, 2))) > 0)


def test_outputs_on_a_fixed_grid_at_50_hz(sim_log):
    f = fuse_log(sim_log, CFG)
    period = 1_000_000_000 // 50
    assert np.all(f.stamp_ns % period == 0)
    assert np.all(np.diff(f.stamp_ns) == period)
    assert len(f.stamp_ns) >= 50 * 60 - 2


def test_yaw_output_has_no_jumps_across_pi(sim_log):
    f = fuse_log(sim_log, CFG)
    crossings = np.sum(np.abs(np.diff(f.state[:, 2])) > math.pi)
    assert crossings >= 2  # the test drive really crosses ±π
    assert np.max(np.abs(wrap_angle(np.diff(f.state[:, 2])))) < 0.1
    assert np.all(f.state[:, 2] > -math.pi) and np.all(f.state[:, 2] <= math.pi)


def test_output_at_a_tick_uses_only_data_stamped_up_to_it(sim_log):
    """Cut the log at T: every output already emitted must equal the full run's."""
    full = fuse_log(sim_log, CFG)
    cut_ns = int(20.5e9)

    def upto(stream):
        if stream is None:
            return None
        keep = stream.stamp_ns <= cut_ns
        kw = {
            k: (v[keep] if isinstance(v, np.ndarray) and len(v) == len(keep) else v)
            for k, v in vars(stream).items()
        }
        return type(stream)(**kw)

    short = replace(
        sim_log, **{n: upto(getattr(sim_log, n)) for n in ("wheels", "imu", "icp", "vo")}
    )
    part = fuse_log(short, CFG)
    n = len(part.stamp_ns)
    assert part.stamp_ns[-1] <= cut_ns
    np.testing.assert_array_equal(part.stamp_ns, full.stamp_ns[:n])
    np.testing.assert_allclose(part.state, full.state[:n], rtol=0, atol=1e-12)


def test_bad_values_are_rejected_counted_and_the_output_stays_finite(sim_log):
    fuser = GroundTruthFuser(CFG)
    w = sim_log.wheels
    outs = []
    for i in range(200):
        t = int(w.stamp_ns[i])
        omega = w.omega[i]
        if i == 50:
            omega = np.array([np.nan, 1.0])
        if i == 60:
            outs += fuser.feed_odom("icp", t, [0.0, 0.0, 0.0], np.diag([0.01, 0.01, np.nan]))
        if i == 70:
            outs += fuser.feed_odom("icp", t, [0.0, 0.0, 0.0], np.diag([0.01, -0.01, 0.01]))
        if i == 80:
            outs += fuser.feed_imu(t - 40_000_000, [0, 0, 0.1], [0, 0, 9.8])  # 40 ms stale
        outs += fuser.feed_wheels(t, omega)
        outs += fuser.feed_imu(t, sim_log.imu.gyro[i], sim_log.imu.accel[i])
    c = fuser.counters()
    assert c["wheels.rejected"] == 1
    assert c["icp.rejected"] == 2
    assert c["imu.out_of_order"] == 1
    assert c["accepted"] > 390
    assert outs and all(np.all(np.isfinite(o.mean)) and np.all(np.isfinite(o.cov)) for o in outs)


def test_streams_outside_sources_are_not_fused(sim_log):
    fuser = GroundTruthFuser(LF_ONLY)
    assert fuser.feed_odom("icp", 1, [0, 0, 0], np.eye(3)) == []
    assert fuser.counters()["icp.not_fused"] == 1


def test_mag_heading():
    for th in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert mag_heading([math.cos(th), -math.sin(th), 0.3]) == pytest.approx(th)


def test_warthog_log_fuses():
    cfg = load_config("config/warthog.yaml", env={})
    log = open_log(WARTHOG_HEAD, cfg)
    f = fuse_log(log, cfg)
    assert np.all(np.isfinite(f.state))
    assert len(f.stamp_ns) > 50 * 50
    fuser_counts = GroundTruthFuser(cfg)  # same config constructs: icp is a configured sensor
    assert "icp" in fuser_counts.ukf.counters()


def test_groundtruth_cli_writes_trajectory(tmp_path):
    log = tmp_path / "s.npz"
    assert subprocess.run(mfrpinp_cmd("sim", "--duration", "8", "--out", str(log))).returncode == 0
    out = tmp_path / "f.npz"
    r = subprocess.run(
        mfrpinp_cmd("groundtruth", "--log", str(log), "--out", str(out)),
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "position RMSE" in r.stdout
    f = load_fused(out)
    assert f.state.shape[1] == 6 and len(f.stamp_ns) >= 8 * 50 - 2
    bad = subprocess.run(
        mfrpinp_cmd("groundtruth", "--log", str(log), "--out", str(tmp_path / "f.txt")),
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "must end in .npz or .csv" in bad.stderr


@pytest.mark.slow
def test_service_fuses_live_streams_and_survives_garbage(router, spawn, collector):
    keys = Keys("mfrpinp", "sim0")
    got = collector([keys.groundtruth, keys.health("groundtruth"), keys.imu])
    gt = spawn("service", "groundtruth", *router.overrides())
    wait_for(lambda: got.count(keys.health("groundtruth")) >= 1, 30, "groundtruth health")
    sensors = spawn("service", "sensors", "--speed", "5", "--duration", "60", *router.overrides())
    wait_for(lambda: got.count(keys.groundtruth) >= 500, 60, "500 fused states")

    # Garbage on the sensor keys must be rejected and counted, not crash the service.
    with Bus(router.zenoh(), "vandal") as bus:
        raw = bus.session.declare_publisher(keys.wheels)
        for payload in (b"\x00\x01garbage", b"\x81\xa1t\xa6Wheels", b""):
            raw.put(payload)
        n0 = got.count(keys.groundtruth)
        wait_for(lambda: got.count(keys.groundtruth) > n0 + 100, 30, "fusion to continue")

        def rejected() -> int:
            h = got.msgs[keys.health("groundtruth")][-1]
            assert isinstance(h, Health)
            return h.counters.get(f"rejected:{keys.wheels}", 0)

        wait_for(lambda: rejected() >= 3, 10, "health to count the 3 rejected payloads")
        raw.undeclare()

    states = got.msgs[keys.groundtruth]
    assert all(isinstance(m, FusedState) and m.source == "ukf" for m in states)
    covs = np.array([m.cov for m in states])
    assert np.all(np.isfinite([m.mean for m in states]))
    assert np.all(np.linalg.eigvalsh(covs) > 0)  # PSD (strictly) after the wire round trip
    t = np.array([m.stamp_ns for m in states], dtype=np.int64)
    assert np.all(np.diff(t) > 0)
    stamp_hz = (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)
    assert abs(stamp_hz - 50.0) < 1.0, stamp_hz
    # Paced at --speed 5: stream seconds per wall second, the slope of a line through every
    # (arrival, stamp) pair past the first 100 — a catch-up burst after a stall on a loaded
    # machine moves it little (two points' span did: 273 Hz in a loaded CI run).
    arr = np.asarray(got.arrivals[keys.groundtruth][100 : len(states)])
    speed = np.polyfit(arr - arr[0], (t[100 : 100 + len(arr)] - t[100]) * 1e-9, 1)[0]
    # The service keeps the pace of its input: the sensors' own pace (IMU arrivals, same fit),
    # which a loaded machine can slow below the --speed asked for (seen: 4.04 in a CI run).
    imu = got.msgs[keys.imu]
    ti = np.array([m.stamp_ns for m in imu], dtype=np.int64)
    ai = np.asarray(got.arrivals[keys.imu][: len(imu)])
    sent = np.polyfit(ai[100:] - ai[100], (ti[100:] - ti[100]) * 1e-9, 1)[0]
    assert 2.5 < sent < 5.4, sent  # the sender ran at roughly the pace asked for
    assert abs(speed - sent) < 0.4, (speed, sent)
    h = got.msgs[keys.health("groundtruth")][-1]
    assert h.counters["ukf.accepted"] > 0 and h.counters["ukf.icp.accepted"] > 0

    t_sig = time.monotonic()
    gt.send_signal(signal.SIGTERM)
    assert gt.wait(5) == 0
    assert time.monotonic() - t_sig < 2.0
    sensors.kill()


@pytest.fixture(scope="module")
def long_log():
    return simulate(CFG, 120.0, seed=7)


def _pos_error_series(fused, truth):
    idx = np.searchsorted(truth.stamp_ns, fused.stamp_ns).clip(0, len(truth.stamp_ns) - 1)
    return np.hypot(*(fused.state[:, :2] - truth.state[idx, :2]).T)


def test_icp_vo_fusion_is_far_better_than_lf_only_over_120s(long_log):
    full, _ = _errors(fuse_log(long_log, CFG), long_log.truth)
    lf, _ = _errors(fuse_log(long_log, LF_ONLY), long_log.truth)
    assert full <= 0.3 * lf, (full, lf)


def test_error_grows_without_icp_and_recovers_within_2s(long_log):
    t0 = long_log.start_ns()
    gap = (t0 + int(50e9), t0 + int(70e9))
    fused = fuse_log(long_log.withheld("icp", *gap), CFG)
    err = _pos_error_series(fused, long_log.truth)
    t = fused.stamp_ns
    before = err[(t > gap[0] - int(20e9)) & (t < gap[0])]
    late_gap = err[(t > gap[1] - int(5e9)) & (t < gap[1])]
    after = err[(t > gap[1] + int(2e9)) & (t < gap[1] + int(10e9))]
    with_icp = float(np.sqrt(np.mean(before**2)))
    assert np.sqrt(np.mean(late_gap**2)) > 2 * with_icp  # drift without the absolute source
    assert np.sqrt(np.mean(after**2)) < 1.5 * with_icp + 0.01, (with_icp, after.max())


@pytest.mark.parametrize("hold", [True, False])
def test_silent_encoders_hold_their_last_reading(hold):
    """A driver that publishes only on change is silent at standstill: the zero must hold."""
    cfg = load_config(overrides=[f"groundtruth.hold_wheels={hold}"], env={})
    fuser = GroundTruthFuser(cfg)
    period = 20_000_000
    t = 0
    for _ in range(100):  # 2 s driving at 0.5 m/s
        t += period
        fuser.feed_wheels(t, [14.7, 14.7])
        fuser.feed_imu(t, [0, 0, 0], [0, 0, 9.81])
    fuser.feed_wheels(t + period, [0.0, 0.0])  # one last reading: stopped; then silence
    for _ in range(250):  # 5 s of IMU only
        t += period
        fuser.feed_imu(t, [0, 0, 0], [0, 0, 9.81])
    speed = float(np.hypot(*fuser.ukf.peek(t).mean[3:5]))
    if hold:
        assert speed < 0.02 and fuser.counters()["wheels.held"] > 100
    else:
        assert fuser.counters()["wheels.held"] == 0
