"""g1/g2 analytic cases and numpy/torch agreement."""

import math

import numpy as np
import pytest
import torch

from mfrpinp.config import RobotParams
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.physics import body_velocity, g1, g2, g2_forces

P = RobotParams()


def test_g1_straight_line_moves_along_heading():
    th = 0.7
    x = np.array([1.0, 2.0, th, 0, 0, 0])
    out = g1(x, np.array([10.0, 10.0]), 0.5, P)
    v = P.r_w * 10.0
    np.testing.assert_allclose(
        out[:2], [1.0 + v * 0.5 * math.cos(th), 2.0 + v * 0.5 * math.sin(th)]
    )
    np.testing.assert_allclose(out[2], th)
    np.testing.assert_allclose(out[3:], [v * math.cos(th), v * math.sin(th), 0.0], atol=1e-12)


def test_g1_turn_in_place_right_wheel_faster_is_positive_yaw():
    out = g1(np.zeros(6), np.array([-5.0, 5.0]), 0.1, P)
    assert out[5] == pytest.approx(P.r_w * 10.0 / P.L)
    assert out[5] > 0 and out[2] > 0
    np.testing.assert_allclose(out[:2], 0.0, atol=1e-15)
    # and the mirror image turns clockwise
    assert g1(np.zeros(6), np.array([5.0, -5.0]), 0.1, P)[5] < 0


def test_g1_wraps_heading():
    x = np.array([0, 0, math.pi - 0.01, 0, 0, 0.0])
    out = g1(x, np.array([-10.0, 10.0]), 0.1, P)
    assert -math.pi < out[2] <= math.pi
    assert out[2] < 0  # crossed +pi into the negative half


def test_g2_settles_to_wheel_speed_at_constant_input():
    x = np.zeros(6)
    for _ in range(1000):  # 20 s, time constant m/C_t ≈ 0.7 s
        x = g2(x, np.array([10.0, 10.0]), 0.02, P)
    u, v = body_velocity(x)
    assert u == pytest.approx(P.r_w * 10.0, rel=1e-6)
    assert abs(v) < 1e-9 and abs(x[5]) < 1e-9


def test_g2_settles_to_kinematic_yaw_rate():
    # The paper's I_z makes the yaw time constant I_z / (C_t L^2 / 4) ≈ 14 s: run 300 s.
    x = np.zeros(6)
    w = np.array([2.0, 6.0])
    for _ in range(3000):
        x = g2(x, w, 0.1, P)
    assert x[5] == pytest.approx(P.r_w * (6.0 - 2.0) / P.L, rel=1e-4)


def test_g2_force_terms():
    # Robot at rest, wheels spinning: all traction goes into F_x / M_z; F_y is lateral damping.
    f = g2_forces(np.zeros(6), np.array([3.0, 5.0]), P)
    assert f[0] == pytest.approx(P.C_t * P.r_w * 4.0)
    assert f[1] == 0.0
    assert f[2] == pytest.approx(P.C_t * P.L / 4 * P.r_w * 2.0)
    # Sliding sideways at 0.2 m/s with heading 0: lateral force opposes it.
    f = g2_forces(np.array([0, 0, 0, 0, 0.2, 0]), np.zeros(2), P)
    assert f[1] == pytest.approx(-P.C_alpha * 0.2)
    # Spinning with wheels stopped: the moment damps the yaw rate.
    f = g2_forces(np.array([0, 0, 0, 0, 0, 1.0]), np.zeros(2), P)
    assert f[2] == pytest.approx(-P.C_t * P.L**2 / 4)
    # Forces are body-frame: the same motion seen at another heading gives the same forces.
    a = g2_forces(np.array([0, 0, 0.0, 0.3, 0.1, 0.2]), np.array([4.0, 6.0]), P)
    c, s = math.cos(1.0), math.sin(1.0)
    b = g2_forces(
        np.array([5, 5, 1.0, c * 0.3 - s * 0.1, s * 0.3 + c * 0.1, 0.2]), np.array([4.0, 6.0]), P
    )
    np.testing.assert_allclose(a, b, atol=1e-12)


@pytest.mark.parametrize("fn", [g1, g2])
def test_numpy_and_torch_agree_batched(fn):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(64, 6))
    x[:, 2] = rng.uniform(-math.pi, math.pi, 64)
    u = rng.normal(scale=8.0, size=(64, 2))
    dt = rng.uniform(0.005, 0.05, 64)
    a = fn(x, u, dt, P)
    b = fn(torch.tensor(x), torch.tensor(u), torch.tensor(dt), P)
    assert isinstance(b, torch.Tensor) and b.shape == (64, 6)
    np.testing.assert_allclose(a, b.numpy(), rtol=1e-10, atol=1e-12)


def test_torch_path_is_differentiable():
    x = torch.zeros(3, 6, dtype=torch.float64, requires_grad=True)
    u = torch.tensor([[1.0, 2.0]] * 3, dtype=torch.float64, requires_grad=True)
    g2(x, u, 0.02, P).sum().backward()
    assert u.grad is not None and torch.all(torch.isfinite(u.grad))


def test_wrap_angle_interval():
    a = np.array([-math.pi, math.pi, 3 * math.pi, -3 * math.pi + 1e-9, 0.1])
    w = wrap_angle(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    assert w[0] == pytest.approx(math.pi) and w[4] == pytest.approx(0.1)


# -- one state at a time: the estimator's path ---------------------------------------------


@pytest.fixture(scope="module")
def sim_states():
    """States and inputs from a simulated drive, plus headings at the ±π seam."""
    from mfrpinp.config import Config
    from mfrpinp.core.sim import simulate

    log = simulate(Config(), 10.0, seed=3)
    x, u = log.truth.state[::5].copy(), log.wheels.omega[::5].copy()
    x[:20, 2] = np.linspace(math.pi - 1e-3, math.pi, 20)
    x[20:40, 2] = np.linspace(-math.pi, -math.pi + 1e-3, 20)
    dt = np.random.default_rng(0).uniform(0.005, 0.5, len(x))
    dt[40:60] = 0.02
    return x, u, dt


def test_one_state_functions_are_bit_for_bit_the_batch_ones(sim_states):
    from mfrpinp.core.physics import g1_one, g2_forces_one, g2_jacobian, g2_one

    x, u, dt = sim_states
    b1, b2, bf = g1(x, u, dt, P), g2(x, u, dt, P), g2_forces(x, u, P)
    for i in range(len(x)):
        np.testing.assert_array_equal(g1_one(x[i], u[i], dt[i], P), b1[i])
        np.testing.assert_array_equal(g2_one(x[i], u[i], dt[i], P), b2[i])
        np.testing.assert_array_equal(g2_jacobian(x[i], u[i], dt[i], P)[0], b2[i])
        np.testing.assert_array_equal(g2_forces_one(x[i], u[i], P), bf[i])
    assert wrap_angle(-math.pi) == math.pi and type(wrap_angle(0.5)) is float


def test_g2_analytic_jacobian_matches_central_differences(sim_states):
    """The covariance predict's F (analytic, through the sub-steps) against central differences
    of the batch g2 (what the estimator used before; ``inference.jacobian: central``)."""
    from mfrpinp.core.kalman import numeric_jacobian
    from mfrpinp.core.physics import g2_jacobian

    x, u, dt = sim_states
    eps = np.array([1e-5, 1e-5, 1e-6, 1e-5, 1e-5, 1e-6])
    worst = 0.0
    for i in range(len(x)):
        J = g2_jacobian(x[i], u[i], dt[i], P)[1]
        Jn = numeric_jacobian(lambda X, i=i: g2(X, u[i], dt[i], P), x[i], eps)
        worst = max(worst, float(np.abs(J - Jn).max() / np.abs(J).max()))
        np.testing.assert_array_equal(J[:, :2], np.eye(6)[:, :2])  # translation invariance
    assert worst < 1e-8, worst
    # ... and it is not trivially the identity: the heading moves position and velocity.
    J = g2_jacobian(x[50], u[50], 0.5, P)[1]
    assert abs(J[0, 2]) + abs(J[1, 2]) > 1e-3 and abs(J[3, 2]) + abs(J[4, 2]) > 1e-3
