"""Planar geometry written once: angle wrapping and yaw <-> quaternion.

Angles are in radians; yaw is the rotation about +z, wrapped to (−π, π]. Quaternions are
``(qx, qy, qz, qw)`` (ROS and TUM order), Hamilton convention; yaw is their z-y-x (yaw, pitch,
roll) Euler angle's first component, i.e. the planar part of any 3-D rotation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mfrpinp.core.backend import FLOAT, Backend, backend, float_atan2

Array = Any  # numpy.ndarray, torch.Tensor or Python float (see mfrpinp.core.backend)


def wrap_angle(a: Array, b: Backend | None = None) -> Array:
    """Wrap angles [rad] to (−π, π]: numpy or torch of any shape, or a Python float (a float).

    ``b``: the backend to compute with when the caller knows it (the priors' one-state path,
    whose arguments may be numpy scalars but must stay Python floats); default: ``a``'s.
    """
    if b is FLOAT or type(a) is float:
        # The online estimator's per-step path (several calls per wheel sample), written out
        # as it was before the backend existed: the dispatch below adds a lookup and a lambda
        # call. The same operations as FLOAT's, so the result is the same.
        w = float_atan2(math.sin(a), math.cos(a))
        return w + 2 * math.pi if w <= -math.pi else w
    b = b or backend(a)
    w = b.atan2(b.sin(a), b.cos(a))
    # atan2 returns −π for the exact branch point; map it to +π so the interval is (−π, π].
    return b.where(w <= -math.pi, w + 2 * math.pi, w)


def yaw_to_quaternion(theta: Any) -> np.ndarray:
    """``[..., 4]`` unit quaternions ``(qx, qy, qz, qw)`` of rotations by ``theta`` [...] rad
    about +z (a scalar gives shape ``(4,)``)."""
    h = 0.5 * np.asarray(theta, dtype=np.float64)
    z = np.zeros_like(h)
    return np.stack([z, z, np.sin(h), np.cos(h)], axis=-1)


def quaternion_to_yaw(qx: Any, qy: Any, qz: Any, qw: Any) -> Any:
    """Yaw [rad] in (−π, π] of quaternions given by their components (scalars or arrays of one
    broadcastable shape; all scalars give a float).

    Invariant to the quaternion's norm: ROS publishers and logged CSVs rarely normalise
    exactly, and the textbook ``1 − 2(qy² + qz²)`` form is only right for unit quaternions. The
    zero quaternion (no rotation at all) gives 0; callers reading external data refuse it.
    """
    qx, qy, qz, qw = (np.asarray(q, dtype=np.float64) for q in (qx, qy, qz, qw))
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)
    yaw = np.where(yaw <= -math.pi, yaw + 2 * math.pi, yaw)
    return float(yaw) if yaw.ndim == 0 else yaw
