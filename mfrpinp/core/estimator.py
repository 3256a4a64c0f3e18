"""The online estimator (DESIGN §3 "Estimator semantics"): a Kalman filter around the learned
step. Pure: no bus, no clock, no torch (the model is called through ``predict``; MFR-PINP's
default is the numpy serving forward, :mod:`mfrpinp.core.serving`, through
:func:`~mfrpinp.core.predictors.mfrpinp_predictor`).

State: the planar mean ``[x, y, θ, ẋ, ẏ, θ̇]`` plus the gyro's yaw-rate bias ``b`` (7 states),
with a 7×7 covariance P. What is published is the first six and their 6×6 block.

* **Predict** at each wheel sample ``k+1`` (stamp ``t_{k+1}``) from the estimate at ``t_k``, the
  input ``u_k`` held over ``[t_k, t_{k+1})`` and the context window of steps ``≤ k`` — built by
  the shared :class:`FeatureStream`, the same code the trainer's samples come from. Only data
  stamped ≤ t_k enter; ``t_{k+1}`` contributes its time. The mean is the fused MFR-PINP step
  (``learned``) or, before weights arrive or when the guard rails refuse a step, the g2 prior
  (``physics``). By default (``inference.learned_heading`` off) the learned step gives the
  position and velocity increments and the filter's own g2 step the heading and yaw rate: the
  gyro measures yaw rate directly, and the model, trained on the raw gyro, cannot know today's
  bias (measured: heading RMSE over a 60 s denial 0.26 rad learned vs 0.19 with the
  filter's). ``P ← F P Fᵀ + Q`` with F the Jacobian of g2 with respect to the anchor
  (analytic through g2's sub-steps, :func:`~mfrpinp.core.physics.g2_jacobian`: no autograd on
  the robot; it agrees with central differences to ~1e-9 at a fraction of the cost; the learned
  step is g2 plus a correction whose anchor sensitivity is small next to g2's kinematics), and
  Q the learned step's own one-step covariance (``(process_noise_scale · σ_inc)²`` rotated from
  the body increment into the inertial frame) or, for a physics step,
  ``diag(physics_process_std²)·Δ`` —
  the fallback's uncertainty is its own, never the learned model's q̂.
* **Gyro**: before each prediction, the newest IMU sample stamped ≤ t_k updates the state as a
  measurement of ``θ̇ + b`` (noise: the UKF's configured gyro noise; gated). While HF states
  arrive the bias is observable, and it is held — with its random walk in P — through a
  denial; the model is fed the de-biased gyro. The bias is measured over a baseline of
  ``gyro_bias_window_s`` of HF headings (:mod:`mfrpinp.core.gyro_bias`: the raw gyro's integral
  minus the HF heading change, fused as a measurement of b, gated), and the HF updates do not
  touch it (a consider update): a fused odometry turns with the raw gyro between its pose
  fixes, so state by state its heading hides the bias (measured: bias 0.002-0.007 rad/s off
  at the start of every denial with per-state updates).
* **Update** on a high-fidelity (fused) state with its own covariance R: a Kalman update, not a
  snap. A late HF state (stamped ≤ the newest step, at most ``reanchor_max_age_s`` older) is
  data from the past: it is propagated with g2 through the inputs recorded since its stamp,
  its R inflated by the physics process noise over that time, and fused at the newest step.
  One further than ``hf_reset_d2`` (Mahalanobis²) replaces the estimate (a diverged recursion
  or a moved frame). Only pose and velocity are fused (``hf_update_states``): a fused state's
  yaw rate is the gyro's. Without HF (denied) it runs purely recursively and P grows.
* **Published covariance** = P + P_hf: consecutive fused states are not independent
  measurements, so after many updates P understates the error the newest HF state itself
  carries; P_hf is that state's R, propagated with F through a denial. Its velocity block is
  kept at least at that R's (``inference.hf_velocity_floor``, :func:`kalman.velocity_floor`):
  F takes the velocity from the wheels again each step and would propagate it away, but the
  learned velocity is taught the fused velocities, whose own error stays.
* **Drift** of the HF odometry itself (its error against the world, shared by every fused
  state and so invisible to P, P_hf and the calibrator) is published apart as ``drift_std``
  ``[x, y, θ]``: the configured drift rates times the distance travelled since the HF
  odometry's origin (the fused state's ``distance_m`` when it carries one, else this
  estimator's own odometer since it started). See :mod:`mfrpinp.core.hf_drift`.
* Wheel stamps more than ``rates.clock_reset_s`` behind the newest mean the source restarted
  (a log replayed again, a driver's clock reset): a fresh recursion starts; smaller steps back
  are stale or duplicated samples and are dropped (counted: ``stale_wheels``). The IMU stream
  is judged on its own the same way (``imu_clock_resets``, ``stale_imu``). The rules are
  :mod:`mfrpinp.core.stream_clock`'s.
* A wheel gap longer than ``max_gap_s`` restarts the context window; one longer than
  ``model.max_step_s`` (the longest step the model was trained on) is stepped with g2 and
  restarts the window too (the same samples the trainer leaves out).
* Guard rails, because a young model inside a recursion can diverge: a learned estimate that
  :func:`~mfrpinp.core.guard_rails.plausible_step` refuses (non-finite, too far from the g2
  step or the wheel kinematics) is replaced by the g2 step (counted as ``model_rejected``).
  If even that is non-finite, nothing is published for the step and the recursion keeps its
  last good state (``nonfinite_step``); P is kept symmetric PSD (:func:`kalman.sanitize`).
  Nothing non-finite ever leaves this class.
"""

from __future__ import annotations

import collections
import contextlib
import math
from dataclasses import dataclass, field

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.feature_stream import FeatureStream
from mfrpinp.core.guard_rails import plausible_step
from mfrpinp.core.gyro_bias import HeadingWindowBias
from mfrpinp.core.hf_drift import Odometer, drift_std
from mfrpinp.core.increments import from_increment_one, to_increment_one
from mfrpinp.core.kalman import (
    increment_covariance,
    kalman_update,
    kalman_update_scalar,
    numeric_jacobian,
    sanitize,
    velocity_floor,
)
from mfrpinp.core.physics import g1_one, g2, g2_jacobian, g2_one
from mfrpinp.core.predictors import Predict, mfrpinp_predictor
from mfrpinp.core.stream_clock import StreamClock, Tick
from mfrpinp.core.ukf.settings import RL_COMPONENTS
from mfrpinp.core.units import NS


@dataclass(frozen=True)
class StepEstimate:
    stamp_ns: int  # the instant the estimate is for (the new wheel sample's stamp)
    mean: np.ndarray  # [6] inertial [x, y, θ, ẋ, ẏ, θ̇]
    std_raw: np.ndarray  # [6] uncalibrated σ: sqrt(diag(cov))
    mode: str  # "learned" | "physics"
    model_version: int
    from_stamp_ns: int  # newest data stamp used (step k)
    prior: np.ndarray  # [6] the physics fallback's estimate on the same data (shadow g2 run)
    cov: np.ndarray  # [6, 6] the filter's propagated covariance of ``mean`` (uncalibrated)
    hf_age_s: float | None  # time since the last HF update [s] (None: never had one)
    gyro_bias: float = 0.0  # the filter's yaw-rate bias estimate [rad/s]
    # [3] world-frame std of the HF odometry's own drift in [x, y, θ] (kept apart from cov)
    drift_std: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # [6] the part of std_raw that is the last fused HF state's own error (P_hf's diagonal, its
    # velocity at least that state's R): shared with every later HF state for a while, so a
    # score against them cannot see it (see mfrpinp.core.denial_calibration). <= std_raw.
    anchor_std: np.ndarray = field(default_factory=lambda: np.zeros(6))


N_STATE = 7  # [x, y, θ, ẋ, ẏ, θ̇, gyro bias]
_H_HF = np.eye(6, N_STATE)
_H_GYRO = np.array([0.0, 0, 0, 0, 0, 1, 1])  # yaw rate + bias
_H_GYRO_NO_BIAS = np.array([0.0, 0, 0, 0, 0, 1, 0])
_H_BIAS = np.array([0.0, 0, 0, 0, 0, 0, 1])

# Every counter OnlineEstimator.counters holds, each from construction at 0: a health consumer
# sees the same keys from the first message on (a count that never happened reads 0).
COUNTERS: tuple[str, ...] = (
    "steps",  # wheel steps predicted
    "learned",  # ... by the model
    "physics",  # ... by the physics fallback (g2)
    # Why a step was not the model's (with model_rejected: every step not learned)
    "physics_no_model",  # ... no model has been set yet
    "physics_filling",  # ... the context ring is not full yet (after a (re)start)
    "physics_long_step",  # ... the step is longer than model.max_step_s
    "reanchors",  # HF states fused
    "restarts",  # recursions restarted after a wheel gap > max_gap_s
    "clock_resets",  # wheel source restarts (stamps jumped back)
    "imu_clock_resets",  # IMU source restarts
    "stale_wheels",  # wheel samples dropped as stale or duplicated
    "stale_imu",  # IMU samples dropped as stale or duplicated
    "imu_stale",  # model steps whose target had no fresh IMU sample
    "model_rejected",  # learned steps refused by the guard rails (g2 used)
    "nonfinite_step",  # non-finite steps or states refused (last good state kept)
    "nonfinite_cov",  # covariances that could not be sanitised (last good kept)
    "hf_rejected",  # HF states refused for their covariance (non-finite, negative)
    "hf_resets",  # HF states too far (d² > hf_reset_d2): taken, not fused
    "gyro_gated",  # gyro measurements gated out
    "bias_gated",  # bias-window measurements gated out
    "bias_updates",  # bias-window measurements fused
)


class OnlineEstimator:
    """Recursive filter over wheel samples; see the module docstring."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        ic = cfg.inference
        # max_step_s as in training: a longer wheel gap is not one step (the ring restarts).
        self.stream = FeatureStream(
            cfg.robot, cfg.model.context_len, cfg.model.max_step_s, cfg.model.imu_age
        )
        self.model = None
        self.model_version = 0
        self._predict: Predict | None = None
        self._out_scale: np.ndarray | None = None
        self._t: int | None = None  # newest step's stamp
        self._u: np.ndarray | None = None  # newest step's input
        self._x = np.zeros(N_STATE)  # filter state at the newest step
        self._P = self._initial_cov()
        self._hf_t: int | None = None  # stamp of the newest HF state fused
        # Consecutive fused (HF) states are not independent measurements (each holds all the
        # data before it), so after many updates P says far less than the error the newest HF
        # state itself carries (seen: coverage 0.47 in a denial's first second). That error
        # is kept apart: the last fused state's R, propagated with F, published as P + _P_hf.
        self._P_hf = np.zeros((6, 6))
        # The last fused state's velocity covariance [2, 2] (ẋ, ẏ): a floor under the published
        # one (inference.hf_velocity_floor); None before the first HF state.
        self._R_vel: np.ndarray | None = None
        # A shadow of the physics fallback, run on the same inputs and re-anchored on the same HF
        # states: the estimate this service would publish with no model, for comparison.
        self._x_phys = np.zeros(6)
        self._steps: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._q_phys = np.asarray(ic.physics_process_std, dtype=float) ** 2
        self._hf_R = np.diag(np.asarray(ic.hf_default_std, dtype=float) ** 2)
        names = ("x", "y", "theta", "xdot", "ydot", "thetadot")
        self._hf_rows = [names.index(n) for n in ic.hf_update_states]
        self._H_hf = _H_HF[self._hf_rows]
        imu = cfg.ukf.sensors.get("imu")
        gstd = 0.02 if imu is None else float(imu.noise_std[RL_COMPONENTS.index("vyaw")])
        self._gyro_var = float(gstd**2)
        # Stream time of the wheels (its newest is ``_t``) and of the IMU.
        self._wheel_clock = StreamClock.from_config(cfg)
        self._imu_clock = StreamClock.from_config(cfg)
        # Recent gyro samples (stamp, yaw rate): the newest one stamped ≤ the newest step is
        # fused at the next prediction (later ones are future data for that step).
        self._gyro: collections.deque[tuple[int, float]] = collections.deque(maxlen=64)
        self._gyro_used = -1  # stamp of the gyro sample fused last
        # Distance travelled since the HF odometry's origin: its drift grows with it.
        self._odo = Odometer()
        self._bias_win: HeadingWindowBias | None = None
        if ic.gyro_bias and ic.gyro_bias_window_s > 0:
            self._bias_win = HeadingWindowBias(
                ic.gyro_bias_window_s,
                ic.gyro_bias_rw,
                gstd,
                cfg.model.imu_max_age_s,
                ic.reanchor_max_age_s + 1.0,
            )
        # The HF updates leave the bias alone once the window measures it (before its first
        # measurement — a fresh start, a frame jump — they are all there is).
        self._bias_measured = False

    def _initial_cov(self) -> np.ndarray:
        ic = self.cfg.inference
        d = np.array([*ic.initial_std, ic.gyro_bias_init_std if ic.gyro_bias else 0.0]) ** 2
        return np.diag(np.maximum(d, 1e-12))

    def set_model(self, model, version: int, predict: Predict | None = None) -> None:
        """Swap the model (between two steps: the caller serialises calls). ``predict``: how to
        run it (default: an MFR-PINP model — torch or numpy — through the numpy serving
        forward, :func:`~mfrpinp.core.predictors.mfrpinp_predictor`; building it is the costly
        part of a swap, so a service builds it before taking the lock and passes it here)."""
        self.model, self.model_version = model, int(version)
        scale = getattr(model, "out_scale", None)
        if scale is not None and hasattr(scale, "detach"):  # a torch buffer
            scale = scale.detach().cpu().numpy()
        self._out_scale = None if scale is None else np.array(scale, dtype=np.float64)
        self._predict = predict if predict is not None else mfrpinp_predictor(model)

    @property
    def gyro_bias(self) -> float:
        return float(self._x[6])

    @property
    def state(self) -> np.ndarray:
        """The filter state at the newest step ``[7]`` (a copy): ``x, y`` [m], ``θ`` [rad],
        ``ẋ, ẏ`` [m/s], ``θ̇`` [rad/s] and the gyro's yaw-rate bias ``b`` [rad/s]."""
        return self._x.copy()

    @property
    def stamp_ns(self) -> int | None:
        """Stamp [ns] of the newest step; None before the first wheel sample (or a restart)."""
        return self._t

    @property
    def out_scale(self) -> np.ndarray | None:
        """The model's correction unit ``[6]`` the guard rails judge a learned step by (a copy;
        None without a model, or a model that has none)."""
        return None if self._out_scale is None else self._out_scale.copy()

    def on_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        """An IMU sample (body-frame gyro [3] rad/s, specific force [3] m/s²): model input and,
        with ``fuse_gyro``, a yaw-rate measurement (fused at the next step)."""
        gyro, accel = np.asarray(gyro, dtype=float), np.asarray(accel, dtype=float)
        tick = self._imu_clock.observe(int(t_ns))
        if tick is Tick.STALE:  # what follows would ignore it too: drop it once, counted
            self.counters["stale_imu"] += 1
            return
        if tick is Tick.RESTART:
            self.stream.reset(imu=True)  # the IMU's clock restarted
            self._gyro.clear()
            self._gyro_used = -1
            if self._bias_win is not None:
                self._bias_win.reset()
            self.counters["imu_clock_resets"] += 1
        if self._bias_win is not None:
            self._bias_win.add_gyro(int(t_ns), float(gyro[2]))
        if np.isfinite(gyro[2]) and (not self._gyro or int(t_ns) > self._gyro[-1][0]):
            self._gyro.append((int(t_ns), float(gyro[2])))
        # The model sees the de-biased yaw rate (the bias is a filter state, held in a denial).
        gz = float(gyro[2]) - (self.gyro_bias if self.cfg.inference.gyro_bias else 0.0)
        self.stream.push_imu(int(t_ns), gz, accel[:2])

    def _clock_reset(self) -> None:
        """The wheel source restarted (stamps jumped back by more than ``clock_reset_s``):
        start a fresh recursion; the next HF state defines the frame again. The model stays."""
        self.stream.reset()
        self._t, self._u, self._hf_t = None, None, None
        self._steps.clear()
        self._x, self._P = np.zeros(N_STATE), self._initial_cov()
        self._P_hf = np.zeros((6, 6))
        self._R_vel = None
        self._gyro.clear()
        self._gyro_used = -1
        self._odo.reset()
        if self._bias_win is not None:
            self._bias_win.reset()
        self._bias_measured = False
        self.counters["clock_resets"] += 1

    def _fuse_gyro(self) -> None:
        """Fuse the newest gyro sample stamped ≤ the newest step (once), if fresh enough."""
        ic = self.cfg.inference
        if not ic.fuse_gyro or not self._gyro or self._t is None:
            return
        # The newest sample stamped ≤ the newest step (stamps increase along the deque).
        for g in reversed(self._gyro):
            if g[0] <= self._t:
                break
        else:
            return
        ts, gz = g
        too_old = self._t - ts > self.cfg.model.imu_max_age_s * NS
        if ts <= self._gyro_used or ts > self._t or too_old:
            return
        self._gyro_used = ts
        h = _H_GYRO if ic.gyro_bias else _H_GYRO_NO_BIAS
        x, P, d2 = kalman_update_scalar(self._x, self._P, gz, h, self._gyro_var)
        if d2 > ic.gyro_gate_d2 or not np.all(np.isfinite(x)):
            self.counters["gyro_gated"] += 1
            return
        self._set(x, P, predict_follows=True)

    def _fuse_bias(self, t_ns: int, theta: float, theta_var: float) -> None:
        """Fuse the windowed bias measurement due at this HF state, if any (gated)."""
        assert self._bias_win is not None
        m = self._bias_win.add_hf(t_ns, theta, theta_var)
        if m is None:
            return
        x, P, d2 = kalman_update_scalar(self._x, self._P, m[0], _H_BIAS, m[1])
        if d2 > self.cfg.inference.gyro_gate_d2 or not np.all(np.isfinite(x)):
            self.counters["bias_gated"] += 1
            return
        self.counters["bias_updates"] += 1
        self._set(x, P)
        self._bias_measured = True

    def _set(self, x: np.ndarray, P: np.ndarray, predict_follows: bool = False) -> None:
        """Adopt a new filter state if it is finite (else keep the last good one).

        ``predict_follows``: the caller is the gyro update that every step runs just before
        its predict, whose ``_set`` sanitizes P (PSD, bounded) before anything is published;
        here P (symmetric, from the Joseph form) is only checked to be finite, which saves
        the step one eigenvalue check."""
        if predict_follows:
            if not math.isfinite(float(P.sum())):
                self.counters["nonfinite_cov"] += 1
                return
        else:
            try:
                P = sanitize(P)
            except ValueError:
                self.counters["nonfinite_cov"] += 1
                return
        if not np.all(np.isfinite(x)):
            self.counters["nonfinite_step"] += 1
            return
        if not self.cfg.inference.gyro_bias:
            x[6], P[6, :], P[:, 6] = 0.0, 0.0, 0.0
            P[6, 6] = 1e-12
        self._x, self._P = x, P

    def _taken(self, state: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The filter state ``[7]`` and covariance ``[7, 7]`` that take an HF ``state`` ``[6]``
        as it is (its covariance ``R`` ``[6, 6]``, no cross terms), keeping the bias and its
        variance: a new frame, not a measurement."""
        x = np.concatenate([state, self._x[6:]])
        P = self._P.copy()
        P[:6, :] = 0.0
        P[:, :6] = 0.0
        P[:6, :6] = R
        return x, P

    def on_hf(
        self,
        t_ns: int,
        state: np.ndarray,
        cov: np.ndarray | None = None,
        distance_m: float | None = None,
    ) -> None:
        """A high-fidelity (fused) state ``[6]`` with its covariance ``[6, 6]`` (None: the
        configured ``hf_default_std``): fused at the newest step by a Kalman update.
        ``distance_m``: the HF odometry's distance travelled since its origin [m], when it says
        (sets this estimator's odometer, from which the published drift grows)."""
        state = np.asarray(state, dtype=float)
        if distance_m is not None and math.isfinite(distance_m) and distance_m >= 0:
            self._odo.reset(distance_m)
        R = self._hf_R if cov is None else np.asarray(cov, dtype=float).reshape(6, 6)
        if not self.cfg.inference.reanchor or not np.all(np.isfinite(state)):
            return
        if not np.all(np.isfinite(R)) or np.any(np.diag(R) < 0):
            self.counters["hf_rejected"] += 1
            return
        R = 0.5 * (R + R.T) + np.eye(6) * 1e-12
        if self._t is None:
            # First HF state: it defines the frame we estimate in.
            self._set(*self._taken(state, R))
            self._x_phys = state.copy()
            return
        t_ns = int(t_ns)
        age = self._t - t_ns
        if age < 0 or age > self.cfg.inference.reanchor_max_age_s * NS:
            return
        # Input in force at t_ns: that of the last step stamped ≤ t_ns.
        before = [u for t, u in self._steps if t <= t_ns]
        if not before:
            return
        x, cur, u = state, t_ns, before[-1]
        for t, u_next in self._steps:
            if t <= t_ns:
                continue
            # g2, not g1: g1 would overwrite the HF velocities with the wheel kinematics,
            # which skid-steer slip makes wrong (seen: one-step yaw-rate error 0.25 rad/s).
            x = np.asarray(g2(x, u, (t - cur) / NS, self.cfg.robot), dtype=float)
            cur, u = t, u_next
        if not np.all(np.isfinite(x)):
            return
        cov_th = R[2, 2]
        R = R + np.diag(self._q_phys) * (age / NS)
        rows = self._hf_rows
        ang = tuple(j for j, r in enumerate(rows) if r == 2)
        xf, Pf, d2 = kalman_update(
            self._x, self._P, x[rows], self._H_hf, R[np.ix_(rows, rows)],
            angle_rows=ang, frozen=(6,) if self._bias_measured else (),
        )  # fmt: skip
        reset = self._hf_t is None or d2 > self.cfg.inference.hf_reset_d2
        if reset:
            # The first HF state defines the frame; a far one means we diverged: take it.
            xf, Pf = self._taken(x, R)
            if self._hf_t is not None:
                self.counters["hf_resets"] += 1
        self._set(xf, Pf)
        # The fused state's own error stays in the estimate (the filter cannot see it): it is
        # published on top of P and propagated with it (see _P_hf).
        self._P_hf = np.zeros((6, 6))
        self._P_hf[np.ix_(rows, rows)] = R[np.ix_(rows, rows)]
        if 3 in rows and 4 in rows:
            self._R_vel = R[3:5, 3:5].copy()
        self._hf_t = t_ns if self._hf_t is None else max(self._hf_t, t_ns)
        self._x_phys = x.copy()
        # The ring may have just been reset by bad input: then the next push uses _x.
        with contextlib.suppress(RuntimeError):
            self.stream.replace_anchor(self._x[:6])
        self.counters["reanchors"] += 1
        if self._bias_win is not None:
            if reset:  # the HF frame may have moved: no heading baseline across it
                self._bias_win.reset()
                self._bias_measured = False
            self._fuse_bias(t_ns, float(state[2]), float(cov_th))

    def on_wheels(self, t_ns: int, omega: np.ndarray) -> StepEstimate | None:
        """The estimate for ``t_ns``; None for the very first sample (nothing to step from)."""
        omega = np.asarray(omega, dtype=float).reshape(2)
        t_ns = int(t_ns)
        out: StepEstimate | None = None
        tick = self._wheel_clock.observe(t_ns)
        if tick is Tick.RESTART:
            self._clock_reset()
        elif tick is Tick.STALE:  # stale or duplicated stamp: the recursion only moves forward
            self.counters["stale_wheels"] += 1
            return None
        if self._t is not None and (t_ns - self._t) > self.cfg.inference.max_gap_s * NS:
            self.stream.reset()
            self.counters["restarts"] += 1
            # Nothing is known of the gap: the state is held and its uncertainty grows.
            gap = (t_ns - self._t) / NS
            self._set(self._x.copy(), self._P + np.diag([*self._q_phys, 0.0]) * gap)
        elif self._t is not None:
            self._fuse_gyro()
            out = self._step(t_ns)
        self._t, self._u = t_ns, omega
        self.stream.push(t_ns, omega, self._x[:6])
        self._steps.append((t_ns, omega))
        horizon = t_ns - int(self.cfg.inference.reanchor_max_age_s * NS) - int(NS)
        while self._steps and self._steps[0][0] < horizon:
            self._steps.popleft()
        return out

    def _central_jacobian(self, x6: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """``[6, 6]``: g2's Jacobian w.r.t. the anchor by central differences
        (``inference.jacobian: central``)."""
        robot = self.cfg.robot
        eps = np.array([1e-5, 1e-5, 1e-6, 1e-5, 1e-5, 1e-6])
        return numeric_jacobian(lambda X: g2(X, u, dt, robot), x6, eps)

    def _step(self, t_ns: int) -> StepEstimate | None:
        self.counters["steps"] += 1
        dt = (t_ns - self._t) / NS
        x6 = self._x[:6]
        if self.cfg.inference.jacobian == "analytic":
            # The g2 step and its Jacobian in one pass (one state: floats, no arrays).
            phys_t, J6 = g2_jacobian(x6, self._u, dt, self.cfg.robot)
            phys = np.array(phys_t)
        else:
            phys = np.array(g2_one(x6, self._u, dt, self.cfg.robot))
            J6 = self._central_jacobian(x6, self._u, dt)
        shadow = np.array(g2_one(self._x_phys, self._u, dt, self.cfg.robot))
        if np.all(np.isfinite(shadow)):
            self._x_phys = shadow
        mean, q6, mode = None, None, "physics"
        # Why a step is not the model's is counted: a health consumer can tell "no weights yet"
        # from "the ring keeps restarting" from "the wheel samples are too far apart".
        if self._predict is None:
            self.counters["physics_no_model"] += 1
        elif not self.stream.ready:
            self.counters["physics_filling"] += 1
        elif dt > self.cfg.model.max_step_s:
            self.counters["physics_long_step"] += 1
        else:
            sample = self.stream.sample(t_ns)
            if self.cfg.model.imu_features and sample.tgt_x[0, -1] == 0:
                # No IMU sample fresh enough: the model sees zeros and the flag (counted).
                self.counters["imu_stale"] += 1
            mu, std_inc = self._predict(sample, self.stream.newest_residual_observed())
            kin = np.array(g1_one(x6, self._u, dt, self.cfg.robot))
            phys_i = to_increment_one(phys.tolist(), x6.tolist())
            std = np.abs(std_inc) + 0.0
            if plausible_step(mu, std, phys, kin, x6, self.cfg, self._out_scale):
                mean, mode = mu, "learned"
                s = self.cfg.inference.process_noise_scale * np.asarray(std_inc, dtype=float)
                if not self.cfg.inference.learned_heading:
                    # Heading and yaw rate from the filter's own g2 step (gyro-fused θ̇), the
                    # rest from the model: both as body increments from the same anchor.
                    a6 = x6.tolist()
                    inc = to_increment_one(np.asarray(mu, dtype=float).tolist(), a6)
                    inc[2], inc[5] = phys_i[2], phys_i[5]
                    mean = np.array(from_increment_one(inc, a6))
                    s = s.copy()
                    s[[2, 5]] = np.sqrt(self._q_phys[[2, 5]] * dt)
                q6 = increment_covariance(s, float(x6[2]))
                self.counters["learned"] += 1
            else:
                self.counters["model_rejected"] += 1
        if mean is None:
            if not np.all(np.isfinite(phys)):
                self.counters["nonfinite_step"] += 1
                return None
            mean, q6 = phys, np.diag(self._q_phys * dt)
            self.counters["physics"] += 1
        F = np.eye(N_STATE)
        F[:6, :6] = J6
        Q = np.zeros((N_STATE, N_STATE))
        Q[:6, :6] = q6
        Q[6, 6] = self.cfg.inference.gyro_bias_rw**2 * dt
        x = np.concatenate([mean, self._x[6:]])
        before = self._x
        self._set(x, F @ self._P @ F.T + Q)
        if self._x is before:  # refused as non-finite: nothing to publish
            return None
        self._odo.add(t_ns, self._x)
        F6 = F[:6, :6]
        self._P_hf = F6 @ self._P_hf @ F6.T
        self._P_hf = 0.5 * (self._P_hf + self._P_hf.T)
        P6 = self._P[:6, :6] + self._P_hf
        anchor = np.diag(self._P_hf).copy()
        if self._R_vel is not None and self.cfg.inference.hf_velocity_floor:
            P6 = velocity_floor(P6, self._R_vel)
            anchor[3:5] = np.maximum(anchor[3:5], np.diag(self._R_vel))
        return StepEstimate(
            t_ns,
            self._x[:6].copy(),
            np.sqrt(np.diag(P6)),
            mode,
            self.model_version,
            self._t,
            self._x_phys.copy(),
            P6,
            None if self._hf_t is None else (t_ns - self._hf_t) / NS,
            float(self._x[6]),
            drift_std(self._odo.distance_m, self.cfg),
            np.sqrt(np.maximum(anchor, 0.0)),
        )
