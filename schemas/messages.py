"""Every message that travels on the bus, as a frozen pydantic v2 model.

This module is the wire contract; services never hand-build dicts for the wire. Conventions:

- Every message carries ``v`` (schema version, :data:`SCHEMA_VERSION`), ``stamp_ns``
  (measurement time in integer nanoseconds, ``>= 0``; data logic uses it, never arrival time)
  and ``seq`` (per-publisher sequence number, ``>= 0``).
- Units: m, rad, s, m/s, rad/s, m/s². Planar poses are ``[x, y, θ]``; the full state is
  ``[x, y, θ, ẋ, ẏ, θ̇]`` in the inertial frame (m, m, rad, m/s, m/s, rad/s), as in
  :mod:`mfrpinp.core.physics`.
- Vectors are tuples of floats and matrices are tuples of rows; both have a fixed shape that is
  checked. numpy arrays (and lists) are accepted as input and converted.
- Every float must be finite: NaN and ±Inf are refused everywhere, including inside vectors,
  matrices, dict values and the float arrays of :class:`Weights`.
- Unknown fields are refused (``extra="forbid"``) and instances are immutable (``frozen``).

Constructing a model with bad values raises :class:`pydantic.ValidationError`; decoding bad bytes
raises :class:`mfrpinp.schemas.codec.DecodeError` instead (see :mod:`~mfrpinp.schemas.codec`).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
from collections.abc import Mapping
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    field_validator,
    model_validator,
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


def _shaped(*shape: int) -> BeforeValidator:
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


Vec2 = Annotated[tuple[float, ...], _shaped(2)]
"""Shape ``(2,)`` float vector."""
Vec3 = Annotated[tuple[float, ...], _shaped(3)]
"""Shape ``(3,)`` float vector."""
Vec6 = Annotated[tuple[float, ...], _shaped(6)]
"""Shape ``(6,)`` float vector."""
NonNegVec6 = Annotated[tuple[float, ...], _shaped(6), AfterValidator(_non_negative)]
"""Shape ``(6,)`` float vector with every entry ``>= 0`` (standard deviations)."""
NonNegVec3 = Annotated[tuple[float, ...], _shaped(3), AfterValidator(_non_negative)]
"""Shape ``(3,)`` float vector with every entry ``>= 0`` (standard deviations)."""
Cov3 = Annotated[tuple[tuple[float, ...], ...], _shaped(3, 3), AfterValidator(_covariance)]
"""Shape ``(3, 3)`` covariance: rows of floats, symmetric up to rounding, diagonal ``>= 0``."""
Cov6 = Annotated[tuple[tuple[float, ...], ...], _shaped(6, 6), AfterValidator(_covariance)]
"""Shape ``(6, 6)`` covariance: rows of floats, symmetric up to rounding, diagonal ``>= 0``."""

OdomSource = Literal["icp", "vo", "wheel"]
ODOM_SOURCES: tuple[str, ...] = get_args(OdomSource)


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


# -- sensors ---------------------------------------------------------------------------------


class Wheels(Message):
    """Wheel encoder speeds. ``omega``: shape (2,) ``[ω_L, ω_R]`` [rad/s]. A wheel odometry
    (nav_msgs/Odometry) also carries its own body ``twist`` ``[u, v, θ̇]`` and ``twist_cov``
    (3, 3), which the ground-truth filter can fuse instead (``groundtruth.wheel_odometry``)."""

    omega: Vec2 = Field(description="[left, right] wheel speed [rad/s], shape (2,)")
    twist: Vec3 | None = Field(None, description="body [u, v, θ̇] [m/s, m/s, rad/s], or None")
    twist_cov: Cov3 | None = Field(None, description="twist covariance, shape (3, 3), or None")

    @model_validator(mode="after")
    def _twist_and_cov(self) -> Wheels:
        if (self.twist is None) != (self.twist_cov is None):
            raise ValueError("twist and twist_cov come together")
        return self


class Imu(Message):
    """One IMU sample, body frame.

    ``gyro``: shape (3,) angular rate [rad/s]. ``accel``: shape (3,) specific force [m/s²]
    (gravity included, z ≈ +9.81 at rest). ``mag``: shape (3,) normalised magnetic field
    [unitless], or ``None`` when the IMU has no magnetometer. ``yaw``: body heading [rad] from
    the IMU's own orientation estimate (sensor_msgs/Imu.orientation), or ``None``.
    """

    gyro: Vec3 = Field(description="angular rate, body frame [rad/s], shape (3,)")
    accel: Vec3 = Field(description="specific force, body frame [m/s²], shape (3,)")
    mag: Vec3 | None = Field(None, description="normalised magnetic field, shape (3,), or None")
    yaw: float | None = Field(
        None, ge=-4.0, le=4.0, description="heading from the IMU's orientation [rad], or None"
    )


class Odometry(Message):
    """A high-fidelity (or wheel) odometry sample.

    ``source``: one of :data:`ODOM_SOURCES` (``"icp"``, ``"vo"``, ``"wheel"``).
    ``pose``: shape (3,) ``[x, y, θ]`` in the odometry frame [m, m, rad].
    ``pose_cov``: shape (3, 3) covariance of ``pose`` [m², m·rad, rad²].
    ``twist``: shape (3,) body-frame ``[u, v, θ̇]`` [m/s, m/s, rad/s], or ``None``.
    ``twist_cov``: shape (3, 3) covariance of ``twist``, or ``None`` (only with a ``twist``).
    """

    source: OdomSource
    pose: Vec3 = Field(description="[x, y, θ] [m, m, rad], shape (3,)")
    pose_cov: Cov3 = Field(description="pose covariance, shape (3, 3)")
    twist: Vec3 | None = Field(None, description="body [u, v, θ̇] [m/s, m/s, rad/s], shape (3,)")
    twist_cov: Cov3 | None = Field(None, description="twist covariance, shape (3, 3)")

    @model_validator(mode="after")
    def _cov_needs_twist(self) -> Odometry:
        if self.twist_cov is not None and self.twist is None:
            raise ValueError("twist_cov given without twist")
        return self


# -- state -----------------------------------------------------------------------------------


class FusedState(Message):
    """A fused (ground-truth-grade) state, e.g. from the UKF.

    ``mean``: shape (6,) ``[x, y, θ, ẋ, ẏ, θ̇]`` inertial frame [m, m, rad, m/s, m/s, rad/s].
    ``cov``: shape (6, 6) covariance of ``mean``. ``source``: producer name, e.g. ``"ukf"``;
    ``"ukf-lf"`` marks a state fused from encoders and IMU alone (no LiDAR/VO pose recently):
    not ground truth (:attr:`high_fidelity` is False). ``distance_m``: distance travelled since
    the filter started [m] (the HF odometry's drift grows with it; optional).
    """

    mean: Vec6 = Field(description="[x, y, θ, ẋ, ẏ, θ̇], shape (6,)")
    cov: Cov6 = Field(description="covariance of mean, shape (6, 6)")
    source: Name = "ukf"
    distance_m: NonNegFloat | None = Field(None, description="distance travelled [m]")

    @property
    def high_fidelity(self) -> bool:
        """False for an encoders+IMU-only state (``source`` ending in ``-lf``)."""
        return not self.source.endswith("-lf")


class Estimate(Message):
    """The inference service's estimate for ``target_stamp_ns`` (sample k+1, computed at k).

    ``stamp_ns`` is the stamp of the data it was computed from (sample k).
    ``mean``: shape (6,) ``[x, y, θ, ẋ, ẏ, θ̇]`` [m, m, rad, m/s, m/s, rad/s].
    ``std_raw``: shape (6,) model (uncalibrated) standard deviations, same units, ``>= 0``.
    ``std``: shape (6,) calibrated standard deviations, ``std = q_hat · std_raw`` (checked to a
    relative 1e-4). ``q_hat``: conformal multiplier used (> 0, unitless).
    ``model_version`` / ``quantile_version``: versions of the weights and quantile used (0 = none).
    ``mode``: ``"learned"`` or ``"physics"`` (g2 fallback before any weights arrive).
    ``latency_us``: compute time of this estimate [µs], ``>= 0``.
    ``prior_mean``: shape (6,) what the g2 physics fallback estimates on the very same data (a
    shadow recursion re-anchored like the estimate), for comparison (optional).
    ``cov_raw``: shape (6, 6) the estimator's propagated (uncalibrated) covariance of ``mean``;
    ``std_raw`` is the square root of its diagonal (optional: older producers lack it).
    ``hf_age_s``: time since the estimator last fused a high-fidelity state [s] (None: never);
    it grows through an HF denial.
    ``drift_std``: shape (3,) ``[x, y, θ]`` [m, m, rad] world-frame std of the HF odometry's own
    drift (configured rate × distance travelled), which ``std`` leaves out because no onboard
    calibration can see it: the band around the world-frame truth is ``sqrt(std² + drift_std²)``
    on x, y, θ (``mfrpinp.core.hf_drift.world_std``); None from older producers.
    A ``physics`` estimate carries ``q_hat = 1``: the fallback's σ is its own, never the
    learned model's calibration.
    """

    target_stamp_ns: NonNegInt = Field(description="stamp the estimate is for [ns]")
    mean: Vec6 = Field(description="[x, y, θ, ẋ, ẏ, θ̇], shape (6,)")
    std_raw: NonNegVec6 = Field(description="uncalibrated std, shape (6,)")
    std: NonNegVec6 = Field(description="calibrated std = q_hat * std_raw, shape (6,)")
    q_hat: PosFloat = Field(description="conformal multiplier applied to std_raw")
    model_version: NonNegInt = 0
    quantile_version: NonNegInt = 0
    mode: Literal["learned", "physics"]
    latency_us: NonNegFloat = Field(0.0, description="compute latency [µs]")
    prior_mean: Vec6 | None = Field(None, description="the physics fallback on the same data")
    cov_raw: Cov6 | None = Field(None, description="propagated covariance, shape (6, 6)")
    hf_age_s: NonNegFloat | None = Field(None, description="time since the last HF state [s]")
    drift_std: NonNegVec3 | None = Field(None, description="HF odometry drift std, shape (3,)")

    @model_validator(mode="after")
    def _std_is_calibrated(self) -> Estimate:
        for i, (s, r) in enumerate(zip(self.std, self.std_raw, strict=True)):
            want = self.q_hat * r
            if abs(s - want) > 1e-12 + 1e-4 * abs(want):
                raise ValueError(f"std[{i}] = {s} is not q_hat * std_raw[{i}] = {want}")
        return self


# -- model -----------------------------------------------------------------------------------

DType = Literal["float32", "float64", "int64"]
_NP_DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
    "int64": np.dtype("<i8"),
}
MAX_NDIM = 32


class NamedArray(BaseModel):
    """One raw array: little-endian C-order bytes plus dtype and shape (never pickle).

    ``dtype``: ``"float32" | "float64" | "int64"``. ``shape``: tuple of sizes ``>= 0`` (at most
    32 axes; ``()`` is a scalar). ``data``: ``prod(shape) * itemsize`` bytes. Float data must
    be finite.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    dtype: DType
    shape: Annotated[
        tuple[NonNegInt, ...],
        BeforeValidator(lambda s: tuple(s) if isinstance(s, list) else s),
        Field(max_length=MAX_NDIM),
    ]
    data: bytes

    @model_validator(mode="after")
    def _consistent(self) -> NamedArray:
        self.to_numpy(copy=False)
        return self

    @classmethod
    def from_numpy(cls, array: np.ndarray) -> NamedArray:
        """Wrap a numpy array of dtype float32, float64 or int64 (any byte order/layout)."""
        a = np.asarray(array)
        name = next(
            (
                n
                for n, dt in _NP_DTYPES.items()
                if (a.dtype.kind, a.dtype.itemsize) == (dt.kind, dt.itemsize)
            ),
            None,
        )
        if name is None:
            raise ValueError(f"unsupported dtype {a.dtype}; cast to float32, float64 or int64")
        a = a.astype(_NP_DTYPES[name], copy=False)  # little-endian; tobytes() is C order
        return cls(dtype=name, shape=a.shape, data=a.tobytes(order="C"))

    def to_numpy(self, copy: bool = True) -> np.ndarray:
        """The array (a writable copy unless ``copy=False``, then a read-only view).

        Raises :class:`ValueError` (a ``PydanticCustomError``) if the byte length does not match
        ``shape`` and ``dtype``, or if float data is not finite.
        """
        dt = _NP_DTYPES[self.dtype]
        n = math.prod(self.shape)
        if n * dt.itemsize != len(self.data):
            raise PydanticCustomError(
                "bad_shape",
                "data has {got} bytes, shape {shape} of {dtype} needs {want}",
                {
                    "got": len(self.data),
                    "shape": self.shape,
                    "dtype": self.dtype,
                    "want": n * dt.itemsize,
                },
            )
        a = np.frombuffer(self.data, dtype=dt).reshape(self.shape)
        if dt.kind == "f" and not np.isfinite(a).all():
            raise PydanticCustomError("non_finite", "array holds NaN or Inf")
        return a.copy() if copy else a


def weights_sha256(arrays: Mapping[str, NamedArray]) -> str:
    """Content hash of a set of named arrays (hex SHA-256).

    Over the names in sorted order, for each: an 8-byte little-endian length, then the UTF-8 JSON
    header ``["<name>","<dtype>",[shape...],<nbytes>]`` (no spaces), then the raw data bytes; all
    after the domain tag ``b"mfrpinp-weights-v1\\0"``.
    """
    h = hashlib.sha256(b"mfrpinp-weights-v1\0")
    for name in sorted(arrays):
        a = arrays[name]
        header = json.dumps(
            [name, a.dtype, list(a.shape), len(a.data)], separators=(",", ":")
        ).encode()
        h.update(len(header).to_bytes(8, "little"))
        h.update(header)
        h.update(a.data)
    return h.hexdigest()


class Signature(BaseModel):
    """An Ed25519 signature over a model message (:class:`Weights`, :class:`Quantile`).

    ``key_id``: :func:`key_id` of the signer's public key (16 lowercase hex chars), so a
    verifier with several trusted keys (rotation) knows which one to try. ``run_id``: random
    per start of the signing process (16 to 64 lowercase hex chars); a verifier orders versions
    within one ``(key_id, run_id)`` and tells a restarted trainer from a replay by it.
    ``value``: the 64-byte signature of :func:`signed_bytes` of the message.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    key_id: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{16}$")]
    run_id: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{16,64}$")]
    value: Annotated[bytes, Field(min_length=64, max_length=64)]


def key_id(public_key_raw: bytes) -> str:
    """Short id of an Ed25519 public key: the first 16 hex chars of SHA-256 of its 32 raw bytes."""
    return hashlib.sha256(b"mfrpinp-key-v1\0" + public_key_raw).hexdigest()[:16]


class Weights(Message):
    """A model checkpoint published by the trainer.

    ``version``: monotonically increasing checkpoint version (``>= 0``). ``fingerprint``: what
    the weights were trained for (e.g. the config fingerprint); consumers refuse a mismatch.
    ``sha256``: :func:`weights_sha256` of ``arrays`` (64 lowercase hex chars), see
    :meth:`verify_hash`. ``arrays``: name → :class:`NamedArray`. ``meta``: free-form scalars.
    """

    version: NonNegInt
    fingerprint: Name
    sha256: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]
    arrays: dict[Name, NamedArray]
    meta: dict[Name, str | int | float] = Field(default_factory=dict)
    sig: Signature | None = Field(None, description="the trainer's signature (see Signature)")

    @classmethod
    def from_arrays(
        cls,
        version: int,
        fingerprint: str,
        arrays: Mapping[str, np.ndarray],
        meta: Mapping[str, str | int | float] | None = None,
        *,
        stamp_ns: int = 0,
        seq: int | None = None,
    ) -> Weights:
        """Build a message from numpy arrays and compute its hash (``seq`` defaults to version)."""
        named = {name: NamedArray.from_numpy(a) for name, a in arrays.items()}
        return cls(
            stamp_ns=stamp_ns,
            seq=version if seq is None else seq,
            version=version,
            fingerprint=fingerprint,
            sha256=weights_sha256(named),
            arrays=named,
            meta=dict(meta or {}),
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays as writable numpy copies, by sorted name (byte lengths are re-checked)."""
        return {name: self.arrays[name].to_numpy() for name in sorted(self.arrays)}

    def verify_hash(self) -> bool:
        """True when ``sha256`` matches the content of ``arrays``."""
        return hmac.compare_digest(weights_sha256(self.arrays), self.sha256)

    @property
    def nbytes(self) -> int:
        """Total size of the array data [bytes]."""
        return sum(len(a.data) for a in self.arrays.values())


class Quantile(Message):
    """A conformal calibration result published by the calibrator.

    ``version``: increasing quantile version (``>= 0``). ``alpha``: miscoverage level in (0, 1).
    ``q_hat``: multiplier on ``std_raw`` (> 0). ``n``: calibration samples used (``>= 0``).
    ``coverage_joint``: empirical joint coverage in [0, 1], or ``None``.
    ``coverage_per_state``: shape (6,) per-state coverage, each in [0, 1], or ``None``.
    ``mode``: ``"split"`` (split conformal), ``"aci"`` (adaptive conformal inference) or
    ``"dtaci"`` (a mixture of ACI step sizes).
    ``horizon_edges_s`` / ``q_hat_by_horizon``: the q̂ for an estimate whose last HF state is
    ``h`` s old (``hf_age_s``), from the bin ``edges[b] <= h < edges[b+1]`` (the last open),
    calibrated on the calibrator's own HF-withheld denials. Both absent (until one has run):
    ``q_hat`` serves every horizon.
    """

    version: NonNegInt
    alpha: Annotated[float, Field(gt=0, lt=1)]
    q_hat: PosFloat
    n: NonNegInt
    coverage_joint: UnitFloat | None = None
    coverage_per_state: Annotated[tuple[UnitFloat, ...], _shaped(6)] | None = None
    mode: Literal["split", "aci", "dtaci"]
    horizon_edges_s: tuple[NonNegFloat, ...] | None = Field(None, max_length=32)
    q_hat_by_horizon: tuple[PosFloat, ...] | None = Field(None, max_length=32)
    sig: Signature | None = Field(None, description="the calibrator's signature (see Signature)")

    @model_validator(mode="after")
    def _horizons(self) -> Quantile:
        e, q = self.horizon_edges_s, self.q_hat_by_horizon
        if (e is None) != (q is None):
            raise ValueError("horizon_edges_s and q_hat_by_horizon come together")
        if e is not None and q is not None:
            if len(e) != len(q) or not e:
                raise ValueError("one q_hat_by_horizon per horizon edge")
            steps = zip(e, e[1:], strict=False)
            if e[0] != 0.0 or any(not math.isfinite(b) or b <= a for a, b in steps):
                raise ValueError("horizon_edges_s must start at 0 and increase")
            if not all(math.isfinite(v) for v in q):
                raise ValueError("q_hat_by_horizon must be finite")
        return self

    def q_hat_at(self, horizon_s: float | None) -> float:
        """The q̂ for an estimate whose last HF state is ``horizon_s`` old (None: ``q_hat``)."""
        e, q = self.horizon_edges_s, self.q_hat_by_horizon
        if e is None or q is None or horizon_s is None or not math.isfinite(horizon_s):
            return self.q_hat
        b = 0
        while b + 1 < len(e) and horizon_s >= e[b + 1]:
            b += 1
        return q[b]


SIGNED_KINDS: dict[type[Message], str] = {Weights: "weights", Quantile: "quantile"}
"""Messages that carry a :class:`Signature`, and the kind (domain) tag each is signed under."""


def signed_bytes(msg: Weights | Quantile, key_id: str, run_id: str) -> bytes:
    """The exact bytes a model message's signature covers.

    ``b"mfrpinp-sig-v1\\0" + kind + b"\\0"`` (kind: ``weights`` or ``quantile``, so a quantile's
    signature can never pass as a weights' one), then the UTF-8 JSON of every field of the
    message except ``sig`` — for :class:`Weights` also except ``arrays``, which its ``sha256``
    covers (the verifier checks that hash against the arrays) — plus ``key_id`` and ``run_id``,
    with sorted keys, no spaces, ASCII only. So the signature covers the content hash, version,
    stamp, fingerprint, q̂, meta and the signer's identity; changing any of them breaks it.
    """
    kind = SIGNED_KINDS.get(type(msg))
    if kind is None:
        raise TypeError(f"{type(msg).__name__} messages are not signed")
    exclude = {"sig", "arrays"} if isinstance(msg, Weights) else {"sig"}
    fields = msg.model_dump(mode="json", exclude=exclude)
    fields["key_id"], fields["run_id"] = key_id, run_id
    body = json.dumps(fields, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return b"mfrpinp-sig-v1\0" + kind.encode() + b"\0" + body.encode()


# -- health ----------------------------------------------------------------------------------


class Health(Message):
    """A service's periodic health report.

    ``service``: service name. ``status``: lifecycle state. ``uptime_s``: seconds since start
    (``>= 0``). ``counters``: name → count (``>= 0``). ``gauges``: name → finite float.
    ``info``: name → string.
    """

    service: Name
    status: Literal["ok", "degraded", "error", "starting", "stopping"]
    uptime_s: NonNegFloat
    counters: dict[str, NonNegInt] = Field(default_factory=dict)
    gauges: dict[str, float] = Field(default_factory=dict)
    info: dict[str, str] = Field(default_factory=dict)


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (Wheels, Imu, Odometry, FusedState, Estimate, Weights, Quantile, Health)
}
"""Wire type name (the class name) → message class."""

__all__ = [
    "DType",
    "Estimate",
    "FusedState",
    "Health",
    "Imu",
    "MESSAGE_TYPES",
    "Message",
    "NamedArray",
    "ODOM_SOURCES",
    "Odometry",
    "OdomSource",
    "Quantile",
    "SCHEMA_VERSION",
    "SIGNED_KINDS",
    "SUPPORTED_VERSIONS",
    "Signature",
    "Weights",
    "Wheels",
    "key_id",
    "signed_bytes",
    "weights_sha256",
]
