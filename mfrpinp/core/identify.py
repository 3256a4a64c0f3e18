"""System identification of the physics priors' robot parameters from a log (``mfrpinp identify``).

Fits the effective wheel radius ``r_w`` [m] and track width ``L`` [m] (g1, and g2's rim speeds),
and g2's traction gain ``C_t`` [N·s/m], lateral slip gain ``C_α`` [N·s/m] and yaw inertia
``I_z`` [kg·m²] to a log's fused (high-fidelity) states by nonlinear least squares. The mass is
given (``RobotParams.m``): with forces linear in the gains, only ``C/m`` and ``C/I_z`` are
observable from motion, so one scale has to be known.

Method:

1. **Kinematic start.** Linear least squares of the fused body speed ``u = r_w (ω_R+ω_L)/2`` and
   yaw rate ``θ̇ = (r_w/L)(ω_R−ω_L)`` on every wheel stamp: ``r_w`` and ``r_w/L``. (g2 settles to
   exactly these kinematics at constant wheel speeds, so they are g2's steady state too.)
2. **Dynamic fit.** Levenberg–Marquardt on the five parameters (log-parametrised, so positive):
   from the fused state at the start of each window of ``horizon_s``, g2 is rolled out through
   the recorded wheel inputs (``u_k`` held over ``[t_k, t_{k+1})``, as the feature builder does),
   and the residuals are the rolled-out inertial velocities ``[ẋ, ẏ, θ̇]`` minus the fused ones at
   every step, each divided by that component's RMS over the log (so the three are balanced).
   Windows start every ``stride`` wheel samples and never contain a step longer than
   ``max_step_s``.
3. **Uncertainty.** ``cov = σ̂² (JᵀJ)⁻¹ · n_h`` at the optimum (Gauss–Newton), ``σ̂² = SSR/(n−p)``;
   the factor ``n_h`` (steps per window) accounts for the residuals of one window being strongly
   correlated (one independent residual per window, a conservative choice). Reported as 1-σ of
   each parameter (delta method from the log parametrisation).

Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from mfrpinp.config import RobotParams
from mfrpinp.core.features import align_states
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.physics import body_velocity, g2
from mfrpinp.core.units import NS
from mfrpinp.errors import MfrpinpError

PARAMS = ("r_w", "L", "C_t", "C_alpha", "I_z")


class IdentifyError(MfrpinpError):
    """The log cannot identify the parameters (too short, no motion, no fused states)."""


@dataclass
class IdentifyResult:
    """Fitted parameters with 1-σ uncertainties, and the fit quality before/after."""

    params: dict[str, float]
    std: dict[str, float]
    mass: float
    initial: dict[str, float]
    rms_before: float  # normalised velocity residual RMS with the initial parameters
    rms_after: float
    n_windows: int
    n_residuals: int
    horizon_steps: int
    iterations: int
    notes: list[str] = field(default_factory=list)

    def robot(self, base: RobotParams) -> RobotParams:
        """``base`` with the fitted parameters."""
        return base.model_copy(update=dict(self.params))

    def as_dict(self) -> dict[str, Any]:
        return {
            "params": self.params,
            "std": self.std,
            "mass": self.mass,
            "initial": self.initial,
            "rms_before": self.rms_before,
            "rms_after": self.rms_after,
            "n_windows": self.n_windows,
            "n_residuals": self.n_residuals,
            "horizon_steps": self.horizon_steps,
            "iterations": self.iterations,
            "notes": self.notes,
        }

    def yaml_snippet(self) -> str:
        """A config snippet (the ``robot`` section) to merge with ``--config``."""
        lines = [
            "# Robot parameters identified by `mfrpinp identify` (1-sigma in the comments).",
            "robot:",
            f"  m: {self.mass:.6g}  # given, not fitted",
        ]
        for k in PARAMS:
            lines.append(f"  {k}: {self.params[k]:.6g}  # +- {self.std[k]:.2g}")
        return "\n".join(lines) + "\n"


def _kinematic_start(omega: np.ndarray, ub: np.ndarray, r: np.ndarray) -> tuple[float, float]:
    """``(r_w, L)`` from linear least squares of body speed and yaw rate on the wheel speeds."""
    s = (omega[:, 1] + omega[:, 0]) / 2.0
    d = omega[:, 1] - omega[:, 0]
    ss, dd = float(s @ s), float(d @ d)
    if ss < 1e-9 or dd < 1e-9:
        raise IdentifyError("the log has no driving or no turning: r_w and L are unobservable")
    r_w = float(s @ ub) / ss
    k = float(d @ r) / dd  # r_w / L
    if r_w <= 0 or k <= 0:
        raise IdentifyError(
            f"kinematic fit gave r_w={r_w:.3g}, r_w/L={k:.3g}: the wheel signs do not match the "
            "fused motion (left/right swapped?)"
        )
    return r_w, r_w / k


def identify(
    wheel_ns: np.ndarray,
    omega: np.ndarray,
    fused_ns: np.ndarray,
    fused_state: np.ndarray,
    robot: RobotParams,
    horizon_s: float = 1.0,
    stride: int = 5,
    max_step_s: float = 0.5,
    max_age_s: float = 0.1,
    max_iterations: int = 30,
    fit_to: Literal["velocity", "pose", "both"] = "both",
) -> IdentifyResult:
    """Fit ``r_w, L, C_t, C_α, I_z`` (mass ``robot.m`` given) to fused states; see module doc.

    Args:
        wheel_ns: ``[K]`` int64 strictly increasing encoder stamps.
        omega: ``[K, 2]`` measured ``[ω_L, ω_R]`` [rad/s].
        fused_ns / fused_state: ``[M]`` stamps and ``[M, 6]`` fused inertial states.
        robot: initial values (and the mass, which is kept).
        horizon_s: length of each g2 rollout window [s].
        stride: wheel samples between window starts.
        max_step_s: a window may not contain a longer wheel step.
        max_age_s: a fused state older than this before a wheel stamp is not used there.
        fit_to: residuals on the rolled-out velocities, on the poses relative to each window's
            start, or on both (default: the UKF's fused velocities follow the wheel kinematics
            it fuses, which biases a velocity-only fit towards stiffer gains; its poses come
            from ICP/VO and do not).

    Raises:
        IdentifyError: too little usable data, or no motion.
    """
    wheel_ns = np.asarray(wheel_ns, dtype=np.int64)
    omega = np.asarray(omega, dtype=np.float64)
    x, ok = align_states(wheel_ns, fused_ns, fused_state, max_age_s)
    ok &= np.all(np.isfinite(omega), axis=1)
    dt = np.diff(wheel_ns).astype(np.float64) / NS
    if ok.sum() < 20:
        raise IdentifyError(f"only {int(ok.sum())} wheel samples have a fused state; need >= 20")
    ub, _ = body_velocity(x[ok])
    r_w0, L0 = _kinematic_start(omega[ok], ub, x[ok][:, 5])
    initial = {"r_w": r_w0, "L": L0, "C_t": robot.C_t, "C_alpha": robot.C_alpha, "I_z": robot.I_z}

    med = float(np.median(dt)) if dt.size else 0.0
    H = max(1, int(round(horizon_s / med))) if med > 0 else 1
    K = wheel_ns.shape[0]
    good_step = np.zeros(K, dtype=bool)  # step j → j+1 usable
    good_step[:-1] = (dt <= max_step_s) & ok[:-1] & ok[1:]
    starts = []
    for j in range(0, K - H, max(1, int(stride))):
        if good_step[j : j + H].all():
            starts.append(j)
    starts_a = np.asarray(starts, dtype=np.int64)
    if starts_a.size < 5:
        raise IdentifyError(
            f"only {starts_a.size} usable {horizon_s:g} s windows (need >= 5): the log is too "
            "short or its fused states too sparse"
        )
    # Is there any excitation? Standing still identifies nothing.
    if float(np.max(np.abs(omega[ok]))) < 1e-3:
        raise IdentifyError("the robot never moves in this log")
    cols = {"velocity": [3, 4, 5], "pose": [0, 1, 2], "both": [0, 1, 2, 3, 4, 5]}[fit_to]
    x0 = x[starts_a]

    def observe(states: np.ndarray) -> np.ndarray:
        # Poses relative to the window's start (θ wrapped), velocities as they are.
        o = states.copy()
        o[:, :2] -= x0[:, :2]
        o[:, 2] = wrap_angle(o[:, 2] - x0[:, 2])
        return o[:, cols]

    targets = np.stack([observe(x[starts_a + h + 1]) for h in range(H)], axis=1)  # [W, H, C]
    scale = np.maximum(np.sqrt(np.mean(targets**2, axis=(0, 1))), 1e-3)

    def residuals(logp: np.ndarray) -> np.ndarray:
        p = dict(zip(PARAMS, np.exp(logp).tolist(), strict=True))
        rp = robot.model_copy(update=p)
        s = x[starts_a].copy()
        out = np.empty((starts_a.size, H, len(cols)))
        # A trial parameter set (a long LM step) may make g2 blow up: that is simply a very bad
        # fit, not an error, so overflow is silenced and such residuals are capped.
        with np.errstate(all="ignore"):
            for h in range(H):
                j = starts_a + h
                s = g2(s, omega[j], dt[j], rp)
                out[:, h] = observe(s)
            res = ((out - targets) / scale).reshape(-1)
        return np.clip(np.where(np.isfinite(res), res, 1e3), -1e3, 1e3)

    theta = np.log([initial[k] for k in PARAMS])
    r = residuals(theta)
    # RMS over every scaled residual entry (the fit cost's scale), not an error-norm RMSE
    # (mfrpinp.core.stats.paper_rmse): the residuals are [samples × horizon × channel], flattened.
    rms_before = float(np.sqrt(np.mean(r**2)))
    lam, it = 1e-2, 0
    cost = float(r @ r)
    J = np.empty((r.size, len(PARAMS)))
    for it in range(1, max_iterations + 1):  # noqa: B007 (it is reported)
        eps = 1e-5
        for i in range(len(PARAMS)):
            tp = theta.copy()
            tp[i] += eps
            J[:, i] = (residuals(tp) - r) / eps
        A, g = J.T @ J, J.T @ r
        improved = False
        for _ in range(10):
            step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            tn = theta + step
            rn = residuals(tn)
            cn = float(rn @ rn)
            if cn < cost:
                theta, r, improved = tn, rn, True
                rel = (cost - cn) / max(cost, 1e-300)
                cost = cn
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or rel < 1e-9 or float(np.max(np.abs(step))) < 1e-7:
            break
    n, p = r.size, len(PARAMS)
    sigma2 = cost / max(n - p, 1)
    notes: list[str] = []
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2 * H
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
        notes.append("JᵀJ is singular: some parameter is not excited by this log")
    values = np.exp(theta)
    std = values * np.sqrt(np.clip(np.diag(cov), 0, None))
    for k, v, sd in zip(PARAMS, values, std, strict=True):
        if not math.isfinite(sd) or sd > 0.5 * v:
            notes.append(f"{k} is poorly determined by this log (1-sigma {sd:.3g} vs {v:.3g})")
    return IdentifyResult(
        params={k: float(v) for k, v in zip(PARAMS, values, strict=True)},
        std={k: float(v) for k, v in zip(PARAMS, std, strict=True)},
        mass=float(robot.m),
        initial={k: float(v) for k, v in initial.items()},
        rms_before=rms_before,
        rms_after=float(np.sqrt(np.mean(r**2))),
        n_windows=int(starts_a.size),
        n_residuals=int(n),
        horizon_steps=int(H),
        iterations=int(it),
        notes=notes,
    )
