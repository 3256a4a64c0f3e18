"""Yaw <-> quaternion (mfrpinp.core.geometry): norm-invariant, vectorised, wrapped to (−π, π]."""

from __future__ import annotations

import math

import numpy as np

from mfrpinp.core.geometry import quaternion_to_yaw, yaw_to_quaternion
from mfrpinp.core.imu_mount import matrix_yaw, quat_matrix


def test_quaternion_to_yaw_ignores_the_norm_and_takes_scalars_and_arrays():
    rng = np.random.default_rng(0)
    n = 500
    # Any 3-D rotations, of norms 0.3 to 3 (ROS publishers and CSV logs rarely normalise): the
    # unit-only form 1 − 2(qy² + qz²) is off by up to ~1 rad at these norms. The reference is
    # the heading of the rotation matrix of the normalised quaternion.
    q = rng.normal(size=(n, 4))
    q *= (rng.uniform(0.3, 3.0, n) / np.linalg.norm(q, axis=1))[:, None]
    yaw = np.array([matrix_yaw(quat_matrix(v)) for v in q])
    got = quaternion_to_yaw(*q.T)
    assert isinstance(got, np.ndarray) and got.shape == (n,)
    np.testing.assert_allclose(np.angle(np.exp(1j * (got - yaw))), 0.0, atol=1e-10)
    one = quaternion_to_yaw(*(float(v) for v in q[7]))
    assert type(one) is float and one == got[7]
    # A half turn comes out as +π, never −π: atan2 rounds a hair below −π (qw = −1e-20) to −π.
    assert quaternion_to_yaw(0.0, 0.0, 1.0, 0.0) == math.pi
    assert quaternion_to_yaw(0.0, 0.0, 2.0, -1e-20) == math.pi
    assert np.all(quaternion_to_yaw(0.0, 0.0, np.array([1.0, 2.0]), -1e-20) == math.pi)


def test_yaw_to_quaternion_round_trips_any_shape():
    theta = np.linspace(-math.pi, math.pi, 12).reshape(3, 4)[..., None] + np.zeros(2)
    q = yaw_to_quaternion(theta)
    assert q.shape == (3, 4, 2, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, rtol=1e-15)
    back = quaternion_to_yaw(*np.moveaxis(q, -1, 0))
    np.testing.assert_allclose(np.angle(np.exp(1j * (back - theta))), 0.0, atol=1e-15)
    assert yaw_to_quaternion(0.25).shape == (4,)
    np.testing.assert_array_equal(yaw_to_quaternion(0.25), [0, 0, math.sin(0.125), math.cos(0.125)])
