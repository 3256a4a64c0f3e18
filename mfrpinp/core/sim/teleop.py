"""Teleop-like command generator: piecewise manoeuvres joined by smooth transitions.

A human driving with a joystick holds a manoeuvre for a few seconds (straight, arc, turn in
place, stop) and moves the stick smoothly between them. We draw a sequence of such manoeuvres,
blend consecutive targets with a C¹ smoothstep over ``TeleopConfig.transition_s``, and map the
body twist ``(v, ω)`` to wheel-speed commands with the inverse g1 kinematics of the *nominal*
robot — what a real teleop node does, not knowing the true plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mfrpinp.config import RobotParams, TeleopConfig

# Mix of the moving manoeuvres (a stop has its own configured probability). Arcs dominate,
# as in real driving; turns in place excite the yaw dynamics the most.
_MOVING_KINDS = ("straight", "arc", "turn")
_MOVING_WEIGHTS = np.array([0.35, 0.40, 0.25])


@dataclass(frozen=True)
class Manoeuvre:
    """One held joystick command."""

    kind: str  # "straight" | "arc" | "turn" | "stop"
    start_s: float  # [s]
    duration_s: float  # [s]
    v: float  # target forward speed [m/s]
    w: float  # target yaw rate [rad/s]

    def as_dict(self) -> dict[str, float | str]:
        return {
            "kind": self.kind,
            "start_s": self.start_s,
            "duration_s": self.duration_s,
            "v": self.v,
            "w": self.w,
        }


def plan_manoeuvres(
    duration_s: float, cfg: TeleopConfig, rng: np.random.Generator
) -> list[Manoeuvre]:
    """Manoeuvres covering ``[0, duration_s)``, each within the teleop limits.

    Durations are gamma distributed (shape 4) with mean ``cfg.mean_segment_s`` — less erratic
    than exponential — and never shorter than one transition, so every blend completes.
    """
    weights = np.concatenate([[cfg.stop_probability], (1 - cfg.stop_probability) * _MOVING_WEIGHTS])
    weights = weights / weights.sum()
    kinds = ("stop", *_MOVING_KINDS)
    out: list[Manoeuvre] = []
    t = 0.0
    while t < duration_s:
        # A fixed number of draws per manoeuvre keeps the stream aligned whatever kind comes up.
        kind = kinds[int(rng.choice(len(kinds), p=weights))]
        dur = max(float(rng.gamma(4.0, cfg.mean_segment_s / 4.0)), cfg.transition_s)
        a, b, reverse, turn_sign = rng.random(4).tolist()
        sign_v = -1.0 if reverse < cfg.reverse_probability else 1.0
        sign_w = -1.0 if turn_sign < 0.5 else 1.0
        if kind == "straight":
            v, w = sign_v * cfg.max_linear_m_s * (0.3 + 0.7 * a), 0.0
        elif kind == "arc":
            v = sign_v * cfg.max_linear_m_s * (0.2 + 0.7 * a)
            w = sign_w * cfg.max_angular_rad_s * (0.2 + 0.8 * b)
        elif kind == "turn":
            v, w = 0.0, sign_w * cfg.max_angular_rad_s * (0.4 + 0.6 * b)
        else:
            v, w = 0.0, 0.0
        out.append(Manoeuvre(kind, t, dur, v, w))
        t += dur
    return out


def twist_commands(t: np.ndarray, manoeuvres: list[Manoeuvre], transition_s: float) -> np.ndarray:
    """Commanded body twist ``[N, 2] = [v (m/s), ω (rad/s)]`` at times ``t`` ``[N]`` (s).

    Inside manoeuvre ``i`` the command moves from target ``i−1`` (rest before the first) to
    target ``i`` along ``3a² − 2a³``, ``a = (t − start)/T``, ``T = min(transition, duration)``:
    continuous with a continuous derivative, and always a convex blend of two targets, so the
    limits hold throughout.
    """
    starts = np.array([m.start_s for m in manoeuvres])
    targets = np.array([[m.v, m.w] for m in manoeuvres])
    prev = np.vstack([np.zeros((1, 2)), targets[:-1]])
    blend = np.array([min(transition_s, m.duration_s) for m in manoeuvres])
    i = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(manoeuvres) - 1)
    a = np.clip((t - starts[i]) / blend[i], 0.0, 1.0)
    a = (a * a * (3.0 - 2.0 * a))[:, None]
    return prev[i] + (targets[i] - prev[i]) * a


def wheel_commands(twist: np.ndarray, robot: RobotParams, max_wheel_rad_s: float) -> np.ndarray:
    """Inverse g1: wheel commands ``[N, 2] = [ω_L, ω_R]`` rad/s from ``twist`` ``[N, 2]``.

    ``ω_{R,L} = (v ± ω L/2) / r_w`` (right faster ⇒ positive yaw). Where a wheel would exceed
    the motor limit both are scaled down together, which keeps the commanded curvature.
    """
    v, w = twist[:, 0], twist[:, 1]
    half = 0.5 * robot.L * w
    wheels = np.stack([(v - half) / robot.r_w, (v + half) / robot.r_w], axis=-1)
    scale = np.maximum(1.0, np.abs(wheels).max(axis=-1) / max_wheel_rad_s)
    return wheels / scale[:, None]
