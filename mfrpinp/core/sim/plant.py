"""The simulator's *true* robot: a skid-steer rigid body deliberately richer than the g2 prior.

What it has that g2 lacks (DESIGN §5), so that the residual model has something real to learn:

- **saturating tyre forces**: each side's traction is ``μ C/2 s_sat tanh(slip / s_sat)`` instead
  of g2's linear ``C/2 slip`` (identical for small slip, capped for large slip);
- **terrain friction** ``μ(t)`` that changes by segment (``PlantConfig.terrain``, cycled);
- **first-order motor lag** from commanded to actual wheel speed, plus a wheel-speed limit;
- **wheel slip**: the wheels turn at the motor speed whatever the ground does, so encoders (which
  see the wheel) and the body (which sees the ground) disagree;
- **external pushes**: a Poisson process of half-sine force pulses with a random direction and
  lever arm (hence also a yaw moment).

Conventions are those of :mod:`mfrpinp.core.physics`: body velocity ``(u forward, v left)``,
yaw rate ``r`` positive counter-clockwise, right wheel faster ⇒ ``r > 0``; wheel inputs are
ordered ``[ω_L, ω_R]``. The rigid-body coupling terms are the same as g2's
(``u̇ = F_x/m + v r``, ``v̇ = F_y/m − u r``, ``ṙ = M_z/I_z``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mfrpinp.config import PlantConfig, RobotParams, TerrainSegment
from mfrpinp.core.geometry import wrap_angle


@dataclass(frozen=True)
class TrueParams:
    """Physical parameters of the true plant (SI units), derived from the nominal robot."""

    m: float  # mass [kg]
    I_z: float  # yaw inertia [kg m^2]
    r_w: float  # wheel radius [m]
    L: float  # track width [m]
    C_t: float  # longitudinal traction gain, both sides together [N s/m]
    C_alpha: float  # lateral slip gain [N s/m]
    slip_saturation_m_s: float  # slip speed scale of the tanh law [m/s]
    motor_time_constant_s: float  # first-order wheel lag [s]
    max_wheel_speed_rad_s: float  # motor speed limit [rad/s]

    @classmethod
    def from_config(cls, robot: RobotParams, plant: PlantConfig) -> TrueParams:
        # Geometry (r_w, L) is taken as known exactly; the mismatch the learner must discover is
        # in the dynamics: mass/inertia, grip, saturation, lag.
        return cls(
            m=robot.m * plant.param_scale,
            I_z=robot.I_z * plant.param_scale * plant.yaw_inertia_scale,
            r_w=robot.r_w,
            L=robot.L,
            C_t=robot.C_t * plant.traction_scale,
            C_alpha=robot.C_alpha * plant.lateral_scale,
            slip_saturation_m_s=plant.slip_saturation_m_s,
            motor_time_constant_s=plant.motor_time_constant_s,
            max_wheel_speed_rad_s=plant.max_wheel_speed_rad_s,
        )


def terrain_friction(t: np.ndarray, terrain: Sequence[TerrainSegment]) -> np.ndarray:
    """Friction multiplier ``[N]`` at times ``t`` ``[N]`` (s), the segments cycled end to end.

    The change at a boundary is a step: the robot drives from one surface onto another.
    """
    if not terrain:
        return np.ones_like(t, dtype=np.float64)
    durations = np.array([seg.duration_s for seg in terrain], dtype=np.float64)
    frictions = np.array([seg.friction for seg in terrain], dtype=np.float64)
    edges = np.concatenate([[0.0], np.cumsum(durations)])
    phase = np.mod(t, edges[-1])
    idx = np.searchsorted(edges, phase, side="right") - 1
    return frictions[np.clip(idx, 0, len(terrain) - 1)]


@dataclass(frozen=True)
class Push:
    """One external push: a half-sine force pulse applied at a lever arm from the centre."""

    start_s: float  # onset [s]
    duration_s: float  # pulse length [s]
    peak_force_n: float  # peak magnitude [N]
    direction_rad: float  # direction of the force in the inertial frame [rad]
    lever_m: float  # signed perpendicular offset of the point of application [m]

    def as_dict(self) -> dict[str, float]:
        return {
            "start_s": self.start_s,
            "duration_s": self.duration_s,
            "peak_force_n": self.peak_force_n,
            "direction_rad": self.direction_rad,
            "lever_m": self.lever_m,
        }


def draw_pushes(
    duration_s: float, plant: PlantConfig, L: float, rng: np.random.Generator
) -> list[Push]:
    """Poisson arrivals (rate ``plant.push_rate_hz``) of pushes over ``[0, duration_s)``.

    The peak force is uniform in [0.5, 1] × ``push_force_n`` and the lever arm uniform within
    half the track width, so a push both shoves and twists the robot.
    """
    pushes: list[Push] = []
    if plant.push_rate_hz <= 0 or plant.push_force_n <= 0:
        return pushes
    t = 0.0
    while True:
        # Draw all of a push's numbers at once so the stream stays aligned push by push.
        gap, mag, ang, lever = rng.random(4).tolist()
        t += -math.log1p(-gap) / plant.push_rate_hz  # exponential inter-arrival time
        if t >= duration_s:
            return pushes
        pushes.append(
            Push(
                start_s=t,
                duration_s=plant.push_duration_s,
                peak_force_n=plant.push_force_n * (0.5 + 0.5 * mag),
                direction_rad=2.0 * math.pi * ang,
                lever_m=(lever - 0.5) * L,
            )
        )


def push_wrench(t: np.ndarray, pushes: Sequence[Push]) -> np.ndarray:
    """External wrench ``[N, 3] = [F_x, F_y (N, inertial frame), M_z (N m)]`` at times ``t``."""
    out = np.zeros((t.shape[0], 3))
    for p in pushes:
        i0, i1 = np.searchsorted(t, [p.start_s, p.start_s + p.duration_s])
        if i1 <= i0:
            continue
        f = p.peak_force_n * np.sin(math.pi * (t[i0:i1] - p.start_s) / p.duration_s)
        out[i0:i1, 0] += f * math.cos(p.direction_rad)
        out[i0:i1, 1] += f * math.sin(p.direction_rad)
        # Force perpendicular to the lever arm gives the largest moment; taking |F| × lever is
        # the simplest consistent model of "pushed off-centre".
        out[i0:i1, 2] += f * p.lever_m
    return out


@dataclass(frozen=True)
class PlantTrajectory:
    """The true plant sampled on its uniform integration grid (``N`` points, step ``h``)."""

    h: float  # integration step [s]
    t: np.ndarray  # [N] s, t[n] = n h
    pose: np.ndarray  # [N, 3] [x (m), y (m), θ (rad, *unwrapped*, so it interpolates)]
    body_vel: np.ndarray  # [N, 3] [u (m/s), v (m/s), r (rad/s)], body frame
    wheel_speed: np.ndarray  # [N, 2] actual [ω_L, ω_R] rad/s (after motor lag)
    wheel_angle: np.ndarray  # [N, 2] integrated wheel angle [rad] (what encoders count)
    specific_force: np.ndarray  # [N, 2] body-frame non-gravitational force / m [m/s^2]
    friction: np.ndarray  # [N] terrain friction multiplier
    distance: np.ndarray  # [N] path length travelled since t = 0 [m]

    def sample(self, values: np.ndarray, t_query: np.ndarray) -> np.ndarray:
        """Linear interpolation of ``values`` ``[N, k]`` (or ``[N]``) at ``t_query`` ``[M]`` s.

        The grid is uniform, so one index/fraction pair serves every column; queries outside
        the grid hold the end values.
        """
        x = np.asarray(t_query, dtype=np.float64) / self.h
        i = np.clip(np.floor(x).astype(np.int64), 0, self.t.shape[0] - 2)
        f = np.clip(x - i, 0.0, 1.0)
        if values.ndim == 2:
            f = f[:, None]
        return values[i] * (1.0 - f) + values[i + 1] * f

    def inertial_state(self, t_query: np.ndarray) -> np.ndarray:
        """True state ``[M, 6] = [x, y, θ, ẋ, ẏ, θ̇]`` at ``t_query`` ``[M]``, θ wrapped."""
        pose = self.sample(self.pose, t_query)
        vel = self.sample(self.body_vel, t_query)
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        return np.stack(
            [
                pose[:, 0],
                pose[:, 1],
                wrap_angle(pose[:, 2]),
                c * vel[:, 0] - s * vel[:, 1],
                s * vel[:, 0] + c * vel[:, 1],
                vel[:, 2],
            ],
            axis=-1,
        )


def run_plant(
    h: float,
    wheel_cmd: np.ndarray,
    friction: np.ndarray,
    wrench: np.ndarray,
    p: TrueParams,
) -> PlantTrajectory:
    """Integrate the true plant from rest at the origin with semi-implicit Euler.

    Args:
        h: step [s] (``1 / PlantConfig.integration_hz``).
        wheel_cmd: ``[N, 2]`` commanded ``[ω_L, ω_R]`` rad/s, held over each step.
        friction: ``[N]`` terrain friction multiplier per step.
        wrench: ``[N, 3]`` external ``[F_x, F_y (inertial, N), M_z (N m)]`` per step.
        p: true plant parameters.

    Returns:
        The trajectory at the ``N`` grid points ``t = 0, h, …, (N−1) h``; row ``n`` is the
        state at ``t[n]`` and the forces acting in it.
    """
    n = wheel_cmd.shape[0]
    cmd = np.clip(wheel_cmd, -p.max_wheel_speed_rad_s, p.max_wheel_speed_rad_s)
    # Exact discretisation of the first-order lag, so the step size does not change the lag.
    tau = p.motor_time_constant_s
    a = 1.0 - math.exp(-h / tau) if tau > 0 else 1.0
    inv_m, inv_i = 1.0 / p.m, 1.0 / p.I_z
    inv_s = 1.0 / p.slip_saturation_m_s
    k_side = 0.5 * p.C_t * p.slip_saturation_m_s  # per-side force cap at μ = 1 [N]
    k_lat = p.C_alpha * p.slip_saturation_m_s  # lateral force cap at μ = 1 [N]
    r_w, half_l = p.r_w, 0.5 * p.L
    tanh, cos, sin = math.tanh, math.cos, math.sin

    px = py = th = u = v = r = wl = wr = al = ar = 0.0
    rows: list[tuple[float, ...]] = []
    append = rows.append
    # The one Python loop of the simulator: plain floats and math.* are several times faster
    # than numpy scalars here, and nothing else per step is needed.
    for cl, cr, mu, fpx, fpy, mpz in zip(
        cmd[:, 0].tolist(),
        cmd[:, 1].tolist(),
        friction.tolist(),
        wrench[:, 0].tolist(),
        wrench[:, 1].tolist(),
        wrench[:, 2].tolist(),
        strict=True,
    ):
        c, s = cos(th), sin(th)
        # Slip of each side = rim speed − ground speed of that side of the body.
        f_l = mu * k_side * tanh((r_w * wl - (u - r * half_l)) * inv_s)
        f_r = mu * k_side * tanh((r_w * wr - (u + r * half_l)) * inv_s)
        f_x = f_l + f_r + c * fpx + s * fpy
        f_y = -mu * k_lat * tanh(v * inv_s) - s * fpx + c * fpy
        m_z = half_l * (f_r - f_l) + mpz
        append((px, py, th, u, v, r, wl, wr, al, ar, f_x * inv_m, f_y * inv_m))
        # Motors respond to the command with lag; the wheel angle advances with the new speed.
        wl += a * (cl - wl)
        wr += a * (cr - wr)
        al += h * wl
        ar += h * wr
        # Semi-implicit Euler: velocities first, then the pose with the new velocities.
        u, v, r = u + h * (f_x * inv_m + v * r), v + h * (f_y * inv_m - u * r), r + h * m_z * inv_i
        th_mid = th + 0.5 * h * r
        cm, sm = cos(th_mid), sin(th_mid)
        px += h * (u * cm - v * sm)
        py += h * (u * sm + v * cm)
        th += h * r

    out = np.array(rows, dtype=np.float64).reshape(n, 12)
    speed = np.hypot(out[:, 3], out[:, 4])
    distance = np.concatenate([[0.0], np.cumsum(speed[:-1]) * h])
    return PlantTrajectory(
        h=h,
        t=np.arange(n, dtype=np.float64) * h,
        pose=out[:, 0:3],
        body_vel=out[:, 3:6],
        wheel_speed=out[:, 6:8],
        wheel_angle=out[:, 8:10],
        specific_force=out[:, 10:12],
        friction=np.asarray(friction, dtype=np.float64),
        distance=distance,
    )
