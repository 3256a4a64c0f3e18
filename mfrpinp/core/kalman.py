"""Kalman-filter algebra for the online estimator (pure numpy, no torch, no I/O).

States are the planar ``[x, y, θ, ẋ, ẏ, θ̇]`` (inertial; m, m, rad, m/s, m/s, rad/s), optionally
followed by extra filter states (the gyro bias). θ differences are always wrapped.

* :func:`numeric_jacobian` — ``∂f/∂x`` of a vectorised step function by central differences
  (one batched call; the robot side has no autograd).
* :func:`increment_covariance` — a diagonal Gaussian over a body-frame increment (the model's
  output space, :func:`mfrpinp.core.increments.to_increment`) mapped to the inertial state: the
  rotation by the anchor heading makes the (x, y) and (ẋ, ẏ) blocks full.
* :func:`kalman_update` — the Joseph-form update ``P ← (I−KH) P (I−KH)ᵀ + K R Kᵀ`` with the
  innovation covariance ``S = H P Hᵀ + R`` (robot_localization's issue #711 drops R: not here),
  returning the Mahalanobis distance² for gating.
* :func:`sanitize` — symmetric, finite, eigenvalues clipped to ``[floor, ceil]``: P stays PSD.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from mfrpinp.core.geometry import wrap_angle

THETA = 2  # index of the heading in the planar state


def numeric_jacobian(
    f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, eps: np.ndarray | float = 1e-5
) -> np.ndarray:
    """Jacobian ``[n_out, n]`` of ``f`` at ``x`` ``[n]`` by central differences.

    ``f`` maps a batch ``[B, n]`` to ``[B, n_out]`` (vectorised, e.g. g2 with its input and step
    fixed); it is called once on ``2n`` perturbed points. Output column ``THETA`` differences are
    wrapped, so a heading near ±π does not produce a 2π/ε entry.
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    h = np.broadcast_to(np.asarray(eps, dtype=np.float64), (n,))
    pts = np.concatenate([x + np.diag(h), x - np.diag(h)])
    y = np.asarray(f(pts), dtype=np.float64)
    d = y[:n] - y[n:]
    if d.shape[1] > THETA:
        d[:, THETA] = wrap_angle(d[:, THETA])
    return (d / (2 * h)[:, None]).T


def rotation_blocks(theta: float) -> np.ndarray:
    """``[6, 6]`` map from a body-frame increment (anchor heading ``theta``) to the inertial
    state deviation: ``R(θ)`` on (x, y) and on (ẋ, ẏ), identity on θ and θ̇."""
    c, s = np.cos(theta), np.sin(theta)
    J = np.eye(6)
    J[0:2, 0:2] = J[3:5, 3:5] = [[c, -s], [s, c]]
    return J


def increment_covariance(std_inc: np.ndarray, anchor_theta: float) -> np.ndarray:
    """Inertial covariance ``[6, 6]`` of a diagonal Gaussian with std ``std_inc`` ``[6]`` over a
    body-frame increment from an anchor with heading ``anchor_theta`` [rad]."""
    J = rotation_blocks(anchor_theta)
    return (J * np.asarray(std_inc, dtype=np.float64) ** 2) @ J.T


def velocity_floor(P6: np.ndarray, R_vel: np.ndarray) -> np.ndarray:
    """``P6`` ``[6, 6]`` with its velocity block (rows/columns 3, 4: ẋ, ẏ) raised to at least
    ``R_vel`` ``[2, 2]`` [m²/s²] in the PSD order: the positive part of ``R_vel − P6_vv`` is
    added to that block, so the result stays symmetric PSD, equals ``P6`` where its velocity
    block already covers ``R_vel``, and otherwise has ``P_vv ⪰ R_vel``."""
    D = R_vel - P6[3:5, 3:5]
    w, V = np.linalg.eigh(0.5 * (D + D.T))
    if w[-1] <= 0.0:
        return P6
    out = P6.copy()
    out[3:5, 3:5] += (V * np.maximum(w, 0.0)) @ V.T
    return out


def kalman_update(
    x: np.ndarray,
    P: np.ndarray,
    z: np.ndarray,
    H: np.ndarray,
    R: np.ndarray,
    angle_rows: tuple[int, ...] = (),
    frozen: tuple[int, ...] = (),
) -> tuple[np.ndarray, np.ndarray, float]:
    """One linear(ised) Kalman update of ``x`` ``[n]``, ``P`` ``[n, n]`` with measurement ``z``
    ``[m]`` = ``H x`` + noise of covariance ``R`` ``[m, m]``.

    ``angle_rows``: rows of ``z`` that are angles (their innovation is wrapped). ``frozen``:
    state indices this measurement must not change (their gain rows are zero, a "consider"
    update: the Joseph form keeps P exact for that gain, their variance is unchanged). Returns
    ``(x⁺, P⁺, d²)`` with ``d²`` the innovation's squared Mahalanobis distance (for gating).
    The updated heading (state index ``THETA``) is wrapped.
    """
    y = np.asarray(z, dtype=np.float64) - H @ x
    for r in angle_rows:
        y[r] = wrap_angle(y[r])
    S = H @ P @ H.T + R
    S = 0.5 * (S + S.T)
    PHt = P @ H.T
    K = np.linalg.solve(S, PHt.T).T
    if frozen:
        K[list(frozen)] = 0.0
    d2 = float(y @ np.linalg.solve(S, y))
    x_new = x + K @ y
    if x_new.shape[0] > THETA:
        x_new[THETA] = wrap_angle(x_new[THETA])
    IKH = np.eye(P.shape[0]) - K @ H
    P_new = IKH @ P @ IKH.T + K @ R @ K.T
    return x_new, 0.5 * (P_new + P_new.T), d2


def kalman_update_scalar(
    x: np.ndarray, P: np.ndarray, z: float, h: np.ndarray, r: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`kalman_update` for one scalar measurement ``z = h·x`` + noise of variance ``r``
    (``h`` ``[n]``): the same Joseph-form update with the innovation variance a float, so no
    linear solves (the estimator fuses the gyro's yaw rate every step; two ``solve`` calls on
    1x1 matrices cost more than the rest of the update). Returns ``(x⁺, P⁺, d²)``; where the
    innovation variance is not positive (or not finite) nothing is learned: ``(x, P, inf)``,
    which every caller's gate refuses."""
    y = float(z) - float(h @ x)
    PHt = P @ h
    S = float((h @ P) @ h) + float(r)  # as H P Hᵀ associates (same rounding)
    if not S > 0.0:  # a zero-noise measurement of an unobserved direction, or non-finite
        return x.copy(), P.copy(), math.inf
    inv = 1.0 / S  # as LAPACK's solve computes it (reciprocal of the pivot, then products)
    K = PHt * inv
    x_new = x + K * y
    if x_new.shape[0] > THETA:
        x_new[THETA] = wrap_angle(float(x_new[THETA]))
    IKH = np.eye(P.shape[0]) - np.outer(K, h)
    P_new = IKH @ P @ IKH.T + float(r) * np.outer(K, K)
    return x_new, 0.5 * (P_new + P_new.T), y * (y * inv)


def sanitize(P: np.ndarray, floor: float = 1e-12, ceil: float = 1e8) -> np.ndarray:
    """``P`` made symmetric with eigenvalues in ``[floor, ceil]`` (PSD and bounded).

    Raises:
        ValueError: ``P`` has a non-finite entry (the caller keeps its last good covariance).
    """
    if not np.isfinite(P).all():
        raise ValueError("non-finite covariance")
    S = 0.5 * (P + P.T)
    # The common case, cheaply: S − floor·I has a Cholesky factor (every eigenvalue above
    # floor) and the trace bounds the largest eigenvalue. Else the eigenvalues decide.
    if np.trace(S) <= ceil:
        try:
            np.linalg.cholesky(S - floor * np.eye(S.shape[0]))
        except np.linalg.LinAlgError:
            pass
        else:
            return S
    w, V = np.linalg.eigh(S)
    if w.min() >= floor and w.max() <= ceil:
        return S
    w = np.clip(w, floor, ceil)
    return (V * w) @ V.T
