"""Planar states out as ``nav_msgs/Odometry`` CDR: the estimate (calibrated covariance, the HF
odometry's drift on the pose) and the ground-truth UKF's fused states, through one mapping
(:func:`state_to_cdr`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mfrpinp.core.geometry import wrap_angle
from mfrpinp.ros.cdr.base import (
    ODOMETRY,
    UNKNOWN_VARIANCE,
    check_finite,
    embed_cov,
    odometry_msg,
    serialize,
)
from mfrpinp.schemas import Estimate, FusedState


def state_covariances(
    mean: Sequence[float],
    cov6: np.ndarray,
    unknown_variance: float = UNKNOWN_VARIANCE,
    pose_add_var: Sequence[float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Flat (36,) ROS pose and twist covariances of a planar state ``mean = [x, y, θ, ẋ, ẏ,
    θ̇]`` with the (6, 6) covariance ``cov6``: the full (x, y, θ) block in the pose slots, the
    inertial velocity block rotated into the body frame, ``R(θ)ᵀ C_vv R(θ)``, and ``θ̇``'s
    variance in the twist slots; z, roll, pitch (and their rates) at ``unknown_variance``.
    ``pose_add_var``: (3,) variances added to the pose diagonal. Raises :class:`CdrError`
    (``non_finite``) when a covariance is not finite (e.g. overflows on the way)."""
    C = np.asarray(cov6, dtype=float)
    theta = float(mean[2])
    c, sn = math.cos(theta), math.sin(theta)
    R = np.array([[c, -sn], [sn, c]])  # body -> inertial
    pose3 = C[:3, :3].copy()
    if pose_add_var is not None:
        pose3 = pose3 + np.diag(np.asarray(pose_add_var, dtype=float))
    twist3 = np.zeros((3, 3))
    with np.errstate(over="ignore", invalid="ignore"):
        twist3[:2, :2] = R.T @ C[3:5, 3:5] @ R
    twist3[2, 2] = C[5, 5]
    check_finite("state covariance", pose3, twist3)
    return embed_cov(pose3, unknown_variance), embed_cov(twist3, unknown_variance)


def state_body_twist(mean: Sequence[float]) -> tuple[float, float, float]:
    """``(u, v, θ̇)``: a state's inertial velocity ``(ẋ, ẏ)`` rotated into the body frame."""
    x_dot, y_dot, theta, r = float(mean[3]), float(mean[4]), float(mean[2]), float(mean[5])
    c, s = math.cos(theta), math.sin(theta)
    return (c * x_dot + s * y_dot, -s * x_dot + c * y_dot, r)


def state_to_cdr(
    stamp_ns: int,
    mean: Sequence[float],
    cov6: np.ndarray,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    unknown_variance: float = UNKNOWN_VARIANCE,
    pose_add_var: Sequence[float] | None = None,
) -> bytes:
    """A planar state ``[x, y, θ, ẋ, ẏ, θ̇]`` with its (6, 6) covariance as ``nav_msgs/Odometry``
    CDR: the pose ``[x, y, θ]`` (θ wrapped to (−π, π] and written as a z-axis quaternion, so
    ``w >= 0``), the body twist (:func:`state_body_twist`) in ``child_frame_id``, the
    covariances of :func:`state_covariances`. The one mapping of the estimate and of fused
    states."""
    check_finite("state mean", mean)
    pose_cov, twist_cov = state_covariances(mean, cov6, unknown_variance, pose_add_var)
    pose = (float(mean[0]), float(mean[1]), float(wrap_angle(float(mean[2]))))
    msg = odometry_msg(
        stamp_ns,
        pose,
        pose_cov,
        state_body_twist(mean),
        twist_cov,
        frame_id,
        child_frame_id,
    )
    return serialize(msg, ODOMETRY)


def _estimate_state_cov(e: Estimate) -> np.ndarray:
    """The estimate's calibrated (6, 6) covariance: ``cov_raw · q̂²`` (the estimator's
    propagated covariance), or ``diag(std²)`` from older producers without it."""
    if e.cov_raw is not None:
        with np.errstate(over="ignore", invalid="ignore"):
            return np.asarray(e.cov_raw, dtype=float) * np.square(np.float64(e.q_hat))
    return np.diag(np.asarray(e.std, dtype=float) ** 2)


def _drift_var(e: Estimate) -> np.ndarray | None:
    return None if e.drift_std is None else np.asarray(e.drift_std, dtype=float) ** 2


def estimate_covariances(
    e: Estimate, unknown_variance: float = UNKNOWN_VARIANCE
) -> tuple[np.ndarray, np.ndarray]:
    """Flat (36,) pose and twist covariances of an estimate (calibrated, body-frame twist).

    With the estimator's propagated covariance (``cov_raw``) the full (x, y, θ) pose block and
    the velocity block are used, scaled by ``q_hat²``; without it, the per-state σ. The HF
    odometry's drift (``drift_std``) is added to the pose diagonal: the pose is in the frame
    that odometry started in, and its drift is an error against it. (:func:`state_covariances`
    of the estimate's covariance.)"""
    return state_covariances(e.mean, _estimate_state_cov(e), unknown_variance, _drift_var(e))


def estimate_body_twist(e: Estimate) -> tuple[float, float, float]:
    """``(u, v, θ̇)``: the estimate's inertial velocity rotated into the body frame."""
    return state_body_twist(e.mean)


def estimate_to_cdr(
    e: Estimate,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    unknown_variance: float = UNKNOWN_VARIANCE,
) -> bytes:
    """The estimate as ``nav_msgs/Odometry`` CDR, stamped ``target_stamp_ns`` (see module doc)."""
    return state_to_cdr(
        e.target_stamp_ns,
        e.mean,
        _estimate_state_cov(e),
        frame_id,
        child_frame_id,
        unknown_variance,
        _drift_var(e),
    )


def fused_state_to_cdr(
    f: FusedState,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    unknown_variance: float = UNKNOWN_VARIANCE,
) -> bytes:
    """A fused (ground-truth UKF) state as ``nav_msgs/Odometry`` CDR, stamped ``stamp_ns``:
    the estimate's mapping (:func:`state_to_cdr`) of ``mean`` with its covariance ``cov``."""
    return state_to_cdr(f.stamp_ns, f.mean, f.cov, frame_id, child_frame_id, unknown_variance)
