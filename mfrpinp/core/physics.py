"""Physics priors g1 (kinematics) and g2 (skid-steer dynamics), for numpy and torch alike.

State ``x = [x, y, θ, ẋ, ẏ, θ̇]`` in the inertial frame (m, m, rad, m/s, m/s, rad/s), θ wrapped to
(−π, π]. Input ``u = [ω_L, ω_R]`` wheel speeds (rad/s). ``dt`` is the (non-uniform) step Δk (s).
All functions are vectorised over any leading batch shape: ``x`` is ``[..., 6]``, ``u`` is
``[..., 2]``, ``dt`` is ``[...]`` or a scalar, and they accept numpy arrays or torch tensors
(the result has the input's type, and torch inputs stay differentiable).

**Sign convention.** Right wheel faster ⇒ counter-clockwise, positive yaw rate:
``θ̇ = r_w (ω_R − ω_L) / L``. The paper's g1 matrix prints the yaw row with the opposite signs
and lists the wheels in swapped order; its authors' code uses the convention here.

**g2 deviations from the paper (documented on purpose).** The paper's force laws
``F_x = C_t/2 (ω_R+ω_L)`` and ``M_z = L C_t (ω_R−ω_L)`` are not unit-consistent (C_t is in N·s/m,
ω in rad/s) and contain no damping, so they integrate to unbounded speed at constant input.
We use the dimensionally consistent slip reading: each side's traction is proportional to its
slip velocity (wheel rim speed minus ground speed of that side),

    s_R = r_w ω_R − (u + θ̇ L/2),   s_L = r_w ω_L − (u − θ̇ L/2)
    F_x = C_t/2 (s_R + s_L) = C_t (r_w (ω_R+ω_L)/2 − u)
    F_y = −C_α v
    M_z = L/2 · C_t/2 (s_R − s_L) = C_t L/4 (r_w (ω_R − ω_L) − L θ̇)

so at constant wheel speeds g2 settles to the g1 kinematics (u = r_w(ω_R+ω_L)/2,
θ̇ = r_w(ω_R−ω_L)/L). The paper's inertial coupling terms are kept, with the rigid-body signs of a
frame rotating at θ̇: ``u̇ = F_x/m + v θ̇`` and ``v̇ = F_y/m − u θ̇`` (the paper prints ``−v θ̇`` in
the first; that sign is inconsistent with its own second equation).
Integration is semi-implicit Euler with ``RobotParams.g2_substeps`` equal sub-steps.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # annotation only: mfrpinp.config imports core modules' settings
    from mfrpinp.config import RobotParams

Array = Any  # numpy.ndarray or torch.Tensor


class _Ops:
    """The handful of array operations the priors need, for one backend."""

    def __init__(self, is_torch: bool) -> None:
        self.is_torch = is_torch
        if is_torch:
            import torch  # imported lazily: the core must not need torch for numpy users

            self.sin, self.cos, self.atan2 = torch.sin, torch.cos, torch.atan2
            self.stack = lambda xs: torch.stack(xs, dim=-1)
            self.as_array = lambda v, like: torch.as_tensor(v, dtype=like.dtype, device=like.device)
        else:
            self.sin, self.cos, self.atan2 = np.sin, np.cos, np.arctan2
            self.stack = lambda xs: np.stack(xs, axis=-1)
            self.as_array = lambda v, like: np.asarray(v, dtype=np.result_type(like, np.float64))


def _ops(a: Array) -> _Ops:
    return _Ops(type(a).__module__.startswith("torch"))


def wrap_angle(a: Array) -> Array:
    """Wrap angles to (−π, π] (numpy or torch, any shape)."""
    ops = _ops(a)
    w = ops.atan2(ops.sin(a), ops.cos(a))
    # atan2 returns −π for the exact branch point; map it to +π so the interval is (−π, π].
    if ops.is_torch:
        import torch

        return torch.where(w <= -math.pi, w + 2 * math.pi, w)
    return np.where(w <= -math.pi, w + 2 * math.pi, w)


def wheel_twist(u: Array, p: RobotParams) -> tuple[Array, Array]:
    """Body forward speed v [m/s] and yaw rate θ̇ [rad/s] from wheel speeds ``u`` [..., 2]."""
    w_l, w_r = u[..., 0], u[..., 1]
    return p.r_w * (w_r + w_l) / 2.0, p.r_w * (w_r - w_l) / p.L


def g1(x: Array, u: Array, dt: Array, p: RobotParams) -> Array:
    """Differential-drive kinematic prior: next state ``[..., 6]`` after ``dt`` seconds.

    Position is advanced along the mid-step heading (exact for constant v, θ̇ over the step up
    to second order); the velocity part of the output is the wheel twist rotated by the new θ.
    The velocity entries of the input state are not used (g1 is first order).
    """
    ops = _ops(x)
    dt = ops.as_array(dt, x)
    v, w = wheel_twist(u, p)
    th = x[..., 2]
    th_mid = th + 0.5 * w * dt
    th_new = wrap_angle(th + w * dt)
    return ops.stack(
        [
            x[..., 0] + v * ops.cos(th_mid) * dt,
            x[..., 1] + v * ops.sin(th_mid) * dt,
            th_new,
            v * ops.cos(th_new),
            v * ops.sin(th_new),
            w,
        ]
    )


def body_velocity(x: Array) -> tuple[Array, Array]:
    """Body-frame (u forward, v left) velocity [m/s] of inertial states ``x`` [..., 6]."""
    ops = _ops(x)
    c, s = ops.cos(x[..., 2]), ops.sin(x[..., 2])
    return c * x[..., 3] + s * x[..., 4], -s * x[..., 3] + c * x[..., 4]


def g2_forces(x: Array, u: Array, p: RobotParams) -> Array:
    """Slip forces ``[..., 3] = [F_x (N), F_y (N), M_z (N m)]`` acting on the robot in state x.

    These are the residual NP's high-fidelity context features (DESIGN §2).
    """
    ops = _ops(x)
    ub, vb = body_velocity(x)
    return ops.stack(list(_forces(ub, vb, x[..., 5], u, p)))


def _forces(ub: Array, vb: Array, r: Array, u: Array, p: RobotParams) -> tuple[Array, Array, Array]:
    w_l, w_r = u[..., 0], u[..., 1]
    f_x = p.C_t * (p.r_w * (w_r + w_l) / 2.0 - ub)
    f_y = -p.C_alpha * vb
    m_z = p.C_t * p.L / 4.0 * (p.r_w * (w_r - w_l) - p.L * r)
    return f_x, f_y, m_z


def g2(x: Array, u: Array, dt: Array, p: RobotParams) -> Array:
    """Newton–Euler skid-steer prior with linear slip: next state ``[..., 6]`` after ``dt`` s."""
    ops = _ops(x)
    dt = ops.as_array(dt, x)
    n = p.g2_substeps
    h = dt / n
    px, py, th, r = x[..., 0], x[..., 1], x[..., 2], x[..., 5]
    ub, vb = body_velocity(x)
    for _ in range(n):
        f_x, f_y, m_z = _forces(ub, vb, r, u, p)
        # Semi-implicit Euler: velocities first, then pose with the new velocities.
        ub, vb, r = (
            ub + h * (f_x / p.m + vb * r),
            vb + h * (f_y / p.m - ub * r),
            r + h * (m_z / p.I_z),
        )
        th_mid = th + 0.5 * h * r
        px = px + h * (ub * ops.cos(th_mid) - vb * ops.sin(th_mid))
        py = py + h * (ub * ops.sin(th_mid) + vb * ops.cos(th_mid))
        th = th + h * r
    th = wrap_angle(th)
    c, s = ops.cos(th), ops.sin(th)
    return ops.stack([px, py, th, c * ub - s * vb, s * ub + c * vb, r])
