"""An IMU's samples moved to the robot's base frame: mounting rotation, lever arm, gravity.

Pure (numpy only). The filters and the model assume a level IMU at the base origin, its x axis
forward (``base_link``): gyro in rad/s, accelerometer as specific force with z ≈ +g at rest.
A real IMU is mounted somewhere else and often rotated; robot_localization takes that from tf
(``base_link <- imu_link``). :class:`ImuToBase` applies it, sample by sample (the same code
serves a bag and a live topic):

* rotation ``R_bi`` (IMU axes -> base axes): ``ω_b = R_bi ω_i``, ``f_p = R_bi f_i``;
* lever arm ``r`` (the IMU's origin in the base frame [m]): the accelerometer at ``r`` also
  reads ``α × r + ω × (ω × r)``, removed; ``α`` is the backward difference of ``ω_b`` over at
  least ``alpha_window_s`` (a single 100 Hz difference would multiply gyro noise by ~140);
* optional gravity removal (robot_localization's ``remove_gravitational_acceleration``): with
  the IMU's orientation ``R_wi``, the gravity component on the tilted base axes
  ``R_wbᵀ [0, 0, g]`` is removed and ``+g`` put back on z, so a robot on a slope reads its own
  planar acceleration, not ``g sin(pitch)``;
* the IMU's orientation as the base's yaw: ``R_wb = R_wi R_biᵀ``, ``yaw = atan2(R_wb[1,0],
  R_wb[0,0])``.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from mfrpinp.core.units import NS

if TYPE_CHECKING:
    from mfrpinp.config import ImuMountConfig


def quat_matrix(q: Sequence[float]) -> np.ndarray:
    """``[3, 3]`` rotation of a quaternion ``(x, y, z, w)`` (normalised here; zero refused)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 1e-9:
        raise ValueError("quaternion has zero norm")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` [3, 3], the convention of tf2 and
    ``static_transform_publisher`` (fixed axes x, then y, then z) [rad]."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw),
        math.sin(yaw),
    )  # fmt: skip
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_yaw(R: np.ndarray) -> float:
    """Heading [rad] of a rotation: the direction of its x axis projected on the ground."""
    return math.atan2(float(R[1, 0]), float(R[0, 0]))


class ImuToBase:
    """Turns IMU-frame samples into base-frame ones (see the module docstring).

    Args:
        R_bi: ``[3, 3]`` rotation base <- IMU.
        lever_arm_m: ``[3]`` the IMU's origin in the base frame [m].
        remove_gravity: remove gravity's tilt components using the IMU's orientation.
        gravity_m_s2: g [m/s²].
        alpha_window_s: shortest interval of the angular acceleration's difference [s].
    """

    def __init__(
        self,
        R_bi: np.ndarray,
        lever_arm_m: Sequence[float] = (0.0, 0.0, 0.0),
        remove_gravity: bool = False,
        gravity_m_s2: float = 9.80665,
        alpha_window_s: float = 0.05,
    ) -> None:
        self.R_bi = np.asarray(R_bi, dtype=float).reshape(3, 3)
        if not np.allclose(self.R_bi @ self.R_bi.T, np.eye(3), atol=1e-6):
            raise ValueError("R_bi is not a rotation matrix")
        self.r = np.asarray(lever_arm_m, dtype=float).reshape(3)
        self.remove_gravity = remove_gravity
        self.g = float(gravity_m_s2)
        self._window_ns = int(alpha_window_s * NS)
        self._history: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self.no_orientation = 0  # samples where gravity removal had no orientation to use

    @property
    def identity(self) -> bool:
        """Nothing to do: a level IMU at the base origin without gravity removal."""
        return (
            np.allclose(self.R_bi, np.eye(3)) and not np.any(self.r) and not self.remove_gravity
        )

    def _alpha(self, t_ns: int, w: np.ndarray) -> np.ndarray:
        h = self._history
        while h and h[0][0] >= t_ns:  # a clock that went back: start over
            h.clear()
        h.append((t_ns, w))
        # Keep the newest sample at least one window old as the reference.
        while len(h) > 2 and t_ns - h[1][0] >= self._window_ns:
            h.popleft()
        t0, w0 = h[0]
        if t0 == t_ns or t_ns - t0 > 10 * max(self._window_ns, 1):
            return np.zeros(3)  # first sample, or a gap: no usable difference
        return (w - w0) / ((t_ns - t0) / NS)

    def apply(
        self,
        t_ns: int,
        gyro: Sequence[float],
        accel: Sequence[float],
        orientation: Sequence[float] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float | None]:
        """One sample: ``gyro`` [3] rad/s and ``accel`` [3] m/s² in the IMU frame, optional
        ``orientation`` quaternion ``(x, y, z, w)`` world <- IMU. Returns base-frame gyro [3],
        specific force [3] (z ≈ +g when level) and the base's yaw [rad] (None without an
        orientation). Call in stamp order."""
        w = self.R_bi @ np.asarray(gyro, dtype=float)
        f = self.R_bi @ np.asarray(accel, dtype=float)
        if np.any(self.r):
            a = self._alpha(int(t_ns), w)
            f = f - np.cross(a, self.r) - np.cross(w, np.cross(w, self.r))
        yaw = None
        if orientation is not None:
            R_wb = quat_matrix(orientation) @ self.R_bi.T
            yaw = matrix_yaw(R_wb)
            if self.remove_gravity:
                f = f - R_wb.T @ np.array([0.0, 0.0, self.g]) + np.array([0.0, 0.0, self.g])
        elif self.remove_gravity:
            self.no_orientation += 1
        return w, f, yaw


def mount_from_config(
    cfg: ImuMountConfig, tf: tuple[np.ndarray, np.ndarray] | None = None
) -> ImuToBase:
    """The :class:`ImuToBase` of ``ros.imu_mount``; ``tf`` = ``(R_bi [3, 3], r [3])`` from a
    bag's ``/tf_static`` replaces the configured rotation and lever arm (with ``from_tf``)."""
    if tf is not None and cfg.from_tf:
        R, r = tf
    else:
        R, r = rpy_matrix(*cfg.rotation_rpy), np.asarray(cfg.lever_arm_m, dtype=float)
    return ImuToBase(R, r, cfg.remove_gravity, cfg.gravity_m_s2, cfg.alpha_window_s)
