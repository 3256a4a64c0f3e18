"""Configuration of the ground-truth UKF (pydantic v2, same style as :mod:`mfrpinp.config`).

Not yet hooked into the root :class:`mfrpinp.config.Config`; the intended place is a ``ukf``
section (``Config.ukf: UkfConfig = UkfConfig()``).

Sensors are configured robot_localization-style: each has a 15-boolean ``fuse`` vector over

    x y z roll pitch yaw vx vy vz vroll vpitch vyaw ax ay az

(:data:`RL_COMPONENTS`). The filter is planar: in ``two_d_mode`` (the default) the z, roll,
pitch, vz, vroll, vpitch and az flags are ignored, as robot_localization does; with
``two_d_mode=False`` a configuration that asks for any of them is refused, so a 3-D
configuration is never silently degraded.

Units everywhere: m, rad, s, m/s, rad/s, m/s². Noise "std" fields are 1-sigma in those units;
process noise fields are *variance rates* (variance per second), multiplied by ``dt`` at each
prediction (robot_localization's convention).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: robot_localization's 15 state components, in its order.
RL_COMPONENTS: tuple[str, ...] = (
    "x",
    "y",
    "z",
    "roll",
    "pitch",
    "yaw",
    "vx",
    "vy",
    "vz",
    "vroll",
    "vpitch",
    "vyaw",
    "ax",
    "ay",
    "az",
)
#: The components a planar filter can fuse; the others are the "3-D" ones.
PLANAR_COMPONENTS: tuple[str, ...] = ("x", "y", "yaw", "vx", "vy", "vyaw", "ax", "ay")
THREE_D_COMPONENTS: tuple[str, ...] = tuple(c for c in RL_COMPONENTS if c not in PLANAR_COMPONENTS)


def fuse_vector(*names: str) -> tuple[bool, ...]:
    """The 15-boolean vector with exactly the named components set, e.g. ``fuse_vector("x")``."""
    unknown = set(names) - set(RL_COMPONENTS)
    if unknown:
        raise ValueError(f"unknown components {sorted(unknown)}; expected {RL_COMPONENTS}")
    return tuple(c in names for c in RL_COMPONENTS)


def _std_vector(**stds: float) -> tuple[float, ...]:
    return tuple(float(stds.get(c, 1.0)) for c in RL_COMPONENTS)


class _Section(BaseModel):
    # Mirrors mfrpinp.config.base._Section: unknown keys are typos, values are immutable.
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class PlanarStateValues(_Section):
    """One non-negative number per internal state component ``[x, y, yaw, vx, vy, vyaw, ax, ay]``.

    Velocities and accelerations are body-frame (vx forward, vy left). Used for process-noise
    variance rates (unit²/s) and for initial variances (unit²).
    """

    x: float = Field(ge=0)
    y: float = Field(ge=0)
    yaw: float = Field(ge=0)
    vx: float = Field(ge=0)
    vy: float = Field(ge=0)
    vyaw: float = Field(ge=0)
    ax: float = Field(ge=0)
    ay: float = Field(ge=0)

    def as_tuple(self) -> tuple[float, ...]:
        return (self.x, self.y, self.yaw, self.vx, self.vy, self.vyaw, self.ax, self.ay)


class SensorFusionConfig(_Section):
    """How one sensor topic is fused (robot_localization's per-sensor parameters, plus fixes).

    ``fuse`` picks the measured components (see :data:`RL_COMPONENTS`). ``noise_std`` is used
    for components whose measurement carries no covariance; a supplied covariance is multiplied
    by ``covariance_scale``. Variances below ``min_variance`` are raised to it (zero variance
    would make the filter certain and singular); negative or non-finite ones are rejected.
    """

    fuse: tuple[bool, ...] = Field(
        description="15 booleans: x y z roll pitch yaw vx vy vz vroll vpitch vyaw ax ay az "
        "(or a list of those names)"
    )
    noise_std: tuple[float, ...] = Field(
        _std_vector(),
        description="15 1-sigma noises used when a measurement has no covariance [SI units] "
        "(or a mapping name -> std; others 1.0)",
    )
    covariance_scale: float = Field(1.0, gt=0, description="multiplier on supplied covariances")
    min_variance: float = Field(1e-6, gt=0, description="variance floor [unit^2]")
    mahalanobis_threshold: float | None = Field(
        None,
        gt=0,
        description="reject if sqrt(y^T S^-1 y) exceeds this (in sigmas); None = no gating",
    )
    reset_after_gated: int | None = Field(
        None,
        ge=1,
        description="after this many consecutive gated measurements, re-initialise the measured "
        "components from the next one (recovers from a filter that diverged); None = never",
    )
    timeout_s: float = Field(0.5, gt=0, description="silent for longer than this -> stale")
    relative: bool = Field(
        False,
        description="pose/heading sensors: the first measurement is aligned with the filter's "
        "current pose; later ones are fused through that fixed offset",
    )
    differential: bool = Field(
        False,
        description="pose sensors: consecutive poses are differenced into a body twist; the "
        "x/y/yaw flags then select vx/vy/vyaw",
    )

    @field_validator("fuse", mode="before")
    @classmethod
    def _names_to_flags(cls, v: object) -> object:
        # YAML convenience: ``fuse: [x, y, yaw]`` means those components.
        if isinstance(v, list | tuple) and v and all(isinstance(c, str) for c in v):
            return fuse_vector(*v)
        return v

    @field_validator("noise_std", mode="before")
    @classmethod
    def _mapping_to_stds(cls, v: object) -> object:
        # YAML convenience: ``noise_std: {x: 0.05, yaw: 0.02}``; unnamed components get 1.0.
        if isinstance(v, dict):
            unknown = set(v) - set(RL_COMPONENTS)
            if unknown:
                raise ValueError(f"unknown components {sorted(unknown)}")
            return _std_vector(**v)
        return v

    @field_validator("fuse")
    @classmethod
    def _fifteen_flags(cls, v: tuple[bool, ...]) -> tuple[bool, ...]:
        if len(v) != 15:
            raise ValueError(
                f"fuse must have 15 booleans ({' '.join(RL_COMPONENTS)}), got {len(v)}"
            )
        return v

    @field_validator("noise_std")
    @classmethod
    def _fifteen_stds(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) != 15:
            raise ValueError(f"noise_std must have 15 values, got {len(v)}")
        if any(not (s >= 0 and s < float("inf")) for s in v):
            raise ValueError("noise_std values must be finite and >= 0")
        return v

    @model_validator(mode="after")
    def _modes_make_sense(self) -> SensorFusionConfig:
        if not any(self.fuse):
            raise ValueError("fuse selects no component; remove the sensor instead")
        if self.relative and self.differential:
            raise ValueError("a sensor is either relative or differential, not both")
        return self

    def fused(self, name: str) -> bool:
        """Whether component ``name`` (one of :data:`RL_COMPONENTS`) is selected."""
        return self.fuse[RL_COMPONENTS.index(name)]


def _default_sensors() -> dict[str, SensorFusionConfig]:
    # Defaults for the simulated 50 Hz skid-steer robot (sensors/wheels, imu, odom/icp, odom/vo).
    return {
        # Wheel twist: forward speed and yaw rate from the encoders, plus the nonholonomic
        # pseudo-measurement vy = 0. Skid-steer slip makes all three poor: wheel speed is not
        # ground speed, and pushes slide the robot sideways. With tight stds (0.05 m/s) the
        # filter grew overconfident, gated good ICP poses after a push and drifted 0.5 m; on
        # two 120 s sim logs vx 0.4 / vy 0.5 gave the lowest error (position RMSE 0.105 ->
        # 0.034 m, velocity 0.09 -> 0.04 m/s).
        "wheels": SensorFusionConfig(
            fuse=fuse_vector("vx", "vy", "vyaw"),
            noise_std=_std_vector(vx=0.4, vy=0.5, vyaw=0.2),
            timeout_s=0.1,
        ),
        # IMU: gyro yaw rate and planar accelerations (level ground, gravity on z). The
        # magnetometer heading is off by default (hard-iron distortion); enable "yaw" to use it.
        "imu": SensorFusionConfig(
            fuse=fuse_vector("vyaw", "ax", "ay"),
            noise_std=_std_vector(yaw=0.05, vyaw=0.02, ax=0.1, ay=0.1),
            timeout_s=0.1,
        ),
        # LiDAR ICP at 10 Hz: the absolute pose source, gated against outliers.
        "icp": SensorFusionConfig(
            fuse=fuse_vector("x", "y", "yaw"),
            noise_std=_std_vector(x=0.05, y=0.05, yaw=0.02),
            mahalanobis_threshold=5.0,
            reset_after_gated=20,
            timeout_s=0.5,
        ),
        # Stereo VO at 5 Hz: drifts in its own frame, so fused differentially (as a twist).
        "vo": SensorFusionConfig(
            fuse=fuse_vector("x", "y", "yaw"),
            noise_std=_std_vector(x=0.05, y=0.05, yaw=0.02),
            mahalanobis_threshold=5.0,
            timeout_s=1.0,
            differential=True,
        ),
    }


class UkfConfig(_Section):
    """The ground-truth UKF: sigma points, motion model noise, timing policy and sensors.

    ``alpha, beta, kappa`` are the Merwe scaled sigma-point parameters. The defaults are
    robot_localization's (1e-3, 2, 0) so results compare directly; their central weight is
    about −1e6 for 8 states, which our angle mean handles. The price of a tiny alpha is float64
    precision: means carry a rounding error of about eps·|x|/alpha² (≈ 1e-9 relative), harmless
    for a robot but a reason to choose alpha ≈ 0.1–1 where that matters.
    """

    alpha: float = Field(1e-3, gt=0, le=1, description="sigma-point spread")
    beta: float = Field(2.0, ge=0, description="prior-distribution term (2 = Gaussian)")
    kappa: float = Field(0.0, description="secondary scaling; alpha^2 (n + kappa) must be > 0")
    two_d_mode: bool = True
    process_noise: PlanarStateValues = Field(
        PlanarStateValues(x=1e-3, y=1e-3, yaw=1e-3, vx=0.05, vy=0.01, vyaw=1.0, ax=1.0, ay=1.0),
        description="variance rates [unit^2/s], Q = diag(.) * dt",
    )
    initial_variance: PlanarStateValues = Field(
        PlanarStateValues(x=1.0, y=1.0, yaw=0.25, vx=0.25, vy=0.25, vyaw=0.25, ax=1.0, ay=1.0),
        description="variance of components not yet initialised by a measurement [unit^2]",
    )
    accel_time_constant_s: float | None = Field(
        1.0,
        gt=0,
        description="accelerations decay as first-order Gauss-Markov with this time constant "
        "(bounded when unobserved); None = constant acceleration (robot_localization)",
    )
    max_substep_s: float = Field(0.01, gt=0, le=1.0, description="RK4 step of the motion model")
    late_tolerance_s: float = Field(
        0.01,
        ge=0,
        le=1.0,
        description="a measurement up to this much older than the filter time is fused at the "
        "filter time; older ones are rejected as out of order",
    )
    eigenvalue_floor: float = Field(
        1e-12, gt=0, description="covariance repair clips eigenvalues to at least this"
    )
    sensors: dict[str, SensorFusionConfig] = Field(default_factory=_default_sensors)

    @model_validator(mode="after")
    def _check(self) -> UkfConfig:
        n = len(PLANAR_COMPONENTS)
        if self.alpha**2 * (n + self.kappa) <= 0:
            raise ValueError(f"alpha^2 (n + kappa) must be > 0 for n = {n} states")
        for name, s in self.sensors.items():
            asked = [c for c in THREE_D_COMPONENTS if s.fused(c)]
            if asked and not self.two_d_mode:
                raise ValueError(
                    f"sensor {name!r} fuses {asked}, which this planar filter cannot estimate; "
                    "set two_d_mode: true to ignore them"
                )
            if not any(s.fused(c) for c in PLANAR_COMPONENTS):
                raise ValueError(f"sensor {name!r} fuses no planar component")
            if s.differential and not any(s.fused(c) for c in ("x", "y", "yaw")):
                raise ValueError(f"sensor {name!r} is differential but fuses none of x, y, yaw")
            if s.differential:
                clash = [
                    f"{p}/{q}"
                    for p, q in (("x", "vx"), ("y", "vy"), ("yaw", "vyaw"))
                    if s.fused(p) and s.fused(q)
                ]
                if clash:
                    raise ValueError(
                        f"differential sensor {name!r} fuses both {clash}: its differenced pose "
                        "already becomes those velocities"
                    )
        return self
