"""The planar UKF's state and process model (pure numpy).

Internal state ``s = [x, y, θ, u, v, r, a_x, a_y]`` (8): inertial position [m], yaw θ [rad]
wrapped to (−π, π], body-frame velocity ``u`` forward / ``v`` left [m/s], yaw rate ``r``
[rad/s], and the robot's *inertial* acceleration expressed in body axes ``a_x, a_y`` [m/s²] —
what a level accelerometer at the reference point reads once gravity (on z) is removed.

Motion model (integrated with RK4 sub-steps of at most ``max_substep_s``)::

    ẋ = u cosθ − v sinθ      u̇ = a_x + v r        ȧ_x = −a_x / τ
    ẏ = u sinθ + v cosθ      v̇ = a_y − u r        ȧ_y = −a_y / τ
    θ̇ = r                    ṙ = 0

The ``± v r, ∓ u r`` transport terms are what robot_localization leaves out (it integrates body
accelerations as if the body frame did not rotate): with them a robot on a circle, whose
accelerometer reads the centripetal ``a_y = u r``, keeps ``v = 0`` instead of skidding outward.
``τ = accel_time_constant_s`` makes unobserved accelerations a bounded Gauss–Markov process
(``None``: constant acceleration). Process noise ``Q = diag(process_noise) · dt`` (applied by
:class:`~mfrpinp.core.ukf.planar.PlanarUkf`).

The published output is the paper's inertial 6-state ``[x, y, θ, ẋ, ẏ, θ̇]``: each sigma point
through ``[x, y, θ, u cosθ − v sinθ, u sinθ + v cosθ, r]`` (:func:`to_inertial`).
"""

from __future__ import annotations

import math

import numpy as np

from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.ukf.settings import PLANAR_COMPONENTS

#: Internal state component names, in order (velocities and accelerations in the body frame).
STATE_NAMES: tuple[str, ...] = PLANAR_COMPONENTS  # ("x","y","yaw","vx","vy","vyaw","ax","ay")
STATE_INDEX: dict[str, int] = {c: i for i, c in enumerate(STATE_NAMES)}
YAW = STATE_INDEX["yaw"]
#: Names of the published inertial 6-state.
OUTPUT_NAMES: tuple[str, ...] = ("x", "y", "yaw", "xdot", "ydot", "yawdot")
MAX_SUBSTEPS = 1000


def derivative(s: np.ndarray, tau: float | None) -> np.ndarray:
    """Time derivative ``[N, 8]`` of states ``s`` ``[N, 8]`` (the motion model above)."""
    th, u, v, r, ax, ay = s[:, 2], s[:, 3], s[:, 4], s[:, 5], s[:, 6], s[:, 7]
    c, sn = np.cos(th), np.sin(th)
    d = np.empty_like(s)
    d[:, 0] = u * c - v * sn
    d[:, 1] = u * sn + v * c
    d[:, 2] = r
    d[:, 3] = ax + v * r
    d[:, 4] = ay - u * r
    d[:, 5] = 0.0
    if tau is None:
        d[:, 6:8] = 0.0
    else:
        d[:, 6] = -ax / tau
        d[:, 7] = -ay / tau
    return d


def propagate(sigmas: np.ndarray, dt: float, tau: float | None, max_substep_s: float) -> np.ndarray:
    """Motion model on sigma points ``[N, 8]`` over ``dt`` seconds (RK4, yaw wrapped)."""
    s = np.array(sigmas, dtype=float)
    if dt <= 0:
        return s
    m = min(MAX_SUBSTEPS, max(1, math.ceil(dt / max_substep_s - 1e-9)))
    h = dt / m
    for _ in range(m):
        k1 = derivative(s, tau)
        k2 = derivative(s + 0.5 * h * k1, tau)
        k3 = derivative(s + 0.5 * h * k2, tau)
        k4 = derivative(s + h * k3, tau)
        s = s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    s[:, YAW] = wrap_angle(s[:, YAW])
    return s


def to_inertial(sig: np.ndarray) -> np.ndarray:
    """Internal states ``[N, 8]`` → inertial ``[x, y, θ, ẋ, ẏ, θ̇]`` ``[N, 6]``."""
    th, u, v = sig[:, 2], sig[:, 3], sig[:, 4]
    c, s = np.cos(th), np.sin(th)
    return np.stack([sig[:, 0], sig[:, 1], th, u * c - v * s, u * s + v * c, sig[:, 5]], 1)
