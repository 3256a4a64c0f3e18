"""Planar ground-truth UKF for a skid-steer / differential-drive robot (pure numpy, no I/O).

:class:`PlanarUkf` is the fuser: it owns the filter (an
:class:`~mfrpinp.core.ukf.engine.UnscentedKalmanFilter` over the 8-state of
:mod:`~mfrpinp.core.ukf.planar_model`, whose process model it predicts with), the per-sensor
input policy (stamps, validation, gating, timeouts, counters) and the update. How one
measurement is read (covariances, relative and differential poses) and what its outcome is:
:mod:`~mfrpinp.core.ukf.planar_measurements`.

Internal state ``s = [x, y, θ, u, v, r, a_x, a_y]`` (8; m, rad, m/s, rad/s, m/s², body-frame
velocities and accelerations). Process noise ``Q = diag(process_noise) · dt``. The published
output is the paper's inertial 6-state ``[x, y, θ, ẋ, ẏ, θ̇]`` and its 6×6 covariance, obtained
by an unscented transform of the internal sigma points through
``[x, y, θ, u cosθ − v sinθ, u sinθ + v cosθ, r]`` (:meth:`PlanarUkf.estimate`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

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
from mfrpinp.core.ukf.planar_measurements import (
    DIFF_MAP,
    POSE,
    FusionOutcome,
    SensorState,
    Status,
    check_stamp,
    counter_report,
    cov_block,
    differential_measurement,
    floor_variance,
    health_report,
    imu_measurement,
    refresh_health,
    relative_measurement,
    validate,
)
from mfrpinp.core.ukf.planar_model import STATE_INDEX, STATE_NAMES, YAW, propagate, to_inertial
from mfrpinp.core.ukf.settings import RL_COMPONENTS, UkfConfig
from mfrpinp.core.units import NS as _NS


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
        self._sensors = {name: SensorState(s) for name, s in cfg.sensors.items()}
        self._predictions = 0

    def motion(self, states: np.ndarray, dt: float) -> np.ndarray:
        """The motion model the prediction applies to each sigma point: states ``[N, 8]``
        (:data:`STATE_NAMES` order) advanced ``dt`` [s] → ``[N, 8]`` (a new array; the filter
        is untouched)."""
        return self._fx(states, dt)

    def _fx(self, sigmas: np.ndarray, dt: float) -> np.ndarray:
        return propagate(sigmas, dt, self._tau, self.config.max_substep_s)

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
            self._t_ns = check_stamp(t_ns)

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
        self._advance_to(check_stamp(t_ns))
        return self.estimate()

    def peek(self, t_ns: int) -> InertialEstimate:
        """The estimate predicted to ``t_ns`` without changing the filter (for 50 Hz output)."""
        t = check_stamp(t_ns)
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
        m, C = unscented_transform(
            to_inertial(sig),
            self._ukf.Wm,
            self._ukf.Wc,
            mean_fn=angle_mean_fn([2]),
            residual_fn=angle_residual_fn([2]),
        )
        stamp = stamp_ns if stamp_ns is not None else (self._t_ns or 0)
        return InertialEstimate(int(stamp), m, C, self.initialized)

    # ------------------------------------------------------------------ health and counters

    def _refresh_health(self, now_ns: int) -> None:
        refresh_health(self._sensors, now_ns)

    def sensor_health(self, t_ns: int | None = None) -> dict[str, dict[str, Any]]:
        """Per sensor: ``state`` ('never' | 'ok' | 'stale'), ``last_ok_ns``, ``age_s``.

        Evaluated at ``t_ns`` (default: the filter time).
        """
        now = self._t_ns if t_ns is None else check_stamp(t_ns)
        if now is not None:
            self._refresh_health(now)
        return health_report(self._sensors, now)

    def counters(self) -> dict[str, Any]:
        """Counters as a plain dict: ``{sensor: {...}, "_filter": {...}}``.

        Per sensor: ``received, accepted`` (fused + initialised + reset), ``fused, initialised,
        seeded, gated, gate_resets, clamped, late_fused, ignored, out_of_order`` (rejected as
        out_of_order or too_old), ``stale_events, recoveries`` and ``rejected`` (reason -> n,
        reasons in :data:`REJECT_REASONS`). ``_filter``: ``predictions, pd_repairs``.
        """
        out: dict[str, Any] = counter_report(self._sensors)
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
        return self.update(sensor, t_ns, POSE, pose, cov)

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
        comps, vals, C = imu_measurement(std, gyro, accel, yaw, gyro_cov, accel_cov, yaw_var)
        return self.update(sensor, t_ns, comps, vals, C)

    # ------------------------------------------------------------------ the generic update

    def _reject(self, st: SensorState, reason: str) -> FusionOutcome:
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
        t = check_stamp(t_ns)
        comps = list(components)
        bad = [c for c in comps if c not in RL_COMPONENTS]
        if bad or len(set(comps)) != len(comps):
            raise ValueError(f"components must be distinct names from RL_COMPONENTS, got {comps}")
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.shape != (len(comps),):
            raise ValueError(f"{len(comps)} components but values has shape {v.shape}")
        C = cov_block(comps, cov, cfg.noise_std)
        st.bump("received")

        # -- stamps
        if st.last_stamp_ns is not None and t <= st.last_stamp_ns:
            return self._reject(st, "duplicate_stamp" if t == st.last_stamp_ns else "out_of_order")
        late = self._t_ns is not None and t < self._t_ns
        if late and t < self._t_ns - self._late_ns:
            return self._reject(st, "too_old")

        # -- which components: selected by the fuse vector (planar only), plus the whole
        #    provided pose when a relative/differential transform needs it.
        pose_given = [c for c in POSE if c in comps]
        if cfg.differential:
            if len(pose_given) != 3:
                raise ValueError(f"differential sensor {sensor!r} needs x, y and yaw")
            selected = [c for c in comps if c not in POSE and cfg.fused(c)]
            selected = [c for c in selected if c in STATE_INDEX]
            diff_sel = [c for c in POSE if cfg.fused(c)]
        else:
            selected = [c for c in comps if cfg.fused(c) and c in STATE_INDEX]
            diff_sel = []
        need_pose = cfg.differential or (cfg.relative and any(c in selected for c in POSE))
        if cfg.relative and need_pose and (("x" in pose_given) != ("y" in pose_given)):
            raise ValueError(f"relative sensor {sensor!r}: give both x and y, or neither")
        check = list(dict.fromkeys((pose_given if need_pose else []) + selected))
        if not check:
            st.bump("ignored")
            return FusionOutcome("ignored")
        ci = [comps.index(c) for c in check]
        v, C = v[ci], C[np.ix_(ci, ci)]

        # -- validation
        reason, C = validate(v, C, cfg.covariance_scale)
        if reason is not None:
            return self._reject(st, reason)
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
            check, v, C, seeded = differential_measurement(st, t, check, v, C)
            selected = selected + [DIFF_MAP[c] for c in diff_sel]
        elif cfg.relative and need_pose:
            v, C, first = relative_measurement(st, self._ukf.x, check, v, C)
            if first:  # the anchor carries no information on the pose: only initialise
                init_only = [c for c in POSE if c in check and not self._init[STATE_INDEX[c]]]
        if seeded:
            keep = [c for c in selected if c not in DIFF_MAP.values()]
        elif init_only is not None:
            keep = [c for c in selected if c not in POSE or c in init_only]
        else:
            keep = selected
        if not keep:
            self._alive(st, t)
            st.bump("seeded")
            return FusionOutcome("seeded")
        ki = [check.index(c) for c in keep]
        z, R = v[ki], C[np.ix_(ki, ki)]

        # -- variance floor (eigenvalue clip: for a diagonal R this is a plain clamp)
        R, clamped = floor_variance(R, cfg.min_variance)
        if clamped:
            st.bump("clamped")
        return self._fuse(st, t, keep, z, R)

    # ------------------------------------------------------------------ liveness

    def _alive(self, st: SensorState, t: int) -> None:
        if st.stale:
            st.stale = False
            st.bump("recoveries")
        st.last_ok_ns = t if st.last_ok_ns is None else max(st.last_ok_ns, t)

    # ------------------------------------------------------------------ fusion

    def _fuse(
        self, st: SensorState, t: int, comps: list[str], z: np.ndarray, R: np.ndarray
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
