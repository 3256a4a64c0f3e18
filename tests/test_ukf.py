"""Tests of the ground-truth UKF: engine against FilterPy, angles across ±π, input policy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints as FpPoints
from filterpy.kalman import UnscentedKalmanFilter as FpUKF
from pydantic import ValidationError

from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.ukf import (
    REJECT_REASONS,
    CovarianceError,
    MerweScaledSigmaPoints,
    PlanarUkf,
    SensorFusionConfig,
    UkfConfig,
    UnscentedKalmanFilter,
    angle_add_fn,
    angle_mean_fn,
    angle_residual_fn,
    ensure_pd,
    fuse_vector,
)

SIGMA_PARAMS = [(1e-3, 2.0, 0.0), (0.5, 2.0, 1.0), (1.0, 2.0, -1.0)]
# FilterPy agreement: 1e-9 wherever float64 allows it. With robot_localization's alpha = 1e-3 the
# weights are about ±1e5..1e6 and *any* implementation's mean carries a rounding error of about
# eps·|x|/alpha² ≈ 1e-9·|x| per step (the same bound holds against the exact Kalman filter), so
# there the two implementations can only agree to ~1e-8.
ORACLE_PARAMS = [
    (0.1, 2.0, 0.0, 1e-9),
    (0.5, 2.0, 1.0, 1e-9),
    (1.0, 2.0, -1.0, 1e-9),
    (1e-3, 2.0, 0.0, 1e-7),
]
S = 1_000_000_000  # ns per second
MS = 1_000_000


def _wrapdiff(a, b, angle_idx=()):
    d = np.asarray(a, float) - np.asarray(b, float)
    for i in angle_idx:
        d[..., i] = wrap_angle(d[..., i])
    return np.abs(d)


# ----------------------------------------------------------------------------- FilterPy oracle


def _pair(n, m, fx, alpha, beta, kappa, angle_x=(), angle_z=(), **ours_kw):
    kw = {}
    fp_kw = {}
    if angle_x:
        kw = dict(
            x_mean_fn=angle_mean_fn(angle_x),
            x_residual_fn=angle_residual_fn(angle_x),
            x_add_fn=angle_add_fn(angle_x),
        )
        fp_kw = dict(
            x_mean_fn=kw["x_mean_fn"],
            residual_x=kw["x_residual_fn"],
            state_add=kw["x_add_fn"],
        )
    if angle_z:
        fp_kw.update(z_mean_fn=angle_mean_fn(angle_z), residual_z=angle_residual_fn(angle_z))
    ours = UnscentedKalmanFilter(n, fx, alpha=alpha, beta=beta, kappa=kappa, **kw, **ours_kw)
    pts = FpPoints(
        n, alpha, beta, kappa, subtract=kw.get("x_residual_fn", np.subtract)
    )  # fp's sigma point i = subtract(x, -U_i): with a wrapping residual that is our wrapped add
    fp = FpUKF(dim_x=n, dim_z=m, dt=0.1, hx=None, fx=fx, points=pts, **fp_kw)
    return ours, fp


def _compare_run(ours, fp, hx, x0, P0, Q_rate, R, zs, dts, angle_x=(), angle_z=(), tol=1e-9):
    ours.x, ours.P = x0.copy(), P0.copy()
    ours.Q_rate = Q_rate
    fp.x, fp.P = x0.copy(), P0.copy()
    ours_zr = angle_residual_fn(angle_z) if angle_z else None
    ours_zm = angle_mean_fn(angle_z) if angle_z else None
    for z, dt in zip(zs, dts, strict=True):
        ours.predict(dt)
        fp.Q = Q_rate * dt
        fp.predict(dt=dt)
        assert _wrapdiff(ours.x, fp.x, angle_x).max() <= tol
        assert np.abs(ours.P - fp.P).max() <= tol
        ours.update(z, R, hx, z_mean_fn=ours_zm, z_residual_fn=ours_zr)
        fp.update(z, R=R, hx=hx)
        assert _wrapdiff(ours.x, fp.x, angle_x).max() <= tol
        assert np.abs(ours.P - fp.P).max() <= tol


def test_weights_match_filterpy():
    for alpha, beta, kappa in SIGMA_PARAMS:
        ours = MerweScaledSigmaPoints(5, alpha, beta, kappa)
        fp = FpPoints(5, alpha, beta, kappa)
        np.testing.assert_allclose(ours.Wm, fp.Wm, rtol=1e-14)
        np.testing.assert_allclose(ours.Wc, fp.Wc, rtol=1e-14)
        assert math.isclose(ours.Wm.sum(), 1.0, rel_tol=1e-9)
        x, P = np.arange(5.0), np.diag([1.0, 2, 3, 4, 5]) + 0.1
        np.testing.assert_allclose(
            ours.sigma_points(x, P), fp.sigma_points(x, P), rtol=1e-12, atol=1e-12
        )


@pytest.mark.parametrize("alpha,beta,kappa,tol", ORACLE_PARAMS)
def test_linear_model_matches_filterpy(alpha, beta, kappa, tol):
    def fx(x, dt):
        F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1.0]])
        return F @ x

    def hx(x):
        return x[[0, 2]]

    rng = np.random.default_rng(1)
    ours, fp = _pair(4, 2, fx, alpha, beta, kappa)
    dts = rng.uniform(0.02, 0.3, 12)
    zs = [np.array([0.5 * i, -0.2 * i]) + rng.normal(0, 0.1, 2) for i in range(12)]
    _compare_run(
        ours,
        fp,
        hx,
        np.array([0.0, 1, 0, -0.5]),
        np.diag([0.5, 1.0, 0.5, 1.0]),
        np.diag([0.01, 0.1, 0.01, 0.1]),
        np.diag([0.04, 0.09]),
        zs,
        dts,
        tol=tol,
    )


def _ctrv(x, dt):
    px, py, v, th, w = x
    return np.array(
        [px + v * math.cos(th) * dt, py + v * math.sin(th) * dt, v, wrap_angle(th + w * dt), w]
    )


def _range_bearing(x):
    dx, dy = 3.0 - x[0], 4.0 - x[1]
    return np.array([math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - x[3])])


@pytest.mark.parametrize("alpha,beta,kappa,tol", ORACLE_PARAMS)
def test_nonlinear_model_matches_filterpy(alpha, beta, kappa, tol):
    rng = np.random.default_rng(2)
    ours, fp = _pair(5, 2, _ctrv, alpha, beta, kappa)
    n = 10
    zs = [np.array([5.0 - 0.2 * i, 0.9]) + rng.normal(0, 0.02, 2) for i in range(n)]
    _compare_run(
        ours,
        fp,
        _range_bearing,
        np.array([0.0, 0.0, 1.0, 0.2, 0.1]),
        np.diag([0.1, 0.1, 0.05, 0.01, 0.01]),
        np.diag([1e-3, 1e-3, 0.05, 1e-3, 0.01]),
        np.diag([0.01, 0.002]),
        zs,
        rng.uniform(0.05, 0.2, n),
        tol=tol,
    )


@pytest.mark.parametrize("alpha,beta,kappa,tol", ORACLE_PARAMS)
def test_nonlinear_with_angles_across_pi_matches_filterpy(alpha, beta, kappa, tol):
    """Same engine plumbing with angle-aware mean/residual/add on both sides, θ crossing ±π."""
    rng = np.random.default_rng(3)
    ours, fp = _pair(5, 2, _ctrv, alpha, beta, kappa, angle_x=(3,), angle_z=(1,))
    n = 12
    x0 = np.array([0.0, 0.0, 1.0, 2.9, 1.5])  # θ̇ = 1.5 rad/s: passes +π after ~0.2 s
    truth = [x0]
    for _ in range(n):
        truth.append(_ctrv(truth[-1], 0.1))
    zs = [_range_bearing(t) + rng.normal(0, 0.01, 2) for t in truth[1:]]
    _compare_run(
        ours,
        fp,
        _range_bearing,
        x0,
        np.diag([0.1, 0.1, 0.05, 0.02, 0.05]),
        np.diag([1e-3, 1e-3, 0.05, 1e-3, 0.01]),
        np.diag([0.01, 0.002]),
        zs,
        np.full(n, 0.1),
        angle_x=(3,),
        angle_z=(1,),
        tol=tol,
    )


@pytest.mark.parametrize("alpha,beta,kappa,tol", ORACLE_PARAMS)
def test_planar_motion_model_matches_filterpy(alpha, beta, kappa, tol):
    """The planar robot model through the engine vs FilterPy, pose updates, yaw through ±π."""
    pf = PlanarUkf()

    def fx_point(x, dt):
        return pf.motion(x[None, :], dt)[0]

    def hx(x):
        return x[:3]

    ours, fp = _pair(8, 3, fx_point, alpha, beta, kappa, angle_x=(2,), angle_z=(2,))
    rng = np.random.default_rng(4)
    x0 = np.array([0.0, 0.0, 3.0, 1.0, 0.0, 0.8, 0.1, 0.8])
    zs, t = [], x0
    for _ in range(10):
        t = fx_point(t, 0.1)
        zs.append(t[:3] + rng.normal(0, [0.02, 0.02, 0.01]))
    _compare_run(
        ours,
        fp,
        hx,
        x0,
        np.diag([0.1, 0.1, 0.05, 0.1, 0.05, 0.1, 0.5, 0.5]),
        np.diag(pf.config.process_noise.as_tuple()),
        np.diag([4e-4, 4e-4, 1e-4]),
        zs,
        np.full(10, 0.1),
        angle_x=(2,),
        angle_z=(2,),
        tol=tol,
    )


def test_linear_update_is_the_kalman_filter_with_R():
    """P⁺ = P − K S Kᵀ with S = H P Hᵀ + R (robot_localization #711 drops R)."""
    ukf = UnscentedKalmanFilter(3, lambda x, dt: x, alpha=1e-3)
    ukf.x = np.array([1.0, 2.0, 3.0])
    ukf.P = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 0.5]])
    H = np.array([[1.0, 0, 0], [0, 1.0, 1.0]])
    R = np.diag([0.5, 0.2])
    z = np.array([1.5, 4.0])
    P0, x0 = ukf.P.copy(), ukf.x.copy()
    res = ukf.update(z, R, lambda x: H @ x)
    Sk = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(Sk)
    np.testing.assert_allclose(res.S, Sk, atol=1e-9)
    np.testing.assert_allclose(ukf.x, x0 + K @ (z - H @ x0), atol=1e-9)
    np.testing.assert_allclose(ukf.P, (np.eye(3) - K @ H) @ P0, atol=1e-9)


# ----------------------------------------------------------------------------- angles


def _angle_filter(alpha, kappa=0.0):
    f = angle_residual_fn([0])
    return UnscentedKalmanFilter(
        1,
        lambda x, dt: x,
        alpha=alpha,
        kappa=kappa,
        x_mean_fn=angle_mean_fn([0]),
        x_residual_fn=f,
        x_add_fn=angle_add_fn([0]),
    )


def test_yaw_mean_straddling_pi_with_negative_central_weight():
    ukf = _angle_filter(alpha=1e-3)
    assert ukf.Wm[0] < -1e5  # the robot_localization default: huge negative central weight
    ukf.x, ukf.P = np.array([math.pi - 5e-5]), np.array([[0.01]])
    sig = ukf.sigma_points()[:, 0]
    assert sig.max() > 3.14 and sig.min() < -3.14  # the sigma points really straddle ±π
    naive = float(ukf.Wm @ sig)  # plain weighted mean of the wrapped points: off by 2π·W_i
    assert abs(naive - (math.pi - 5e-5)) > 1e3
    ukf.predict(1.0)
    assert _wrapdiff(ukf.x, [math.pi - 5e-5], [0])[0] < 1e-9
    assert ukf.P[0, 0] == pytest.approx(0.01, rel=1e-6)


@pytest.mark.parametrize("alpha,kappa,var", [(1e-3, 0.0, 4.0), (1.0, -0.9, 1.5**2)])
def test_sincos_mean_flips_but_ours_does_not(alpha, kappa, var):
    """With a negative central weight, atan2(Σ W sin, Σ W cos) can point the opposite way.

    For tight sigma points the resultant Σ W e^{iθ} ≈ e^{iθ̄}(1 − P_θθ/2): with positive weights
    that cannot happen, with W₀ < 0 it flips once P_θθ > 2 (an uninitialised heading).
    """
    ukf = _angle_filter(alpha=alpha, kappa=kappa)
    assert ukf.Wm[0] < 0
    theta = math.pi - 0.2
    ukf.x, ukf.P = np.array([theta]), np.array([[var]])
    sig = ukf.sigma_points()[:, 0]
    sincos = math.atan2(ukf.Wm @ np.sin(sig), ukf.Wm @ np.cos(sig))
    assert abs(wrap_angle(sincos - theta)) > 3.0  # points the opposite way
    ukf.predict(0.1)
    assert _wrapdiff(ukf.x, [theta], [0])[0] < 1e-12


@pytest.mark.parametrize("alpha", [1e-3, 1.0])
def test_innovation_is_wrapped(alpha):
    ukf = _angle_filter(alpha)
    ukf.x, ukf.P = np.array([math.pi - 0.01]), np.array([[0.01]])
    res = ukf.update(
        np.array([-math.pi + 0.01]),
        np.array([[0.01]]),
        lambda x: x,
        z_mean_fn=angle_mean_fn([0]),
        z_residual_fn=angle_residual_fn([0]),
    )
    assert res.innovation[0] == pytest.approx(0.02, abs=1e-9)
    assert _wrapdiff(ukf.x, [math.pi], [0])[0] < 1e-9  # halfway, across the branch cut
    assert ukf.P[0, 0] == pytest.approx(0.005, rel=1e-6)


def test_planar_yaw_straddling_pi_predict_and_update():
    f = PlanarUkf()
    x = np.array([1.0, 2.0, math.pi - 1e-5, 0.5, 0.0, 0.0, 0.0, 0.0])
    f.set_state(x, np.diag([0.01, 0.01, 0.01, 0.01, 0.01, 1e-4, 0.01, 0.01]), t_ns=0)
    sig = f.sigma_points()[:, 2]
    assert sig.max() > 3.14 and sig.min() < -3.14
    est = f.predict_to(20 * MS)
    assert _wrapdiff(est.mean[2], math.pi - 1e-5)[()] < 1e-6
    # ẋ = E[u cos θ] = u cos θ̄ · exp(−σ_θ²/2) for Gaussian θ (the UT keeps that term)
    assert est.mean[3] == pytest.approx(-0.5 * math.exp(-0.005), abs=1e-4)
    out = f.update_pose("icp", 20 * MS, [1.0 - 0.01, 2.0, -math.pi + 0.01], [1e-4, 1e-4, 1e-4])
    assert out.status == "fused"
    yaw = f.x[2]
    assert abs(yaw) > 3.13  # pulled towards the measurement, across the cut, not to 0
    assert np.all(np.isfinite(f.P))


def _circle_run(cfg: UkfConfig, seconds: float = 30.0, seed: int = 0):
    """A robot on a circle (u = 1 m/s, r = 0.5 rad/s) whose yaw passes ±π repeatedly."""
    rng = np.random.default_rng(seed)
    u, r, th0 = 1.0, 0.5, 2.5
    rad = u / r
    cx, cy = -rad * math.sin(th0), rad * math.cos(th0)  # centre so that the start is (0, 0)

    def truth(t):
        th = th0 + r * t
        return np.array([cx + rad * math.sin(th), cy - rad * math.cos(th), wrap_angle(th)])

    f = PlanarUkf(cfg)
    outs, errs = [], []
    for k in range(int(seconds * 50)):
        t = k * 20 * MS
        ts = t / S
        f.update_wheel_twist("wheels", t + 1 * MS, u + rng.normal(0, 0.02), r + rng.normal(0, 0.05))
        f.update_imu(
            "imu",
            t + 3 * MS,
            gyro=[0.0, 0.0, r + rng.normal(0, 0.01)],
            accel=[rng.normal(0, 0.05), u * r + rng.normal(0, 0.05), 9.81],
        )
        if k % 5 == 0:
            p = truth(ts + 0.01) + rng.normal(0, [0.02, 0.02, 0.005])
            f.update_pose("icp", t + 10 * MS, p, [4e-4, 4e-4, 2.5e-5])
        est = f.predict_to(t + 20 * MS)
        outs.append(est)
        errs.append(_wrapdiff(est.mean[:3], truth(ts + 0.02), [2]))
    return f, outs, np.array(errs)


@pytest.mark.parametrize("alpha", [1e-3, 0.5])
def test_circle_through_pi_has_no_yaw_jump(alpha):
    f, outs, errs = _circle_run(UkfConfig(alpha=alpha), seconds=20.0)
    yaw = np.array([o.mean[2] for o in outs])
    assert np.all(np.abs(yaw) <= math.pi)
    wraps = np.sum(np.abs(np.diff(yaw)) > math.pi)
    assert wraps >= 2  # the yaw really crossed the branch cut
    assert np.max(np.abs(wrap_angle(np.diff(yaw)))) < 0.1
    late = errs[100:]
    assert late[:, :2].max() < 0.1 and late[:, 2].max() < 0.05
    # Transport terms: the centripetal accelerometer reading does not create lateral speed.
    assert abs(f.x[4]) < 0.05
    o = outs[-1]
    speed = math.hypot(o.mean[3], o.mean[4])
    assert speed == pytest.approx(1.0, abs=0.05)
    assert np.all(np.isfinite(o.cov)) and np.all(np.linalg.eigvalsh(o.cov) > 0)


def test_motion_model_keeps_a_circle_with_centripetal_acceleration():
    cfg = UkfConfig(accel_time_constant_s=None)
    f = PlanarUkf(cfg)
    x0 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.5, 0.0, 0.5])
    out = f.motion(x0[None], 3.0)[0]
    # circle of radius 2 about (0, 2); after 3 s θ = 1.5 rad
    assert out[0] == pytest.approx(2 * math.sin(1.5), abs=1e-6)
    assert out[1] == pytest.approx(2 - 2 * math.cos(1.5), abs=1e-6)
    assert out[3] == pytest.approx(1.0, abs=1e-9) and abs(out[4]) < 1e-9


# ----------------------------------------------------------------------------- input policy


def _ready_filter(cfg: UkfConfig | None = None) -> PlanarUkf:
    f = PlanarUkf(cfg)
    for k in range(10):
        t = k * 20 * MS
        f.update_wheel_twist("wheels", t + MS, 0.0, 0.0)
        f.update_imu("imu", t + 2 * MS, gyro=[0, 0, 0.0], accel=[0, 0, 9.81])
        if k % 5 == 0:
            f.update_pose("icp", t + 3 * MS, [1.0, 2.0, 0.5], [1e-3, 1e-3, 1e-4])
    f.predict_to(200 * MS)
    return f


def _assert_sane(f: PlanarUkf):
    assert np.all(np.isfinite(f.x)) and np.all(np.isfinite(f.P))
    assert np.array_equal(f.P, f.P.T)
    np.linalg.cholesky(f.P)


GOOD_POSE = [1.0, 2.0, 0.5]
GOOD_VAR = [1e-3, 1e-3, 1e-4]


@pytest.mark.parametrize(
    "pose,var,reason",
    [
        ([np.nan, 2.0, 0.5], GOOD_VAR, "nonfinite_value"),
        ([1.0, np.inf, 0.5], GOOD_VAR, "nonfinite_value"),
        (GOOD_POSE, [1e-3, np.nan, 1e-4], "nonfinite_variance"),
        (GOOD_POSE, [1e-3, np.inf, 1e-4], "nonfinite_variance"),
        (GOOD_POSE, [1e-3, -1e-3, 1e-4], "negative_variance"),
        (GOOD_POSE, [[1.0, 2.0, 0], [2.0, 1.0, 0], [0, 0, 1.0]], "not_psd"),
    ],
)
def test_bad_values_and_variances_are_rejected(pose, var, reason):
    f = _ready_filter()
    x0, P0 = f.x, f.P
    out = f.update_pose("icp", 200 * MS, pose, var)
    assert out.status == "rejected" and out.reason == reason
    c = f.counters()["icp"]
    assert c["rejected"][reason] == 1 and c["rejected_total"] == 1
    assert np.array_equal(f.x, x0) and np.array_equal(f.P, P0)
    _assert_sane(f)


def test_zero_variance_is_clamped_and_used():
    f = _ready_filter()
    out = f.update_pose("icp", 200 * MS, [1.01, 2.0, 0.5], [0.0, 0.0, 0.0])
    assert out.status == "fused"
    assert f.counters()["icp"]["clamped"] == 1
    floor = f.config.sensors["icp"].min_variance
    assert np.all(np.diag(f.P)[:3] >= 0.5 * floor)
    _assert_sane(f)


def test_out_of_order_duplicate_and_too_old_stamps():
    f = _ready_filter()
    t_last = 103 * MS  # last icp stamp in _ready_filter
    dup = f.update_pose("icp", t_last, GOOD_POSE, GOOD_VAR)
    assert (dup.status, dup.reason) == ("rejected", "duplicate_stamp")
    ooo = f.update_pose("icp", t_last - 50 * MS, GOOD_POSE, GOOD_VAR)
    assert (ooo.status, ooo.reason) == ("rejected", "out_of_order")
    # newer than icp's last stamp, but older than the filter time (200 ms) by > tolerance
    old = f.update_pose("icp", 150 * MS, GOOD_POSE, GOOD_VAR)
    assert (old.status, old.reason) == ("rejected", "too_old")
    c = f.counters()["icp"]
    assert c["rejected"]["duplicate_stamp"] == 1
    assert c["out_of_order"] == 2
    # within the tolerance: fused at the filter time
    late = f.update_pose("icp", 195 * MS, GOOD_POSE, GOOD_VAR)
    assert late.status == "fused" and f.counters()["icp"]["late_fused"] == 1
    assert f.time_ns == 200 * MS
    with pytest.raises(TypeError):
        f.update_pose("icp", 0.3, GOOD_POSE, GOOD_VAR)
    with pytest.raises(KeyError):
        f.update_pose("gps", 300 * MS, GOOD_POSE, GOOD_VAR)
    _assert_sane(f)


def test_first_pose_initialises_pose():
    f = PlanarUkf()
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.002], [0.0, 0.002, 0.01]])
    out = f.update_pose("icp", 5 * S, [3.0, -4.0, 7.0], cov)  # yaw given off-branch: wrapped
    assert out.status == "initialised"
    np.testing.assert_allclose(f.x[:3], [3.0, -4.0, wrap_angle(7.0)], atol=1e-12)
    np.testing.assert_allclose(f.P[:3, :3], cov, atol=1e-15)
    assert np.all(f.P[:3, 3:] == 0)
    assert f.initialized["x"] and f.initialized["yaw"] and not f.initialized["vx"]
    assert f.time_ns == 5 * S
    second = f.update_pose("icp", 5 * S + 100 * MS, [3.0, -4.0, 0.7], cov)
    assert second.status == "fused"


def test_first_twist_initialises_velocity_and_3d_components_are_ignored():
    f = PlanarUkf()
    out = f.update(
        "wheels",
        0,
        ["vx", "vy", "vz", "vyaw", "vroll"],
        [0.7, 0.0, np.nan, 0.2, np.nan],  # unused 3-D components are not inspected
        [0.01, 0.01, 1.0, 0.04, 1.0],
    )
    assert out.status == "initialised"
    np.testing.assert_allclose(f.x[3:6], [0.7, 0.0, 0.2])
    ign = f.update("wheels", 20 * MS, ["z"], [0.0], [1.0])
    assert ign.status == "ignored"


# ----------------------------------------------------------------------------- gating


def test_gating_rejects_ten_sigma_outlier():
    f = _ready_filter()
    var = np.array(GOOD_VAR)
    sig = math.sqrt(f.P[0, 0] + var[0])
    x0, P0 = f.x, f.P
    out = f.update_pose("icp", 200 * MS, [1.0 + 10 * sig, 2.0, 0.5], var)
    assert out.status == "gated" and out.mahalanobis == pytest.approx(10, rel=0.05)
    assert np.array_equal(f.x, x0) and np.array_equal(f.P, P0)
    ok = f.update_pose("icp", 201 * MS, [1.0 + 2 * sig, 2.0, 0.5], var)
    assert ok.status == "fused"
    c = f.counters()["icp"]
    assert c["gated"] == 1 and c["accepted"] == 3


def test_gate_reset_after_consecutive_outliers():
    sensors = dict(UkfConfig().sensors)
    sensors["icp"] = sensors["icp"].model_copy(update={"reset_after_gated": 3})
    f = _ready_filter(UkfConfig(sensors=sensors))
    statuses = []
    for i in range(5):  # the pose source jumped by 5 m for good
        t = 200 * MS + i * 100 * MS
        f.update_wheel_twist("wheels", t, 0.0, 0.0)
        statuses.append(f.update_pose("icp", t + MS, [6.0, 2.0, 0.5], GOOD_VAR).status)
    assert statuses[:4] == ["gated", "gated", "gated", "reset"]
    assert statuses[4] == "fused"
    assert f.x[0] == pytest.approx(6.0, abs=0.01)
    assert f.counters()["icp"]["gate_resets"] == 1


def test_covariance_stays_spd_over_long_random_run():
    rng = np.random.default_rng(7)
    f = PlanarUkf()
    t = 0
    for _ in range(2000):
        t += int(rng.integers(1, 40)) * MS
        kind = rng.integers(0, 4)
        if kind == 0:
            f.update_wheel_twist("wheels", t, rng.normal(0.5, 0.5), rng.normal(0, 1.0))
        elif kind == 1:
            f.update_imu("imu", t, gyro=rng.normal(0, 1, 3), accel=rng.normal(0, 2, 3))
        elif kind == 2:
            pose = rng.normal(0, 5, 3) if rng.random() < 0.1 else f.x[:3] + rng.normal(0, 0.05, 3)
            A = rng.normal(0, 0.05, (3, 3))
            f.update_pose("icp", t, pose, A @ A.T + 1e-8 * np.eye(3))
        else:
            f.update_pose("vo", t, f.x[:3] + rng.normal(0, 0.05, 3))
        _assert_sane(f)
        assert -math.pi < f.x[2] <= math.pi
    c = f.counters()
    assert sum(c[s]["accepted"] for s in ("wheels", "imu", "icp", "vo")) > 1300
    assert c["icp"]["gated"] > 0


# ----------------------------------------------------------------------------- timeouts, modes


def test_sensor_timeout_and_recovery():
    f = PlanarUkf()
    for k in range(100):  # 2 s of IMU at 50 Hz; wheels silent from 0.5 s to 1.5 s
        t = k * 20 * MS
        f.update_imu("imu", t, gyro=[0, 0, 0.0], accel=[0, 0, 9.81])
        if t < 500 * MS or t >= 1500 * MS:
            f.update_wheel_twist("wheels", t + MS, 0.0, 0.0)
        if t == 1000 * MS:
            assert f.sensor_health()["wheels"]["state"] == "stale"
            assert f.sensor_health()["icp"]["state"] == "never"
    h = f.sensor_health()
    assert h["wheels"]["state"] == "ok" and h["imu"]["state"] == "ok"
    c = f.counters()["wheels"]
    assert c["stale_events"] == 1 and c["recoveries"] == 1
    _assert_sane(f)


def test_differential_pose_becomes_twist_and_reseeds_after_gap():
    f = PlanarUkf()
    outs = []
    for k in range(10):  # VO at 5 Hz, robot driving straight at 1 m/s along yaw 0.3
        t = k * 200 * MS
        outs.append(f.update_pose("vo", t, [0.2 * k * math.cos(0.3), 0.2 * k * math.sin(0.3), 0.3]))
    assert outs[0].status == "seeded"
    assert outs[1].status == "initialised" and all(o.status == "fused" for o in outs[2:])
    assert f.x[3] == pytest.approx(1.0, abs=0.05) and abs(f.x[4]) < 0.05
    gap = f.update_pose("vo", 10 * S, [9.0, 9.0, 0.3])  # after a dropout > timeout: re-seed
    assert gap.status == "seeded"


def test_relative_heading_is_aligned_to_the_filter():
    sensors = dict(UkfConfig().sensors)
    sensors["imu"] = sensors["imu"].model_copy(
        update={"fuse": fuse_vector("yaw", "vyaw"), "relative": True}
    )
    f = PlanarUkf(UkfConfig(sensors=sensors))
    f.update_pose("icp", 0, [0.0, 0.0, 1.0], [1e-4, 1e-4, 1e-4])
    first = f.update_imu("imu", MS, yaw=-2.0, yaw_var=1e-4)
    assert first.status == "seeded"  # yaw already known: the anchor adds no information
    yaw_before = f.x[2]
    f.update_imu("imu", 2 * MS, yaw=-1.8, yaw_var=1e-6)  # turned by +0.2 rad
    assert f.x[2] == pytest.approx(1.2, abs=0.02) and yaw_before == pytest.approx(1.0, abs=1e-3)


def test_peek_does_not_mutate_and_matches_predict_to():
    f = _ready_filter()
    x0, P0, t0, c0 = f.x, f.P, f.time_ns, f.counters()
    e = f.peek(260 * MS)
    assert np.array_equal(f.x, x0) and np.array_equal(f.P, P0) and f.time_ns == t0
    assert f.counters() == c0
    e2 = f.predict_to(260 * MS)
    assert e.stamp_ns == e2.stamp_ns == 260 * MS
    np.testing.assert_allclose(e.mean, e2.mean, atol=1e-12)
    np.testing.assert_allclose(e.cov, e2.cov, atol=1e-12)
    back = f.predict_to(100 * MS)  # the filter does not go back in time
    assert back.stamp_ns == 260 * MS


def test_inertial_output_rotates_body_velocity():
    f = PlanarUkf()
    f.set_state([0, 0, math.pi / 2, 2.0, 0.0, 0.0, 0, 0], np.eye(8) * 1e-6, t_ns=0)
    e = f.estimate()
    assert e.mean.shape == (6,) and e.cov.shape == (6, 6)
    # E[u sin θ] = u sin θ̄ (1 − σ_θ²/2) to the UT's second order
    np.testing.assert_allclose(e.mean, [0, 0, math.pi / 2, 0.0, 2.0 - 1e-6, 0.0], atol=1e-11)
    # var(ẋ) = u² var(θ) + var(v) ≈ 4e-6 + 1e-6; var(ẏ) ≈ var(u)
    assert e.cov[3, 3] == pytest.approx(5e-6, rel=1e-3)
    assert e.cov[4, 4] == pytest.approx(1e-6, rel=1e-3)


# ----------------------------------------------------------------------------- engine hygiene


def test_ensure_pd_repairs_or_raises():
    P = np.array([[1.0, 2.0], [2.0, 1.0]])
    Q, repaired = ensure_pd(P)
    assert repaired and np.all(np.linalg.eigvalsh(Q) > 0)
    with pytest.raises(CovarianceError):
        ensure_pd(P, policy="raise")
    with pytest.raises(CovarianceError):
        ensure_pd(np.array([[np.nan]]))


def test_engine_never_keeps_nan():
    ukf = UnscentedKalmanFilter(2, lambda x, dt: x * np.nan)
    ukf.x, ukf.P = np.array([1.0, 2.0]), np.eye(2)
    with pytest.raises(CovarianceError):
        ukf.predict(0.1)
    assert np.all(np.isfinite(ukf.x)) and np.all(np.isfinite(ukf.P))
    for policy in ("repair", "raise"):
        ukf2 = UnscentedKalmanFilter(2, lambda x, dt: x, alpha=1.0, kappa=1.0, pd_policy=policy)
        ukf2.x = np.zeros(2)
        ukf2.P = np.array([[1.0, 0.0], [0.0, -1e-3]])  # broken from outside
        if policy == "raise":
            with pytest.raises(CovarianceError):
                ukf2.predict(0.1)
        else:
            ukf2.predict(0.1)
            assert ukf2.pd_repairs == 1 and np.all(np.linalg.eigvalsh(ukf2.P) > 0)


def test_config_validation():
    with pytest.raises(ValidationError):
        SensorFusionConfig(fuse=(True,) * 14)
    with pytest.raises(ValidationError):
        SensorFusionConfig(fuse=fuse_vector("x"), noise=1.0)  # extra="forbid"
    with pytest.raises(ValidationError):
        SensorFusionConfig(fuse=(False,) * 15)
    z = SensorFusionConfig(fuse=fuse_vector("x", "z"))
    UkfConfig(sensors={"gps": z})  # two_d_mode: z ignored
    with pytest.raises(ValidationError):
        UkfConfig(two_d_mode=False, sensors={"gps": z})
    with pytest.raises(ValidationError):
        UkfConfig(
            sensors={"vo": SensorFusionConfig(fuse=fuse_vector("x", "vx"), differential=True)}
        )
    named = SensorFusionConfig(fuse=["x", "yaw"], noise_std={"x": 0.1})
    assert named.fuse == fuse_vector("x", "yaw") and named.noise_std[0] == 0.1
    with pytest.raises(ValidationError):
        SensorFusionConfig(fuse=["x", "heading"])
    cfg = UkfConfig()
    with pytest.raises(ValidationError):
        cfg.alpha = 0.5  # frozen
    assert set(REJECT_REASONS) == set(PlanarUkf(cfg).counters()["icp"]["rejected"])
