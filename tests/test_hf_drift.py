"""The HF odometry's drift: odometer, drift σ, the world band, and where they reach the wire."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from mfrpinp.config import ConfigError, load_config
from mfrpinp.core.estimator import OnlineEstimator
from mfrpinp.core.hf_drift import Odometer, drift_std, travelled_m, world_std
from mfrpinp.core.sim import simulate
from mfrpinp.core.units import NS
from mfrpinp.ros.cdr import estimate_covariances
from mfrpinp.schemas import Estimate, FusedState

CFG = load_config(overrides=["model.context_len=4"], env={})


def _states(speed: float, n: int, dt_s: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    t = (np.arange(n) * dt_s * NS).astype(np.int64)
    x = np.zeros((n, 6))
    x[:, 0] = speed * np.arange(n) * dt_s
    x[:, 3] = speed
    return t, x


def test_the_odometer_integrates_speed_not_position_jumps():
    t, x = _states(1.0, 501)  # 10 s at 1 m/s
    assert travelled_m(t, x)[-1] == pytest.approx(10.0, rel=1e-9)
    # An ICP correction moves the position by 5 m with the robot standing still: no travel.
    still = np.zeros((100, 6))
    still[50:, 0] = 5.0
    assert travelled_m(t[:100], still)[-1] == 0.0
    # A gap over a second is not invented as travel; stale and non-finite states add nothing.
    odo = Odometer()
    odo.add(0, x[0])
    odo.add(5 * NS, x[10])
    assert odo.distance_m == 0.0
    odo.add(5 * NS + NS // 10, x[10])
    odo.add(5 * NS, x[10])  # older: ignored
    bad = x[10].copy()
    bad[3] = np.nan
    odo.add(6 * NS, bad)
    assert odo.distance_m == pytest.approx(0.1)
    # A clock reset (stamps far back) is a restarted source: its odometry starts from 0.
    odo.add(NS, x[10])
    odo.add(NS + NS // 10, x[10])
    assert odo.distance_m == pytest.approx(0.1)
    odo.add(NS + NS // 5, x[10])
    assert odo.distance_m == pytest.approx(0.2)
    # The stream function is the odometer (one mechanism).
    odo = Odometer()
    np.testing.assert_array_equal(
        travelled_m(t, x), [odo.add(int(a), b) for a, b in zip(t, x, strict=True)]
    )


def test_drift_std_follows_the_configured_rates_and_world_std_adds_it_on_the_pose():
    cfg = load_config(
        overrides=["groundtruth.hf_drift_m_per_m=0.01", "groundtruth.hf_yaw_drift_rad_per_m=0.001"],
        env={},
    )
    d = drift_std(100.0, cfg)
    np.testing.assert_allclose(d, [1.0 / np.sqrt(2), 1.0 / np.sqrt(2), 0.1])
    assert np.hypot(d[0], d[1]) == pytest.approx(1.0)  # the RMS drift length is rate · distance
    off = load_config(
        overrides=["groundtruth.hf_drift_m_per_m=0", "groundtruth.hf_yaw_drift_rad_per_m=0"],
        env={},
    )
    np.testing.assert_array_equal(drift_std(100.0, off), 0.0)
    s = np.array([0.3, 0.4, 0.1, 0.2, 0.2, 0.05])
    w = world_std(s, np.array([0.4, 0.3, 0.0]))
    np.testing.assert_allclose(w, [0.5, 0.5, 0.1, 0.2, 0.2, 0.05])
    np.testing.assert_array_equal(world_std(s, None), s)
    with pytest.raises(ConfigError, match="hf_drift_m_per_m"):
        load_config(overrides=["groundtruth.hf_drift_m_per_m=-0.1"], env={})


def test_the_estimator_publishes_drift_that_grows_with_distance_and_follows_the_hf_odometer():
    log = simulate(CFG, 8.0, seed=3)
    w, tr, imu = log.wheels, log.truth, log.imu
    est = OnlineEstimator(CFG)
    truth = dict(zip(tr.stamp_ns.tolist(), tr.state, strict=True))
    outs, j = [], 0
    for i, (t, u) in enumerate(zip(w.stamp_ns.tolist(), w.omega, strict=True)):
        while j < len(imu.stamp_ns) and imu.stamp_ns[j] <= t:
            est.on_imu(int(imu.stamp_ns[j]), imu.gyro[j], imu.accel[j])
            j += 1
        o = est.on_wheels(t, u)
        if o is not None:
            outs.append(o)
        if t in truth and i < 100:  # HF for 2 s, then a denial
            est.on_hf(t, truth[t])
    d = np.array([o.drift_std for o in outs])
    assert np.all(np.isfinite(d)) and np.all(d >= 0)
    assert np.all(np.diff(d[:, 0]) >= 0) and d[-1, 0] > d[10, 0] > 0
    # Its own odometer ≈ the truth's distance travelled.
    dist = travelled_m(tr.stamp_ns, tr.state)[-1]
    want = drift_std(dist, CFG)
    np.testing.assert_allclose(d[-1], want, rtol=0.1)
    # An HF state that says how far its odometry has travelled sets the odometer.
    est.on_hf(int(w.stamp_ns[-1]), est.state[:6], np.eye(6) * 1e-4, distance_m=1000.0)
    o = est.on_wheels(int(w.stamp_ns[-1]) + NS // 50, w.omega[-1])
    np.testing.assert_allclose(o.drift_std, drift_std(1000.0, CFG), rtol=1e-3)


def test_drift_on_the_wire_is_validated_and_reaches_the_ros_pose_covariance():
    base = dict(
        stamp_ns=1, seq=0, target_stamp_ns=2, mean=[0.0] * 6, std_raw=[0.1] * 6,
        std=[0.1] * 6, q_hat=1.0, mode="physics", cov_raw=np.eye(6) * 0.01,
    )  # fmt: skip
    e = Estimate(**base, drift_std=[0.3, 0.4, 0.05])
    pose, _ = estimate_covariances(e)
    np.testing.assert_allclose(np.diag(pose.reshape(6, 6))[[0, 1, 5]], [0.1, 0.17, 0.0125])
    pose0, _ = estimate_covariances(Estimate(**base))
    np.testing.assert_allclose(np.diag(pose0.reshape(6, 6))[[0, 1, 5]], 0.01)
    for bad in ([-0.1, 0, 0], [0.1, 0.1], [np.nan, 0, 0]):
        with pytest.raises(ValidationError):
            Estimate(**base, drift_std=bad)
    with pytest.raises(ValidationError):
        FusedState(stamp_ns=1, seq=0, mean=[0.0] * 6, cov=np.eye(6), distance_m=-1.0)
    assert FusedState(stamp_ns=1, seq=0, mean=[0.0] * 6, cov=np.eye(6)).distance_m is None
