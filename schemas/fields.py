"""The building blocks of every wire message: the schema version, constrained scalars, shaped
vectors and covariances (shape-checked, finite, numpy accepted) and :class:`Message`, the fields
every message carries. The conventions are :mod:`~mfrpinp.schemas.messages`'s docstring."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    field_validator,
)
from pydantic_core import PydanticCustomError

SCHEMA_VERSION = 2
"""The schema version this code writes; bumped on any incompatible change to a message.

- 1: the first wire contract.
- 2: optional fields added (a reader of version 1 refuses them as unknown fields, so a newer
  writer must say so): ``Wheels.twist``/``twist_cov``, ``Imu.yaw``, ``FusedState.distance_m``,
  ``Estimate.prior_mean``/``cov_raw``/``hf_age_s``/``drift_std``, ``Quantile.horizon_edges_s``
  /``q_hat_by_horizon``, ``Weights.sig`` and ``Quantile.sig``. A version-1 message is read
  as it was (every field it lacks is optional).
"""

SUPPORTED_VERSIONS: frozenset[int] = frozenset({1, SCHEMA_VERSION})
"""Schema versions this code can read."""

INT64_MAX = 2**63 - 1

# -- building blocks -------------------------------------------------------------------------

NonNegInt = Annotated[int, Field(ge=0, le=INT64_MAX)]
"""An integer in ``[0, 2**63 - 1]`` (fits an int64 on every side of the wire)."""

NonNegFloat = Annotated[float, Field(ge=0)]
PosFloat = Annotated[float, Field(gt=0)]
UnitFloat = Annotated[float, Field(ge=0, le=1)]
Name = Annotated[str, StringConstraints(min_length=1, max_length=256)]


def _bad_shape(expected: tuple[int, ...], got: object) -> PydanticCustomError:
    return PydanticCustomError(
        "bad_shape", "expected shape {expected}, got {got}", {"expected": expected, "got": got}
    )


def _as_shaped(value: Any, shape: tuple[int, ...], full: tuple[int, ...]) -> Any:
    """Check the outer lengths of nested sequences and turn them into nested tuples.

    Anything that is not a sequence is passed through untouched so that pydantic reports it as
    a type error (``bad_field``), not a shape error.
    """
    if isinstance(value, np.ndarray):
        if value.shape != shape:
            raise _bad_shape(full, value.shape)
        value = value.tolist()
    if not isinstance(value, list | tuple):
        return value
    if len(value) != shape[0]:
        raise _bad_shape(full, f"length {len(value)} at axis {len(full) - len(shape)}")
    if len(shape) == 1:
        return tuple(value)
    return tuple(_as_shaped(row, shape[1:], full) for row in value)


def shaped(*shape: int) -> BeforeValidator:
    return BeforeValidator(lambda value: _as_shaped(value, shape, shape))


def _covariance(m: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    """Symmetric up to rounding (|Pij − Pji| ≤ 1e-9 + 1e-6·max|P|) with a non-negative diagonal."""
    n = len(m)
    scale = max((abs(x) for row in m for x in row), default=0.0)
    tol = 1e-9 + 1e-6 * scale
    for i in range(n):
        if m[i][i] < 0:
            raise ValueError(f"covariance diagonal [{i},{i}] = {m[i][i]} is negative")
        for j in range(i + 1, n):
            if abs(m[i][j] - m[j][i]) > tol:
                raise ValueError(f"covariance is not symmetric at [{i},{j}]/[{j},{i}]")
    return m


def _non_negative(vec: tuple[float, ...]) -> tuple[float, ...]:
    for i, x in enumerate(vec):
        if x < 0:
            raise ValueError(f"entry {i} = {x} must be >= 0")
    return vec


Vec2 = Annotated[tuple[float, ...], shaped(2)]
"""Shape ``(2,)`` float vector."""
Vec3 = Annotated[tuple[float, ...], shaped(3)]
"""Shape ``(3,)`` float vector."""
Vec6 = Annotated[tuple[float, ...], shaped(6)]
"""Shape ``(6,)`` float vector."""
NonNegVec6 = Annotated[tuple[float, ...], shaped(6), AfterValidator(_non_negative)]
"""Shape ``(6,)`` float vector with every entry ``>= 0`` (standard deviations)."""
NonNegVec3 = Annotated[tuple[float, ...], shaped(3), AfterValidator(_non_negative)]
"""Shape ``(3,)`` float vector with every entry ``>= 0`` (standard deviations)."""
Cov3 = Annotated[tuple[tuple[float, ...], ...], shaped(3, 3), AfterValidator(_covariance)]
"""Shape ``(3, 3)`` covariance: rows of floats, symmetric up to rounding, diagonal ``>= 0``."""
Cov6 = Annotated[tuple[tuple[float, ...], ...], shaped(6, 6), AfterValidator(_covariance)]
"""Shape ``(6, 6)`` covariance: rows of floats, symmetric up to rounding, diagonal ``>= 0``."""


class Message(BaseModel):
    """Fields common to every message.

    ``v``: schema version (int, defaults to :data:`SCHEMA_VERSION`, must be supported).
    ``stamp_ns``: measurement time [ns], integer ``>= 0``.
    ``seq``: per-publisher sequence number, integer ``>= 0``.
    """

    model_config = ConfigDict(
        extra="forbid", frozen=True, allow_inf_nan=False, validate_default=True
    )

    v: int = Field(SCHEMA_VERSION, description="schema version")
    stamp_ns: NonNegInt = Field(description="measurement time [ns]")
    seq: NonNegInt = Field(description="per-publisher sequence number")

    @field_validator("v")
    @classmethod
    def _supported_version(cls, v: int) -> int:
        if v not in SUPPORTED_VERSIONS:
            raise ValueError(f"schema version {v} is not supported {sorted(SUPPORTED_VERSIONS)}")
        return v
