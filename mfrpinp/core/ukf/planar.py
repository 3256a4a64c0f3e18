"""Planar ground-truth UKF for a skid-steer / differential-drive robot (pure numpy, no I/O).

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
(``None``: constant acceleration). Process noise ``Q = diag(process_noise) · dt``.

The published output is the paper's inertial 6-state ``[x, y, θ, ẋ, ẏ, θ̇]`` and its 6×6
covariance, obtained by an unscented transform of the internal sigma points through
``[x, y, θ, u cosθ − v sinθ, u sinθ + v cosθ, r]`` (:meth:`PlanarUkf.estimate`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.ukf.engine import (
    CovarianceError,
    UnscentedKalmanFilter,
    angle_add_fn,
    angle_mean_fn,
    angle_residual_fn,
    unscented_transform,
)
from mfrpinp.core.ukf.settings import (
    PLANAR_COMPONENTS,
    RL_COMPONENTS,
    SensorFusionConfig,
    UkfConfig,
)
from mfrpinp.core.units import NS as _NS

#: Internal state component names, in order (velocities and accelerations in the body frame).
STATE_NAMES: tuple[str, ...] = PLANAR_COMPONENTS  # ("x","y","yaw","vx","vy","vyaw","ax","ay")
STATE_INDEX: dict[str, int] = {c: i for i, c in enumerate(STATE_NAMES)}
YAW = STATE_INDEX["yaw"]
#: Names of the published inertial 6-state.
OUTPUT_NAMES: tuple[str, ...] = ("x", "y", "yaw", "xdot", "ydot", "yawdot")

REJECT_REASONS: tuple[str, ...] = (
    "nonfinite_value",
    "nonfinite_variance",
    "negative_variance",
    "not_psd",
    "duplicate_stamp",
    "out_of_order",
    "too_old",
    "numerical",
)
_POSE = ("x", "y", "yaw")
_DIFF_MAP = {"x": "vx", "y": "vy", "yaw": "vyaw"}
_MAX_SUBSTEPS = 1000

Status = Literal["fused", "initialised", "reset", "seeded", "gated", "rejected", "ignored"]


@dataclass(frozen=True)
class InertialEstimate:
    """The published estimate.

    Attributes:
        stamp_ns: time of the estimate [ns].
        mean: ``[6]`` ``[x, y, θ, ẋ, ẏ, θ̇]`` inertial frame (m, m, rad in (−π, π], m/s, m/s, rad/s).
        cov: ``[6, 6]`` covariance (θ residuals wrapped).
        initialized: internal component name -> whether a measurement has set it yet.
    """

    stamp_ns: int
    mean: np.ndarray
    cov: np.ndarray
    initialized: dict[str, bool]


@dataclass(frozen=True)
class FusionOutcome:
    """What happened to one measurement.

    ``status``: ``fused`` (Kalman update), ``initialised`` (first measurement of some component
    set it, possibly together with an update of the others), ``reset`` (re-initialised after
    ``reset_after_gated`` consecutive gated ones), ``seeded`` (a relative sensor's anchor or a
    differential sensor's first pose: nothing to fuse yet), ``gated`` (Mahalanobis test failed),
    ``rejected`` (input policy, see ``reason``), ``ignored`` (no configured component present).
    """

    status: Status
    reason: str | None = None
    mahalanobis: float | None = None

    @property
    def used(self) -> bool:
        """True if the measurement changed the state."""
        return self.status in ("fused", "initialised", "reset")


@dataclass
class _Sensor:
    cfg: SensorFusionConfig
    last_stamp_ns: int | None = None  # last measurement that passed validation
    last_ok_ns: int | None = None  # last one fused, initialised or seeded (liveness)
    stale: bool = False
    consecutive_gated: int = 0
    anchor: np.ndarray | None = None  # relative mode: SE(2) sensor frame -> filter frame
    prev_pose: tuple[int, np.ndarray, np.ndarray] | None = None  # differential: (t, pose, cov)
    counts: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))

    def bump(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n


def _se2_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], float(wrap_angle(a[2] + b[2]))]
    )


def _se2_inverse(a: np.ndarray) -> np.ndarray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def _rot_block(theta: float, comps: Sequence[str]) -> np.ndarray:
    """Jacobian [k, k] rotating the (x, y) pair of ``comps`` by ``theta`` (identity elsewhere)."""
    J = np.eye(len(comps))
    if "x" in comps and "y" in comps:
        i, j = comps.index("x"), comps.index("y")
        c, s = math.cos(theta), math.sin(theta)
        J[i, i], J[i, j], J[j, i], J[j, j] = c, -s, s, c
    return J


class PlanarUkf:
    """Ground-truth UKF for a planar robot, configured robot_localization-style.

    Args:
        config: :class:`UkfConfig` (sigma-point parameters, noise, timing policy, sensors).

    Measurements enter through :meth:`update` (generic, by robot_localization component name)
    or the helpers :meth:`update_pose`, :meth:`update_twist`, :meth:`update_wheel_twist`,
    :meth:`update_imu`. Each is first predicted to its stamp, then fused. Only the components
    selected by the sensor's 15-boolean ``fuse`` vector are used (the measurement matrix H picks
    them from the state); the 3-D ones (z, roll, pitch, vz, vroll, vpitch, az) are ignored in
    ``two_d_mode``. The first measurement of a state component *initialises* it (value and
    variance from the measurement, no cross-covariance) instead of being fused.

    Input policy (enforced, every case counted per sensor, see :meth:`counters`):

    * **Stamps** are integer nanoseconds. Per sensor, a stamp equal to the last validated one of
      that sensor is rejected as ``duplicate_stamp``; an earlier one as ``out_of_order``. A
      stamp older than the filter time by more than ``late_tolerance_s`` is rejected as
      ``too_old`` (the filter does not rewind; feed it in stamp order, e.g. through a reorder
      buffer sized to the slowest sensor's latency). A stamp older by at most the tolerance is
      fused at the filter time (``late_fused``). Both ``out_of_order`` and ``too_old`` add to
      the sensor's ``out_of_order`` total.
    * **Values**: any NaN/Inf among the components to be fused rejects the whole measurement
      (``nonfinite_value``); components the sensor does not fuse are not inspected.
    * **Covariances** (full ``[k, k]``, variances ``[k]`` or ``None`` = the sensor's
      ``noise_std``): NaN/Inf -> ``nonfinite_variance``; a negative variance ->
      ``negative_variance``; an indefinite matrix (eigenvalue < −1e-6·largest) -> ``not_psd``.
      After ``covariance_scale``, eigenvalues (so variances) below ``min_variance`` are raised
      to it and counted as ``clamped`` (the measurement is still used).
    * **Gating**: with ``mahalanobis_threshold`` set, a measurement whose Mahalanobis distance
      exceeds it is ``gated`` (not fused). After ``reset_after_gated`` consecutive gated
      measurements the next one re-initialises what it measures (``gate_resets``).
    * **Timeouts**: a sensor whose last fused/seeded measurement is older than ``timeout_s``
      (relative to the filter time) is marked stale (``stale_events``); its next used
      measurement marks it live again (``recoveries``). A differential sensor that was silent
      longer than its timeout re-seeds instead of differencing across the gap.
    * A numerical failure of an update (non-finite result) rolls it back (``numerical``); the
      covariance is always kept symmetric positive definite (eigenvalue repair, counted in
      ``pd_repairs``). The filter never holds NaN.
    * Programming errors raise: unknown sensor name (``KeyError``), non-integer stamp
      (``TypeError``), wrong array shapes or unknown component names (``ValueError``).
    """

    def __init__(self, config: UkfConfig | None = None) -> None:
        self.config = cfg = config if config is not None else UkfConfig()
        self._tau = cfg.accel_time_constant_s
        self._ukf = UnscentedKalmanFilter(
            len(STATE_NAMES),
            self._fx,
            alpha=cfg.alpha,
            beta=cfg.beta,
            kappa=cfg.kappa,
            Q_rate=np.diag(cfg.process_noise.as_tuple()),
            x_mean_fn=angle_mean_fn([YAW]),
            x_residual_fn=angle_residual_fn([YAW]),
            x_add_fn=angle_add_fn([YAW]),
            vectorized=True,
            pd_policy="repair",
            eig_floor=cfg.eigenvalue_floor,
        )
        self._ukf.P = np.diag(cfg.initial_variance.as_tuple())
        self._init = np.zeros(len(STATE_NAMES), dtype=bool)
        self._t_ns: int | None = None
        self._late_ns = round(cfg.late_tolerance_s * _NS)
        self._sensors = {name: _Sensor(s) for name, s in cfg.sensors.items()}
        self._predictions = 0

    # ------------------------------------------------------------------ motion model

    def _deriv(self, s: np.ndarray) -> np.ndarray:
        th, u, v, r, ax, ay = s[:, 2], s[:, 3], s[:, 4], s[:, 5], s[:, 6], s[:, 7]
        c, sn = np.cos(th), np.sin(th)
        d = np.empty_like(s)
        d[:, 0] = u * c - v * sn
        d[:, 1] = u * sn + v * c
        d[:, 2] = r
        d[:, 3] = ax + v * r
        d[:, 4] = ay - u * r
        d[:, 5] = 0.0
        if self._tau is None:
            d[:, 6:8] = 0.0
        else:
            d[:, 6] = -ax / self._tau
            d[:, 7] = -ay / self._tau
        return d

    def _fx(self, sigmas: np.ndarray, dt: float) -> np.ndarray:
        """Motion model on sigma points ``[N, 8]`` over ``dt`` seconds (RK4, yaw wrapped)."""
        s = np.array(sigmas, dtype=float)
        if dt <= 0:
            return s
        m = min(_MAX_SUBSTEPS, max(1, math.ceil(dt / self.config.max_substep_s - 1e-9)))
        h = dt / m
        for _ in range(m):
            k1 = self._deriv(s)
            k2 = self._deriv(s + 0.5 * h * k1)
            k3 = self._deriv(s + 0.5 * h * k2)
            k4 = self._deriv(s + h * k3)
            s = s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        s[:, YAW] = wrap_angle(s[:, YAW])
        return s

    def motion(self, states: np.ndarray, dt: float) -> np.ndarray:
        """The motion model the prediction applies to each sigma point: states ``[N, 8]``
        (:data:`STATE_NAMES` order) advanced ``dt`` [s] → ``[N, 8]`` (a new array; the filter
        is untouched)."""
        return self._fx(states, dt)

    # ------------------------------------------------------------------ time and output

    @property
    def time_ns(self) -> int | None:
        """Filter time [ns]: stamp of the latest prediction/measurement, None before any."""
        return self._t_ns

    @property
    def x(self) -> np.ndarray:
        """Internal state ``[8]`` (copy), see :data:`STATE_NAMES`."""
        return self._ukf.x.copy()

    @property
    def P(self) -> np.ndarray:
        """Internal covariance ``[8, 8]`` (copy)."""
        return self._ukf.P.copy()

    @property
    def initialized(self) -> dict[str, bool]:
        return {c: bool(b) for c, b in zip(STATE_NAMES, self._init, strict=True)}

    def set_state(
        self, x: np.ndarray, P: np.ndarray, t_ns: int | None = None, initialized: bool = True
    ) -> None:
        """Set the internal state ``x`` [8] and covariance ``P`` [8, 8] (e.g. a known start)."""
        x = np.asarray(x, float).reshape(len(STATE_NAMES)).copy()
        P = np.asarray(P, float).reshape(len(STATE_NAMES), len(STATE_NAMES))
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            raise ValueError("state and covariance must be finite")
        x[YAW] = wrap_angle(x[YAW])
        self._ukf._commit(x, P)
        self._init[:] = initialized
        if t_ns is not None:
            self._t_ns = self._stamp(t_ns)

    def _advance_to(self, t_ns: int) -> None:
        if self._t_ns is None:
            self._t_ns = t_ns
        elif t_ns > self._t_ns:
            self._ukf.predict((t_ns - self._t_ns) / _NS)
            self._predictions += 1
            self._t_ns = t_ns
        self._refresh_health(self._t_ns)

    def predict_to(self, t_ns: int) -> InertialEstimate:
        """Advance the filter to ``t_ns`` and return the estimate there (mutates the filter).

        After this, measurements stamped earlier than ``t_ns − late_tolerance_s`` are rejected;
        for outputs at a fixed rate while slower sensors lag, prefer :meth:`peek`. A ``t_ns``
        before the filter time changes nothing and the estimate carries the filter time.
        """
        self._advance_to(self._stamp(t_ns))
        return self.estimate()

    def peek(self, t_ns: int) -> InertialEstimate:
        """The estimate predicted to ``t_ns`` without changing the filter (for 50 Hz output)."""
        t = self._stamp(t_ns)
        if self._t_ns is None or t <= self._t_ns:
            return self.estimate()
        saved = (self._ukf.x, self._ukf.P, self._ukf.sigmas_f, self._ukf.pd_repairs)
        try:
            self._ukf.predict((t - self._t_ns) / _NS)
            return self.estimate(stamp_ns=t)
        finally:
            self._ukf.x, self._ukf.P, self._ukf.sigmas_f, self._ukf.pd_repairs = saved

    def sigma_points(self) -> np.ndarray:
        """Sigma points ``[17, 8]`` of the current state and covariance (:data:`STATE_NAMES`
        order; yaw wrapped to (−π, π], so a mean near ±π gives points on both sides). A
        covariance that is not PD is repaired first (counted in ``pd_repairs``)."""
        return self._ukf.sigma_points()

    def estimate(self, stamp_ns: int | None = None) -> InertialEstimate:
        """Inertial 6-state ``[x, y, θ, ẋ, ẏ, θ̇]`` and 6×6 covariance at the filter time."""
        sig = self._ukf.sigma_points()
        th, u, v = sig[:, 2], sig[:, 3], sig[:, 4]
        c, s = np.cos(th), np.sin(th)
        out = np.stack([sig[:, 0], sig[:, 1], th, u * c - v * s, u * s + v * c, sig[:, 5]], 1)
        m, C = unscented_transform(
            out,
            self._ukf.Wm,
            self._ukf.Wc,
            mean_fn=angle_mean_fn([2]),
            residual_fn=angle_residual_fn([2]),
        )
        stamp = stamp_ns if stamp_ns is not None else (self._t_ns or 0)
        return InertialEstimate(int(stamp), m, C, self.initialized)

    # ------------------------------------------------------------------ health and counters

    def _refresh_health(self, now_ns: int) -> None:
        for st in self._sensors.values():
            if st.last_ok_ns is None or st.stale:
                continue
            if now_ns - st.last_ok_ns > st.cfg.timeout_s * _NS:
                st.stale = True
                st.bump("stale_events")

    def sensor_health(self, t_ns: int | None = None) -> dict[str, dict[str, Any]]:
        """Per sensor: ``state`` ('never' | 'ok' | 'stale'), ``last_ok_ns``, ``age_s``.

        Evaluated at ``t_ns`` (default: the filter time).
        """
        now = self._t_ns if t_ns is None else self._stamp(t_ns)
        if now is not None:
            self._refresh_health(now)
        out: dict[str, dict[str, Any]] = {}
        for name, st in self._sensors.items():
            if st.last_ok_ns is None:
                out[name] = {"state": "never", "last_ok_ns": None, "age_s": None}
            else:
                age = (now - st.last_ok_ns) / _NS if now is not None else 0.0
                out[name] = {
                    "state": "stale" if st.stale else "ok",
                    "last_ok_ns": st.last_ok_ns,
                    "age_s": age,
                }
        return out

    def counters(self) -> dict[str, Any]:
        """Counters as a plain dict: ``{sensor: {...}, "_filter": {...}}``.

        Per sensor: ``received, accepted`` (fused + initialised + reset), ``fused, initialised,
        seeded, gated, gate_resets, clamped, late_fused, ignored, out_of_order`` (rejected as
        out_of_order or too_old), ``stale_events, recoveries`` and ``rejected`` (reason -> n,
        reasons in :data:`REJECT_REASONS`). ``_filter``: ``predictions, pd_repairs``.
        """
        keys = (
            "received",
            "accepted",
            "fused",
            "initialised",
            "seeded",
            "gated",
            "gate_resets",
            "clamped",
            "late_fused",
            "ignored",
            "stale_events",
            "recoveries",
        )
        out: dict[str, Any] = {}
        for name, st in self._sensors.items():
            d: dict[str, Any] = {k: st.counts.get(k, 0) for k in keys}
            d["out_of_order"] = st.rejected["out_of_order"] + st.rejected["too_old"]
            d["rejected"] = dict(st.rejected)
            d["rejected_total"] = sum(st.rejected.values())
            out[name] = d
        out["_filter"] = {"predictions": self._predictions, "pd_repairs": self._ukf.pd_repairs}
        return out

    # ------------------------------------------------------------------ measurement helpers

    def update_pose(
        self, sensor: str, t_ns: int, pose: Sequence[float], cov: Any = None
    ) -> FusionOutcome:
        """Pose ``[x, y, θ]`` (m, m, rad) with covariance ``[3, 3]``, variances ``[3]`` or None.

        Honours the sensor's ``relative`` / ``differential`` mode (e.g. ICP absolute, VO
        differential).
        """
        return self.update(sensor, t_ns, _POSE, pose, cov)

    def update_twist(
        self, sensor: str, t_ns: int, twist: Sequence[float], cov: Any = None
    ) -> FusionOutcome:
        """Body twist ``[vx, vy, vyaw]`` (m/s, m/s, rad/s); cov ``[3, 3]`` / ``[3]`` / None."""
        return self.update(sensor, t_ns, ("vx", "vy", "vyaw"), twist, cov)

    def update_wheel_twist(
        self,
        sensor: str,
        t_ns: int,
        v: float,
        yaw_rate: float,
        var_v: float | None = None,
        var_yaw_rate: float | None = None,
    ) -> FusionOutcome:
        """Wheel odometry twist: forward speed ``v`` [m/s] and yaw rate [rad/s].

        Also offers ``vy = 0`` (the nonholonomic constraint) with the sensor's ``noise_std`` for
        vy; it is fused only if the sensor's ``fuse`` vector selects vy. Missing variances come
        from ``noise_std``.
        """
        std = self._sensors[sensor].cfg.noise_std if sensor in self._sensors else None
        if std is None:
            raise KeyError(f"unknown sensor {sensor!r}")
        var = [
            std[6] ** 2 if var_v is None else var_v,
            std[7] ** 2,
            std[11] ** 2 if var_yaw_rate is None else var_yaw_rate,
        ]
        return self.update(sensor, t_ns, ("vx", "vy", "vyaw"), (v, 0.0, yaw_rate), var)

    def update_imu(
        self,
        sensor: str,
        t_ns: int,
        *,
        gyro: Sequence[float] | None = None,
        accel: Sequence[float] | None = None,
        yaw: float | None = None,
        gyro_cov: Any = None,
        accel_cov: Any = None,
        yaw_var: float | None = None,
    ) -> FusionOutcome:
        """IMU sample: ``gyro`` [3] rad/s and ``accel`` [3] m/s² in the body frame, optional
        magnetometer ``yaw`` [rad] (absolute, or through the sensor's ``relative`` mode).

        In two_d_mode only gyro z (vyaw), accel x/y (ax, ay; level ground, no lever arm) and yaw
        are used. Covariances: ``[3, 3]`` / ``[3]`` / None (-> ``noise_std``) per block.
        """
        if sensor not in self._sensors:
            raise KeyError(f"unknown sensor {sensor!r}")
        std = self._sensors[sensor].cfg.noise_std
        comps: list[str] = []
        vals: list[float] = []
        blocks: list[np.ndarray] = []
        for names, v, c in (
            (("vroll", "vpitch", "vyaw"), gyro, gyro_cov),
            (("ax", "ay", "az"), accel, accel_cov),
            (("yaw",), None if yaw is None else [yaw], None if yaw_var is None else [yaw_var]),
        ):
            if v is None:
                continue
            arr = np.asarray(v, dtype=float).reshape(-1)
            if arr.shape != (len(names),):
                raise ValueError(f"IMU block {names} needs {len(names)} values, got {arr.shape}")
            comps += names
            vals += list(arr)
            blocks.append(self._cov_block(names, c, std))
        if not comps:
            raise ValueError("update_imu needs at least one of gyro, accel, yaw")
        k = len(comps)
        C = np.zeros((k, k))
        i = 0
        for b in blocks:
            C[i : i + len(b), i : i + len(b)] = b
            i += len(b)
        return self.update(sensor, t_ns, comps, vals, C)

    @staticmethod
    def _cov_block(names: Sequence[str], cov: Any, std: Sequence[float]) -> np.ndarray:
        k = len(names)
        if cov is None:
            return np.diag([std[RL_COMPONENTS.index(c)] ** 2 for c in names])
        a = np.asarray(cov, dtype=float)
        if a.shape == (k,):
            return np.diag(a)
        if a.shape == (k, k):
            return a
        raise ValueError(
            f"covariance for {tuple(names)} must be [{k}] or [{k}, {k}], got {a.shape}"
        )

    # ------------------------------------------------------------------ the generic update

    @staticmethod
    def _stamp(t_ns: Any) -> int:
        if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
            raise TypeError(f"stamps are integer nanoseconds, got {type(t_ns).__name__}")
        return int(t_ns)

    def _reject(self, st: _Sensor, reason: str) -> FusionOutcome:
        st.rejected[reason] += 1
        return FusionOutcome("rejected", reason)

    def update(
        self,
        sensor: str,
        t_ns: int,
        components: Sequence[str],
        values: Sequence[float],
        cov: Any = None,
    ) -> FusionOutcome:
        """Fuse one measurement given by robot_localization component names.

        Args:
            sensor: configured sensor name (a key of ``UkfConfig.sensors``).
            t_ns: measurement stamp [ns] (int).
            components: names from :data:`RL_COMPONENTS` that this message provides, [k].
            values: [k] values in SI units (yaw in rad, any branch; it is wrapped).
            cov: ``[k, k]`` covariance, ``[k]`` variances, or None (use the sensor's noise_std).

        Returns:
            :class:`FusionOutcome`. The policy is in the class docstring.
        """
        if sensor not in self._sensors:
            raise KeyError(f"unknown sensor {sensor!r}; configured: {sorted(self._sensors)}")
        st = self._sensors[sensor]
        cfg = st.cfg
        t = self._stamp(t_ns)
        comps = list(components)
        bad = [c for c in comps if c not in RL_COMPONENTS]
        if bad or len(set(comps)) != len(comps):
            raise ValueError(f"components must be distinct names from RL_COMPONENTS, got {comps}")
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.shape != (len(comps),):
            raise ValueError(f"{len(comps)} components but values has shape {v.shape}")
        C = self._cov_block(comps, cov, cfg.noise_std)
        st.bump("received")

        # -- stamps
        if st.last_stamp_ns is not None and t <= st.last_stamp_ns:
            return self._reject(st, "duplicate_stamp" if t == st.last_stamp_ns else "out_of_order")
        late = self._t_ns is not None and t < self._t_ns
        if late and t < self._t_ns - self._late_ns:
            return self._reject(st, "too_old")

        # -- which components: selected by the fuse vector (planar only), plus the whole
        #    provided pose when a relative/differential transform needs it.
        pose_given = [c for c in _POSE if c in comps]
        if cfg.differential:
            if len(pose_given) != 3:
                raise ValueError(f"differential sensor {sensor!r} needs x, y and yaw")
            selected = [c for c in comps if c not in _POSE and cfg.fused(c)]
            selected = [c for c in selected if c in STATE_INDEX]
            diff_sel = [c for c in _POSE if cfg.fused(c)]
        else:
            selected = [c for c in comps if cfg.fused(c) and c in STATE_INDEX]
            diff_sel = []
        need_pose = cfg.differential or (cfg.relative and any(c in selected for c in _POSE))
        if cfg.relative and need_pose and (("x" in pose_given) != ("y" in pose_given)):
            raise ValueError(f"relative sensor {sensor!r}: give both x and y, or neither")
        check = list(dict.fromkeys((pose_given if need_pose else []) + selected))
        if not check:
            st.bump("ignored")
            return FusionOutcome("ignored")
        ci = [comps.index(c) for c in check]
        v, C = v[ci], C[np.ix_(ci, ci)]

        # -- validation
        if not np.all(np.isfinite(v)):
            return self._reject(st, "nonfinite_value")
        if not np.all(np.isfinite(C)):
            return self._reject(st, "nonfinite_variance")
        if np.any(np.diag(C) < 0):
            return self._reject(st, "negative_variance")
        C = 0.5 * (C + C.T) * cfg.covariance_scale
        w = np.linalg.eigvalsh(C)
        if w[0] < -1e-6 * max(float(np.max(np.abs(w))), 1e-300):
            return self._reject(st, "not_psd")
        if "yaw" in check:
            v[check.index("yaw")] = wrap_angle(v[check.index("yaw")])

        # -- valid: advance the filter to the stamp (late ones are fused at the filter time)
        st.last_stamp_ns = t
        self._advance_to(t)
        if late:
            st.bump("late_fused")

        seeded = False
        init_only: list[str] | None = None
        if cfg.differential:
            check, v, C, seeded = self._differential(st, t, check, v, C)
            selected = selected + [_DIFF_MAP[c] for c in diff_sel]
        elif cfg.relative and need_pose:
            v, C, first = self._relative(st, check, v, C)
            if first:  # the anchor carries no information on the pose: only initialise
                init_only = [c for c in _POSE if c in check and not self._init[STATE_INDEX[c]]]
        if seeded:
            keep = [c for c in selected if c not in _DIFF_MAP.values()]
        elif init_only is not None:
            keep = [c for c in selected if c not in _POSE or c in init_only]
        else:
            keep = selected
        if not keep:
            self._alive(st, t)
            st.bump("seeded")
            return FusionOutcome("seeded")
        ki = [check.index(c) for c in keep]
        z, R = v[ki], C[np.ix_(ki, ki)]

        # -- variance floor (eigenvalue clip: for a diagonal R this is a plain clamp)
        w, V = np.linalg.eigh(R)
        if w[0] < cfg.min_variance:
            R = (V * np.maximum(w, cfg.min_variance)) @ V.T
            R = 0.5 * (R + R.T)
            st.bump("clamped")
        return self._fuse(st, t, keep, z, R)

    # ------------------------------------------------------------------ modes

    def _alive(self, st: _Sensor, t: int) -> None:
        if st.stale:
            st.stale = False
            st.bump("recoveries")
        st.last_ok_ns = t if st.last_ok_ns is None else max(st.last_ok_ns, t)

    def _relative(
        self, st: _Sensor, comps: list[str], v: np.ndarray, C: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        has_pos, has_yaw = "x" in comps, "yaw" in comps
        m = np.array(
            [
                v[comps.index("x")] if has_pos else 0.0,
                v[comps.index("y")] if has_pos else 0.0,
                v[comps.index("yaw")] if has_yaw else 0.0,
            ]
        )
        first = st.anchor is None
        if first:
            f = self._ukf.x[:3].copy()
            if not has_yaw:
                f[2] = 0.0
            st.anchor = _se2_compose(f, _se2_inverse(m))
        mt = _se2_compose(st.anchor, m)
        v = v.copy()
        for i, c in enumerate(_POSE):
            if c in comps:
                v[comps.index(c)] = mt[i]
        J = _rot_block(float(st.anchor[2]), comps)
        return v, J @ C @ J.T, first

    def _differential(
        self, st: _Sensor, t: int, comps: list[str], v: np.ndarray, C: np.ndarray
    ) -> tuple[list[str], np.ndarray, np.ndarray, bool]:
        pi = [comps.index(c) for c in _POSE]
        pose, pcov = v[pi].copy(), C[np.ix_(pi, pi)].copy()
        prev, st.prev_pose = st.prev_pose, (t, pose, pcov)
        out = [_DIFF_MAP.get(c, c) for c in comps]
        if prev is None or (t - prev[0]) > st.cfg.timeout_s * _NS or t <= prev[0]:
            return out, v, C, True
        dt = (t - prev[0]) / _NS
        delta = _se2_compose(_se2_inverse(prev[1]), pose)
        J = _rot_block(-float(prev[1][2]), list(_POSE))
        # Consecutive poses' errors are treated as independent: conservative for odometry.
        tw_cov = J @ (prev[2] + pcov) @ J.T / dt**2
        v, C = v.copy(), C.copy()
        v[pi] = delta / dt
        C[np.ix_(pi, pi)] = tw_cov
        others = [i for i in range(len(comps)) if i not in pi]
        C[np.ix_(pi, others)] = 0.0
        C[np.ix_(others, pi)] = 0.0
        return out, v, C, False

    # ------------------------------------------------------------------ fusion

    def _fuse(
        self, st: _Sensor, t: int, comps: list[str], z: np.ndarray, R: np.ndarray
    ) -> FusionOutcome:
        cfg = st.cfg
        idx = [STATE_INDEX[c] for c in comps]
        reset = cfg.reset_after_gated is not None and st.consecutive_gated >= cfg.reset_after_gated
        init_j = (
            list(range(len(idx))) if reset else [j for j, i in enumerate(idx) if not self._init[i]]
        )
        upd_j = [j for j in range(len(idx)) if j not in init_j]
        d = None
        if upd_j:
            sub = [idx[j] for j in upd_j]
            yaw_pos = [k for k, i in enumerate(sub) if i == YAW]
            try:
                res = self._ukf.update(
                    z[upd_j],
                    R[np.ix_(upd_j, upd_j)],
                    lambda s, sub=sub: s[:, sub],
                    z_mean_fn=angle_mean_fn(yaw_pos),
                    z_residual_fn=angle_residual_fn(yaw_pos),
                    gate=cfg.mahalanobis_threshold,
                )
            except CovarianceError:
                return self._reject(st, "numerical")
            d = math.sqrt(max(res.mahalanobis_sq, 0.0))
            if not res.accepted:
                st.consecutive_gated += 1
                st.bump("gated")
                return FusionOutcome("gated", mahalanobis=d)
        if init_j:
            ii = [idx[j] for j in init_j]
            x, P = self._ukf.x.copy(), self._ukf.P.copy()
            x[ii] = z[init_j]
            P[ii, :] = 0.0
            P[:, ii] = 0.0
            P[np.ix_(ii, ii)] = R[np.ix_(init_j, init_j)]
            x[YAW] = wrap_angle(x[YAW])
            self._ukf._commit(x, P)
            self._init[ii] = True
        st.consecutive_gated = 0
        self._alive(st, t)
        st.bump("accepted")
        if reset:
            st.bump("gate_resets")
            status: Status = "reset"
        elif init_j:
            st.bump("initialised")
            status = "initialised"
        else:
            st.bump("fused")
            status = "fused"
        return FusionOutcome(status, mahalanobis=d)
