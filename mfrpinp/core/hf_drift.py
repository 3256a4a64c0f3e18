"""The high-fidelity odometry's own drift, as a world-frame uncertainty (DESIGN §3).

LiDAR ICP and visual odometry without loop closure drift: their pose error against the world
grows with the distance travelled (the classical "x % of distance" of an odometry's spec
sheet). Every filter anchored on them — the ground-truth UKF and this estimator — inherits that
error, and nothing on board can see it: the UKF models ICP as unbiased, and the calibrator
scores estimates against those same fused states. Measured in sim (ICP drift 0.2 % and
0.0005 rad per metre): at the start of the eval's HF denials the fused state was 0.05-0.19 m
and 0.02-0.05 rad from the truth, 3-13 of its own σ, so the published band covered the truth
at no step in a denial's first second.

So the estimate carries a second, separate part of its uncertainty: ``drift_std`` in
``[x, y, θ]``, from the configured drift rates (``groundtruth.hf_drift_m_per_m``,
``groundtruth.hf_yaw_drift_rad_per_m``) times the distance the HF odometry has travelled since
its origin. It is kept apart from the calibrated band because the calibrator cannot score it
(its reference shares it); the band that covers the world-frame truth is
``sqrt(std² + drift_std²)`` (:func:`world_std`). A globally referenced HF source (RTK GPS, a
map) has drift rates 0.

Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.stream_clock import Tick, classify
from mfrpinp.core.units import NS

# A gap longer than this between two states adds nothing to the odometer: the robot's motion
# over it is unknown (a restart, a dropped stream), and inventing it would inflate the band.
MAX_GAP_S = 1.0


class Odometer:
    """Distance travelled [m], integrated from the planar speed of successive states.

    Speed·Δt rather than |Δposition|: an ICP correction moves the position without the robot
    moving, and summing those jumps would count them as travel.
    """

    def __init__(self, distance_m: float = 0.0) -> None:
        self.distance_m = float(distance_m)
        self._t: int | None = None

    def reset(self, distance_m: float = 0.0) -> None:
        """Start again at ``distance_m`` (e.g. the HF odometry's own figure)."""
        self.distance_m = float(distance_m)
        self._t = None

    def add(self, t_ns: int, state: np.ndarray) -> float:
        """Account for the state ``[6]`` at ``t_ns`` (speed held from the last state); returns
        the distance so far. Non-increasing stamps and non-finite speeds add nothing; a stamp
        more than ``MAX_GAP_S`` behind the last is a restarted source (a log replayed again, a
        clock reset): its odometry starts again from 0."""
        t_ns = int(t_ns)
        # The stream clock's restart rule (mfrpinp.core.stream_clock), at this gap: a source
        # that restarted its clock restarts the odometry.
        if classify(t_ns, self._t, int(MAX_GAP_S * NS)) is Tick.RESTART:
            self.reset()
        speed = math.hypot(float(state[3]), float(state[4]))
        if self._t is not None and t_ns > self._t and math.isfinite(speed):
            dt = (t_ns - self._t) / NS
            if dt <= MAX_GAP_S:
                self.distance_m += speed * dt
        if self._t is None or t_ns > self._t:
            self._t = t_ns
        return self.distance_m


def travelled_m(stamp_ns: np.ndarray, state: np.ndarray) -> np.ndarray:
    """``[N]`` the :class:`Odometer` over a whole stream of states ``[N, 6]`` (same result)."""
    odo = Odometer()
    return np.array([odo.add(int(t), s) for t, s in zip(stamp_ns, state, strict=True)])


def drift_std(distance_m: float, cfg: Config) -> np.ndarray:
    """``[3]`` world-frame std of the HF odometry's drift in ``[x, y, θ]`` [m, m, rad] after
    ``distance_m``. The position drift's direction is unknown, so its RMS length
    ``hf_drift_m_per_m · d`` is split evenly over x and y."""
    g = cfg.groundtruth
    d = max(float(distance_m), 0.0)
    p = g.hf_drift_m_per_m * d / math.sqrt(2.0)
    return np.array([p, p, g.hf_yaw_drift_rad_per_m * d])


def world_std(std: np.ndarray, drift: np.ndarray | None) -> np.ndarray:
    """``[..., 6]`` the std that covers the world-frame truth: ``std`` with the drift ``[..., 3]``
    added in quadrature on x, y, θ (None or absent: ``std`` itself)."""
    out = np.array(std, dtype=float, copy=True)
    if drift is None:
        return out
    d = np.asarray(drift, dtype=float)
    out[..., :3] = np.sqrt(out[..., :3] ** 2 + d**2)
    return out
