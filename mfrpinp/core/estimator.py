"""The online estimator (DESIGN §3 "Estimator semantics"), pure: no bus, no clock.

At each wheel sample ``k+1`` (stamp ``t_{k+1}``) it produces the state estimate for ``t_{k+1}``
from the previous estimate ``x̂_k``, the input ``u_k`` held over ``[t_k, t_{k+1})`` and the
context window of steps ``≤ k`` — built by the shared :class:`FeatureStream`, the same code the
trainer's samples come from. Only data stamped ≤ k enter; ``t_{k+1}`` contributes its time.

* Before a model is set, the estimate is the g2 physics prior, flagged ``physics``, with the
  configured nominal σ.
* With a model, it is the fused MFR-PINP prediction (``learned``) with its σ_raw.
* When a high-fidelity state arrives (stamped ≤ the newest step, at most ``reanchor_max_age_s``
  older), it is propagated with g2 through the inputs recorded since its stamp up to the newest
  step, and replaces that step's anchor: data from the past, so allowed, and robust to however
  late the fused state arrives. Without HF (denied) it runs purely recursively.
* Wheel stamps more than ``rates.clock_reset_s`` behind the newest mean the source restarted
  (a log replayed again, a driver's clock reset): a fresh recursion starts; smaller steps back
  are stale or duplicated samples and are dropped.
* A wheel gap longer than ``max_gap_s`` restarts the context window; one longer than
  ``model.max_step_s`` (the longest step the model was trained on) is stepped with g2 and
  restarts the window too (the same samples the trainer leaves out).
* Guard rails, because a young model inside a recursion can diverge: a learned estimate that is
  non-finite, has σ ≤ 0, strays more than ``max_step_deviation_m`` from the g2 position for
  the same step, or whose velocity / yaw rate differ from the wheel kinematics (g1, which does
  not depend on the anchor, so a diverging recursion cannot vouch for itself) by more than
  ``max_velocity_deviation_m_s`` / ``max_yaw_rate_deviation_rad_s``, or whose velocity
  correction to the g2 step (body frame) exceeds ``max_velocity_correction_scales`` times the
  model's ``out_scale`` (the RMS one-step g2 error it was trained on: healthy recursions stay
  below ~1.2 of it per step, a model gone astray jumps far beyond) is replaced by the g2
  estimate (counted as ``model_rejected``). All of this is :func:`plausible_step`, which the
  evaluation's recursions use too.
  If even that is non-finite, nothing is published for the step and the recursion keeps its
  last good state (``nonfinite_step``). Nothing non-finite ever leaves this class.
"""

from __future__ import annotations

import collections
import contextlib
from dataclasses import dataclass

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.features import FeatureStream, to_increment
from mfrpinp.core.physics import g1, g2

NS = 1_000_000_000


def plausible_step(
    mean: np.ndarray,
    std: np.ndarray,
    phys: np.ndarray,
    kin: np.ndarray,
    anchor: np.ndarray,
    cfg: Config,
    out_scale: np.ndarray | None = None,
) -> bool:
    """The guard rails (module docstring) for one learned step ``mean``/``std`` ``[6]`` from
    ``anchor`` ``[6]``, given the g2 (``phys``) and g1 (``kin``) steps from the same anchor.
    ``out_scale`` ``[6]``: the model's correction unit (None: that check is skipped, e.g. for
    a model without one)."""
    ic = cfg.inference
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
        return False
    ok = (
        np.hypot(*(mean[:2] - phys[:2])) <= ic.max_step_deviation_m
        and np.hypot(*(mean[3:5] - kin[3:5])) <= ic.max_velocity_deviation_m_s
        and abs(mean[5] - kin[5]) <= ic.max_yaw_rate_deviation_rad_s
    )
    if ok and out_scale is not None:
        dv = to_increment(mean, anchor)[3:5] - to_increment(phys, anchor)[3:5]
        ok = bool(np.all(np.abs(dv) <= ic.max_velocity_correction_scales * out_scale[3:5]))
    return bool(ok)


@dataclass(frozen=True)
class StepEstimate:
    stamp_ns: int  # the instant the estimate is for (the new wheel sample's stamp)
    mean: np.ndarray  # [6] inertial [x, y, θ, ẋ, ẏ, θ̇]
    std_raw: np.ndarray  # [6] uncalibrated σ
    mode: str  # "learned" | "physics"
    model_version: int
    from_stamp_ns: int  # newest data stamp used (step k)
    prior: np.ndarray  # [6] the physics fallback's estimate on the same data (shadow g2 run)


class OnlineEstimator:
    """Recursive one-step estimator over wheel samples; see the module docstring."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        # max_step_s as in training: a longer wheel gap is not one step (the ring restarts).
        self.stream = FeatureStream(
            cfg.robot, cfg.model.context_len, cfg.model.max_step_s, cfg.model.imu_age
        )
        self.model = None
        self.model_version = 0
        self._predict = None
        self._out_scale: np.ndarray | None = None
        self._t: int | None = None  # newest step's stamp
        self._u: np.ndarray | None = None  # newest step's input
        self._x = np.zeros(6)  # estimate at the newest step
        # A shadow of the physics fallback, run on the same inputs and re-anchored on the same HF
        # states: the estimate this service would publish with no model, for comparison.
        self._x_phys = np.zeros(6)
        self._steps: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self.counters = {"steps": 0, "learned": 0, "physics": 0, "reanchors": 0, "restarts": 0}
        self._physics_std = np.asarray(cfg.inference.physics_std, dtype=float)
        self._last_imu_t: int | None = None

    def set_model(self, model, version: int) -> None:
        """Swap the model (between two steps: the caller serialises calls)."""
        from mfrpinp.core.model.trainer import predict_states

        model.eval()
        self.model, self.model_version = model, int(version)
        scale = getattr(model, "out_scale", None)
        self._out_scale = None if scale is None else scale.detach().double().numpy().copy()
        self._predict = predict_states

    def on_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        """An IMU sample (body-frame gyro [3] rad/s, specific force [3] m/s²): model input."""
        gyro, accel = np.asarray(gyro, dtype=float), np.asarray(accel, dtype=float)
        last = self._last_imu_t
        restarted = last is not None and t_ns < last - int(self.cfg.rates.clock_reset_s * NS)
        if restarted:
            self.stream.reset(imu=True)  # the IMU's clock restarted
        self._last_imu_t = int(t_ns) if last is None or restarted else max(int(t_ns), last)
        self.stream.push_imu(int(t_ns), float(gyro[2]), accel[:2])

    def _clock_reset(self) -> None:
        """The wheel source restarted (stamps jumped back by more than ``clock_reset_s``):
        start a fresh recursion; the next HF state defines the frame again. The model stays."""
        self.stream.reset()
        self._t, self._u = None, None
        self._steps.clear()
        self.counters["clock_resets"] = self.counters.get("clock_resets", 0) + 1

    def on_hf(self, t_ns: int, state: np.ndarray) -> None:
        """A high-fidelity (fused) state: re-anchor the newest step on it."""
        state = np.asarray(state, dtype=float)
        if not self.cfg.inference.reanchor or not np.all(np.isfinite(state)):
            return
        if self._t is None:
            self._x = state.copy()  # first HF state: it defines the frame we estimate in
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
        self._x = x
        self._x_phys = x.copy()
        # The ring may have just been reset by bad input: then the next push uses _x.
        with contextlib.suppress(RuntimeError):
            self.stream.replace_anchor(self._x)
        self.counters["reanchors"] += 1

    def on_wheels(self, t_ns: int, omega: np.ndarray) -> StepEstimate | None:
        """The estimate for ``t_ns``; None for the very first sample (nothing to step from)."""
        omega = np.asarray(omega, dtype=float).reshape(2)
        t_ns = int(t_ns)
        out: StepEstimate | None = None
        if self._t is not None and t_ns < self._t - int(self.cfg.rates.clock_reset_s * NS):
            self._clock_reset()
        if self._t is not None and t_ns <= self._t:
            return None  # stale or duplicated stamp: the recursion only moves forward
        if self._t is not None and (t_ns - self._t) > self.cfg.inference.max_gap_s * NS:
            self.stream.reset()
            self.counters["restarts"] += 1
        elif self._t is not None:
            out = self._step(t_ns)
            if out is not None:
                self._x = out.mean
        self._t, self._u = t_ns, omega
        self.stream.push(t_ns, omega, self._x)
        self._steps.append((t_ns, omega))
        horizon = t_ns - int(self.cfg.inference.reanchor_max_age_s * NS) - int(NS)
        while self._steps and self._steps[0][0] < horizon:
            self._steps.popleft()
        return out

    def _step(self, t_ns: int) -> StepEstimate | None:
        self.counters["steps"] += 1
        dt = (t_ns - self._t) / NS
        phys = np.asarray(g2(self._x, self._u, dt, self.cfg.robot), dtype=float)
        shadow = np.asarray(g2(self._x_phys, self._u, dt, self.cfg.robot), dtype=float)
        if np.all(np.isfinite(shadow)):
            self._x_phys = shadow
        if self.model is not None and self.stream.ready and dt <= self.cfg.model.max_step_s:
            sample = self.stream.sample(t_ns)
            if self.cfg.model.imu_features and sample.tgt_x[0, -1] == 0:
                # No IMU sample fresh enough: the model sees zeros and the flag (counted).
                self.counters["imu_stale"] = self.counters.get("imu_stale", 0) + 1
            observed = np.array([self.stream.newest_residual_observed()])
            pred = self._predict(self.model, sample, residual_observed=observed)
            mean, std = pred["mu"][0], pred["sigma"][0]
            kin = np.asarray(g1(self._x, self._u, dt, self.cfg.robot), dtype=float)
            if plausible_step(mean, std, phys, kin, self._x, self.cfg, self._out_scale):
                self.counters["learned"] += 1
                return StepEstimate(
                    t_ns, mean, std, "learned", self.model_version, self._t, self._x_phys.copy()
                )
            self.counters["model_rejected"] = self.counters.get("model_rejected", 0) + 1
        if not np.all(np.isfinite(phys)):
            self.counters["nonfinite_step"] = self.counters.get("nonfinite_step", 0) + 1
            return None
        self.counters["physics"] += 1
        # Before any model, _x and the shadow evolve identically: prior == mean.
        return StepEstimate(
            t_ns,
            phys,
            self._physics_std.copy(),
            "physics",
            self.model_version,
            self._t,
            self._x_phys.copy(),
        )
