"""The online estimator (DESIGN §3 "Estimator semantics"), pure: no bus, no clock.

At each wheel sample ``k+1`` (stamp ``t_{k+1}``) it produces the state estimate for ``t_{k+1}``
from the previous estimate ``x̂_k``, the input ``u_k`` held over ``[t_k, t_{k+1})`` and the
context window of steps ``≤ k`` — built by the shared :class:`FeatureStream`, the same code the
trainer's samples come from. Only data stamped ≤ k enter; ``t_{k+1}`` contributes its time.

* Before a model is set, the estimate is the g2 physics prior, flagged ``physics``, with the
  configured nominal σ.
* With a model, it is the fused MFR-PINP prediction (``learned``) with its σ_raw.
* When a fresh high-fidelity state arrives (stamped ≤ the newest step, at most
  ``reanchor_max_age_s`` older), the newest step's anchor is replaced by it (propagated to the
  step's stamp with g1): data from the past, so allowed. Without HF (denied) it runs purely
  recursively on its own estimates.
* A wheel gap longer than ``max_gap_s`` restarts the context window.
* Guard rails, because a young model inside a recursion can diverge: a learned estimate that is
  non-finite, has σ ≤ 0, or strays from the g2 prediction for the same step by more than
  ``max_step_deviation_m`` (position), ``max_velocity_deviation_m_s`` or
  ``max_yaw_rate_deviation_rad_s`` is replaced by the g2 estimate (counted as ``model_rejected``).
  If even that is non-finite, nothing is published for the step and the recursion keeps its
  last good state (``nonfinite_step``). Nothing non-finite ever leaves this class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.features import FeatureStream
from mfrpinp.core.physics import g1, g2

NS = 1_000_000_000


@dataclass(frozen=True)
class StepEstimate:
    stamp_ns: int  # the instant the estimate is for (the new wheel sample's stamp)
    mean: np.ndarray  # [6] inertial [x, y, θ, ẋ, ẏ, θ̇]
    std_raw: np.ndarray  # [6] uncalibrated σ
    mode: str  # "learned" | "physics"
    model_version: int
    from_stamp_ns: int  # newest data stamp used (step k)
    prior: np.ndarray  # [6] the g2 prediction from the same anchor and input


class OnlineEstimator:
    """Recursive one-step estimator over wheel samples; see the module docstring."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.stream = FeatureStream(cfg.robot, cfg.model.context_len)
        self.model = None
        self.model_version = 0
        self._predict = None
        self._t: int | None = None  # newest step's stamp
        self._u: np.ndarray | None = None  # newest step's input
        self._x = np.zeros(6)  # estimate at the newest step
        self._hf: tuple[int, np.ndarray] | None = None
        self.counters = {"steps": 0, "learned": 0, "physics": 0, "reanchors": 0, "restarts": 0}
        self._physics_std = np.asarray(cfg.inference.physics_std, dtype=float)

    def set_model(self, model, version: int) -> None:
        """Swap the model (between two steps: the caller serialises calls)."""
        from mfrpinp.core.model.trainer import predict_states

        model.eval()
        self.model, self.model_version = model, int(version)
        self._predict = predict_states

    def on_hf(self, t_ns: int, state: np.ndarray) -> None:
        """A high-fidelity (fused) state: re-anchor the newest step if it is fresh."""
        state = np.asarray(state, dtype=float)
        if not self.cfg.inference.reanchor or not np.all(np.isfinite(state)):
            return
        if self._t is None:
            self._x = state.copy()  # first HF state: it defines the frame we estimate in
            return
        age = self._t - int(t_ns)
        if age < 0 or age > self.cfg.inference.reanchor_max_age_s * NS:
            return
        anchor = g1(state, self._u, age / NS, self.cfg.robot) if age > 0 else state
        self._x = np.asarray(anchor, dtype=float)
        if self.stream._t:  # noqa: SLF001 - the ring is ours to re-anchor
            self.stream.replace_anchor(self._x)
        self.counters["reanchors"] += 1

    def on_wheels(self, t_ns: int, omega: np.ndarray) -> StepEstimate | None:
        """The estimate for ``t_ns``; None for the very first sample (nothing to step from)."""
        omega = np.asarray(omega, dtype=float).reshape(2)
        t_ns = int(t_ns)
        out: StepEstimate | None = None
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
        return out

    def _plausible(self, mean: np.ndarray, phys: np.ndarray) -> bool:
        """The learned step stays within the configured distance of the g2 step."""
        ic = self.cfg.inference
        return bool(
            np.hypot(*(mean[:2] - phys[:2])) <= ic.max_step_deviation_m
            and np.hypot(*(mean[3:5] - phys[3:5])) <= ic.max_velocity_deviation_m_s
            and abs(mean[5] - phys[5]) <= ic.max_yaw_rate_deviation_rad_s
        )

    def _step(self, t_ns: int) -> StepEstimate | None:
        self.counters["steps"] += 1
        dt = (t_ns - self._t) / NS
        phys = np.asarray(g2(self._x, self._u, dt, self.cfg.robot), dtype=float)
        if self.model is not None and self.stream.ready:
            pred = self._predict(self.model, self.stream.sample(t_ns))
            mean, std = pred["mu"][0], pred["sigma"][0]
            ok = bool(np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0))
            if ok and self._plausible(mean, phys):
                self.counters["learned"] += 1
                return StepEstimate(t_ns, mean, std, "learned", self.model_version, self._t, phys)
            self.counters["model_rejected"] = self.counters.get("model_rejected", 0) + 1
        if not np.all(np.isfinite(phys)):
            self.counters["nonfinite_step"] = self.counters.get("nonfinite_step", 0) + 1
            return None
        self.counters["physics"] += 1
        return StepEstimate(
            t_ns, phys, self._physics_std.copy(), "physics", self.model_version, self._t, phys
        )
