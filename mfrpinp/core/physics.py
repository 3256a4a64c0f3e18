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

**One state at a time.** The online estimator steps one state per wheel sample, where numpy's
per-call overhead on arrays of six numbers is most of the cost. :func:`g1_one`, :func:`g2_one`,
:func:`g2_forces_one` and :func:`g2_jacobian` run the *same* code as :func:`g1`, :func:`g2` and
:func:`g2_forces` (the component functions ``_g1_parts`` / ``_g2_parts`` / ``_forces``, written
once for every backend) on Python floats: the same IEEE operations in the same order, so the
results are bit for bit those of the batch functions (``tests/test_physics.py`` checks it on
simulated states; ``sin``/``cos`` are ``math``'s, which equal numpy's float64 ones, ``atan2``
numpy's, which ``math.atan2`` does not always equal in the last bit). The backend of each call
comes from :func:`mfrpinp.core.backend.backend`; θ is wrapped by
:func:`mfrpinp.core.geometry.wrap_angle`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from mfrpinp.core.backend import FLOAT, Backend, backend
from mfrpinp.core.geometry import wrap_angle

if TYPE_CHECKING:  # annotation only: mfrpinp.config imports core modules' settings
    from mfrpinp.config import RobotParams

Array = Any  # numpy.ndarray or torch.Tensor (or, on the one-state paths, a Python float)


def _wheel_twist(w_l: Array, w_r: Array, p: RobotParams) -> tuple[Array, Array]:
    return p.r_w * (w_r + w_l) / 2.0, p.r_w * (w_r - w_l) / p.L


def wheel_twist(u: Array, p: RobotParams) -> tuple[Array, Array]:
    """Body forward speed v [m/s] and yaw rate θ̇ [rad/s] from wheel speeds ``u`` [..., 2]."""
    return _wheel_twist(u[..., 0], u[..., 1], p)


def _g1_parts(
    px: Array, py: Array, th: Array, w_l: Array, w_r: Array, dt: Array, p: RobotParams, ops: Backend
) -> tuple[Array, ...]:
    v, w = _wheel_twist(w_l, w_r, p)
    th_mid = th + 0.5 * w * dt
    th_new = th + w * dt
    th_new = wrap_angle(th_new, ops)
    return (
        px + v * ops.cos(th_mid) * dt,
        py + v * ops.sin(th_mid) * dt,
        th_new,
        v * ops.cos(th_new),
        v * ops.sin(th_new),
        w,
    )


def g1(x: Array, u: Array, dt: Array, p: RobotParams) -> Array:
    """Differential-drive kinematic prior: next state ``[..., 6]`` after ``dt`` seconds.

    Position is advanced along the mid-step heading (exact for constant v, θ̇ over the step up
    to second order); the velocity part of the output is the wheel twist rotated by the new θ.
    The velocity entries of the input state are not used (g1 is first order).
    """
    ops = backend(x)
    dt = ops.as_array(dt, x)
    return ops.stack(
        list(_g1_parts(x[..., 0], x[..., 1], x[..., 2], u[..., 0], u[..., 1], dt, p, ops))
    )


def g1_one(x: Sequence[float], u: Sequence[float], dt: float, p: RobotParams) -> tuple[float, ...]:
    """:func:`g1` of one state ``x`` (6 floats) under ``u`` (2 floats): the next state as a
    6-tuple of floats, bit for bit what :func:`g1` gives for that row."""
    return _g1_parts(
        float(x[0]), float(x[1]), float(x[2]), float(u[0]), float(u[1]), float(dt), p, FLOAT
    )


def _body_velocity(th: Array, xd: Array, yd: Array, ops: Backend) -> tuple[Array, Array]:
    c, s = ops.cos(th), ops.sin(th)
    return c * xd + s * yd, -s * xd + c * yd


def body_velocity(x: Array) -> tuple[Array, Array]:
    """Body-frame (u forward, v left) velocity [m/s] of inertial states ``x`` [..., 6]."""
    return _body_velocity(x[..., 2], x[..., 3], x[..., 4], backend(x))


def g2_forces(x: Array, u: Array, p: RobotParams) -> Array:
    """Slip forces ``[..., 3] = [F_x (N), F_y (N), M_z (N m)]`` acting on the robot in state x.

    These are the residual NP's high-fidelity context features (DESIGN §2).
    """
    ops = backend(x)
    ub, vb = body_velocity(x)
    return ops.stack(list(_forces(ub, vb, x[..., 5], u[..., 0], u[..., 1], p)))


def g2_forces_one(x: Sequence[float], u: Sequence[float], p: RobotParams) -> tuple[float, ...]:
    """:func:`g2_forces` of one state (6 floats) under ``u`` (2 floats), as a 3-tuple."""
    ub, vb = _body_velocity(float(x[2]), float(x[3]), float(x[4]), FLOAT)
    return _forces(ub, vb, float(x[5]), float(u[0]), float(u[1]), p)


def _forces(
    ub: Array, vb: Array, r: Array, w_l: Array, w_r: Array, p: RobotParams
) -> tuple[Array, Array, Array]:
    f_x = p.C_t * (p.r_w * (w_r + w_l) / 2.0 - ub)
    f_y = -p.C_alpha * vb
    m_z = p.C_t * p.L / 4.0 * (p.r_w * (w_r - w_l) - p.L * r)
    return f_x, f_y, m_z


def _g2_parts(
    x: Sequence[Array],
    w_l: Array,
    w_r: Array,
    dt: Array,
    p: RobotParams,
    ops: Backend,
    jac: list[np.ndarray] | None = None,
) -> tuple[Array, ...]:
    """g2 on the state's components ``x = (x, y, θ, ẋ, ẏ, θ̇)``. ``jac`` (one float state only):
    a list that receives the ``[6, 6]`` Jacobian ∂g2/∂x, accumulated through the same sub-steps
    (forward mode, by hand: the robot side has no autograd)."""
    n = p.g2_substeps
    h = dt / n
    px, py, th, r = x[0], x[1], x[2], x[5]
    ub, vb = _body_velocity(th, x[3], x[4], ops)
    if jac is not None:
        # Forward-mode derivatives w.r.t. the state x = (x, y, θ, ẋ, ẏ, θ̇), kept sparse and in
        # scalars (this runs per step): the body velocities u, v and the pose's x, y depend on
        # (θ, ẋ, ẏ, θ̇) only (suffixes t, x, y, r below); θ̇ on θ̇ only (dr); θ on θ (1) and
        # θ̇ (dth).
        c0, s0 = ops.cos(th), ops.sin(th)
        ut, ux, uy, ur = vb, c0, s0, 0.0
        vt, vx, vy, vr = -ub, -s0, c0, 0.0
        pxt = pxx = pxy = pxr = pyt = pyx = pyy = pyr = 0.0
        dr, dth = 1.0, 0.0
        ku, kv = 1.0 - h * p.C_t / p.m, 1.0 - h * p.C_alpha / p.m
        kr = 1.0 - h * p.C_t * p.L * p.L / (4.0 * p.I_z)
    for _ in range(n):
        f_x, f_y, m_z = _forces(ub, vb, r, w_l, w_r, p)
        # Semi-implicit Euler: velocities first, then pose with the new velocities.
        ub1, vb1, r1 = (
            ub + h * (f_x / p.m + vb * r),
            vb + h * (f_y / p.m - ub * r),
            r + h * (m_z / p.I_z),
        )
        th_mid = th + 0.5 * h * r1
        cm, sm = ops.cos(th_mid), ops.sin(th_mid)
        if jac is not None:
            # This sub-step's chain rule: u1 = u + h(F_x/m + v r), v1 = v + h(F_y/m − u r),
            # r1 = r + h M_z/I_z, θ_mid = θ + h r1/2, then the pose along (u1, v1) at θ_mid.
            hr = h * r
            ut, ux, uy, ur, vt, vx, vy, vr = (
                ku * ut + hr * vt, ku * ux + hr * vx, ku * uy + hr * vy,
                ku * ur + hr * vr + h * vb * dr,
                kv * vt - hr * ut, kv * vx - hr * ux, kv * vy - hr * uy,
                kv * vr - hr * ur - h * ub * dr,
            )  # fmt: skip
            dr = kr * dr
            dthm = dth + 0.5 * h * dr  # ∂θ_mid/∂θ̇ (∂θ_mid/∂θ = 1)
            a_x, a_y = h * (-ub1 * sm - vb1 * cm), h * (ub1 * cm - vb1 * sm)  # h ∂(ẋ, ẏ)/∂θ_mid
            hc, hs = h * cm, h * sm
            pxt += hc * ut - hs * vt + a_x
            pxx += hc * ux - hs * vx
            pxy += hc * uy - hs * vy
            pxr += hc * ur - hs * vr + a_x * dthm
            pyt += hs * ut + hc * vt + a_y
            pyx += hs * ux + hc * vx
            pyy += hs * uy + hc * vy
            pyr += hs * ur + hc * vr + a_y * dthm
            dth += h * dr
        ub, vb, r = ub1, vb1, r1
        px = px + h * (ub * cm - vb * sm)
        py = py + h * (ub * sm + vb * cm)
        th = th + h * r
    th = wrap_angle(th, ops)
    c, s = ops.cos(th), ops.sin(th)
    out = (px, py, th, c * ub - s * vb, s * ub + c * vb, r)
    if jac is not None:
        # (ẋ, ẏ) = R(θ)(u, v): rows from (u, v) and θ; wrapping θ has derivative 1.
        xd, yd = out[3], out[4]
        jac.append(
            np.array(
                [
                    [1.0, 0.0, pxt, pxx, pxy, pxr],
                    [0.0, 1.0, pyt, pyx, pyy, pyr],
                    [0.0, 0.0, 1.0, 0.0, 0.0, dth],
                    [0.0, 0.0, c * ut - s * vt - yd, c * ux - s * vx, c * uy - s * vy,
                     c * ur - s * vr - yd * dth],
                    [0.0, 0.0, s * ut + c * vt + xd, s * ux + c * vx, s * uy + c * vy,
                     s * ur + c * vr + xd * dth],
                    [0.0, 0.0, 0.0, 0.0, 0.0, dr],
                ]
            )
        )  # fmt: skip
    return out


def g2(x: Array, u: Array, dt: Array, p: RobotParams) -> Array:
    """Newton–Euler skid-steer prior with linear slip: next state ``[..., 6]`` after ``dt`` s."""
    ops = backend(x)
    dt = ops.as_array(dt, x)
    parts = _g2_parts([x[..., i] for i in range(6)], u[..., 0], u[..., 1], dt, p, ops)
    return ops.stack(list(parts))


def g2_one(x: Sequence[float], u: Sequence[float], dt: float, p: RobotParams) -> tuple[float, ...]:
    """:func:`g2` of one state (6 floats) under ``u`` (2 floats) for ``dt`` [s]: the next state
    as a 6-tuple, bit for bit what :func:`g2` gives for that row."""
    return _g2_parts([float(v) for v in x[:6]], float(u[0]), float(u[1]), float(dt), p, FLOAT)


def g2_jacobian(
    x: Sequence[float], u: Sequence[float], dt: float, p: RobotParams
) -> tuple[tuple[float, ...], np.ndarray]:
    """:func:`g2_one` and its Jacobian ``[6, 6]`` with respect to the state ``x`` (analytic,
    through the semi-implicit sub-steps; ``u`` and ``dt`` held). The θ row is the derivative
    of the unwrapped heading (wrapping is locally the identity)."""
    jac: list[np.ndarray] = []
    out = _g2_parts([float(v) for v in x[:6]], float(u[0]), float(u[1]), float(dt), p, FLOAT, jac)
    return out, jac[0]
