"""Every message that travels on the bus, as a frozen pydantic v2 model: here the sensor, state
and health messages and the registry of all wire types (:data:`MESSAGE_TYPES`); the model
messages (weights, quantiles, their signatures) are in :mod:`.model_messages`, the building
blocks (schema version, shaped fields, :class:`~.fields.Message`) in :mod:`.fields`.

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

from typing import Literal, get_args

from pydantic import Field, model_validator

from .fields import (
    Cov3,
    Cov6,
    Message,
    Name,
    NonNegFloat,
    NonNegInt,
    NonNegVec3,
    NonNegVec6,
    PosFloat,
    Vec2,
    Vec3,
    Vec6,
)
from .model_messages import Quantile, Weights

OdomSource = Literal["icp", "vo", "wheel"]
ODOM_SOURCES: tuple[str, ...] = get_args(OdomSource)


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
    "Estimate",
    "FusedState",
    "Health",
    "Imu",
    "MESSAGE_TYPES",
    "ODOM_SOURCES",
    "OdomSource",
    "Odometry",
    "Wheels",
]
