"""Body-frame increments: the one output space of every learned model and feature.

For a state ``x`` and an anchor ``a`` (both ``[x, y, θ, ẋ, ẏ, θ̇]``, inertial; m, rad, m/s,
rad/s) with heading ``θ_a``, the increment is ``[Rᵀ(p − p_a), wrap(θ − θ_a), Rᵀ v, θ̇]`` with
``R = R(θ_a)``: invariant to the absolute position and heading, θ differences wrapped. The array
functions work on numpy arrays and torch tensors ``[..., 6]``; the ``_one`` variants on one
state's Python floats, with the same operations in the same order (bit for bit the array
functions' rows), for the online estimator's per-step path. Used by the feature builder
(:mod:`mfrpinp.core.features`, :mod:`mfrpinp.core.feature_stream`), the models and serving.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from mfrpinp.core.backend import backend
from mfrpinp.core.geometry import wrap_angle

Array = Any  # numpy.ndarray or torch.Tensor


def _increment_parts(state: Any, anchor: Any, cos: Any, sin: Any) -> list[Any]:
    """The six increment components of ``state`` from ``anchor`` (indexable by component:
    array columns or floats); the one formula of :func:`to_increment` and
    :func:`to_increment_one`."""
    c, s = cos(anchor[2]), sin(anchor[2])
    dx, dy = state[0] - anchor[0], state[1] - anchor[1]
    vx, vy = state[3], state[4]
    return [
        c * dx + s * dy,
        -s * dx + c * dy,
        wrap_angle(state[2] - anchor[2]),
        c * vx + s * vy,
        -s * vx + c * vy,
        state[5],
    ]


class _Columns:
    """``x[..., i]`` as ``cols[i]``: lets :func:`_increment_parts` read arrays and tensors."""

    __slots__ = ("a",)

    def __init__(self, a: Array) -> None:
        self.a = a

    def __getitem__(self, i: int) -> Array:
        return self.a[..., i]


def to_increment(state: Array, anchor: Array) -> Array:
    """Body-frame increment ``[..., 6]`` of ``state`` relative to ``anchor`` (both ``[..., 6]``).

    ``[Rᵀ(p − p_a), wrap(θ − θ_a), Rᵀ[ẋ, ẏ], θ̇]`` with ``R`` the rotation by the anchor's θ.
    Works on numpy arrays and torch tensors.
    """
    b = backend(state)
    return b.stack(_increment_parts(_Columns(state), _Columns(anchor), b.cos, b.sin))


def to_increment_one(state: Sequence[float], anchor: Sequence[float]) -> list[float]:
    """:func:`to_increment` of one state from one anchor (6 Python floats each), as floats:
    the same operations, bit for bit that function's row."""
    return _increment_parts(state, anchor, math.cos, math.sin)


def _from_increment_parts(inc: Any, anchor: Any, cos: Any, sin: Any) -> list[Any]:
    c, s = cos(anchor[2]), sin(anchor[2])
    return [
        anchor[0] + c * inc[0] - s * inc[1],
        anchor[1] + s * inc[0] + c * inc[1],
        wrap_angle(anchor[2] + inc[2]),
        c * inc[3] - s * inc[4],
        s * inc[3] + c * inc[4],
        inc[5],
    ]


def from_increment(inc: Array, anchor: Array) -> Array:
    """Inverse of :func:`to_increment`: inertial state ``[..., 6]``, θ wrapped."""
    b = backend(inc)
    return b.stack(_from_increment_parts(_Columns(inc), _Columns(anchor), b.cos, b.sin))


def from_increment_one(inc: Sequence[float], anchor: Sequence[float]) -> list[float]:
    """:func:`from_increment` of one increment and anchor (6 Python floats each), as floats:
    the same operations, bit for bit that function's row."""
    return _from_increment_parts(inc, anchor, math.cos, math.sin)


def std_from_increment(std_inc: Array, anchor: Array) -> Array:
    """Per-state inertial std ``[..., 6]`` of a diagonal Gaussian given in increment space.

    The body-frame pairs (dx_b, dy_b) and (vx_b, vy_b) are rotated by θ_a, so the inertial
    marginal variances are ``c²σ_a² + s²σ_b²`` and ``s²σ_a² + c²σ_b²`` (exact marginals; the
    cross-covariance the rotation creates is not representable per state and is dropped).
    Linear in the variances, so ``σ²_high = σ²_low + σ²_R`` holds in both spaces.
    """
    b = backend(std_inc)
    c2, s2 = b.cos(anchor[..., 2]) ** 2, b.sin(anchor[..., 2]) ** 2
    v = std_inc**2
    parts = [
        c2 * v[..., 0] + s2 * v[..., 1],
        s2 * v[..., 0] + c2 * v[..., 1],
        v[..., 2],
        c2 * v[..., 3] + s2 * v[..., 4],
        s2 * v[..., 3] + c2 * v[..., 4],
        v[..., 5],
    ]
    return b.sqrt(b.stack(parts))
