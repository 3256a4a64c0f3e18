"""The robot's physical parameters (paper Table I) and the system's rates."""

from __future__ import annotations

from pydantic import Field

from mfrpinp.config.base import _Section


class RobotParams(_Section):
    """Physical parameters used by the physics priors g1/g2 (paper Table I defaults)."""

    m: float = Field(10.7, gt=0, description="mass [kg]")
    r_w: float = Field(0.034, gt=0, description="wheel radius [m]")
    L: float = Field(0.288, gt=0, description="track width, wheel to wheel [m]")
    I_z: float = Field(4.35, gt=0, description="yaw moment of inertia [kg m^2]")
    C_t: float = Field(15.0, gt=0, description="longitudinal traction gain [N s/m]")
    C_alpha: float = Field(11.5, gt=0, description="lateral slip gain [N s/m]")
    g2_substeps: int = Field(
        4, ge=1, le=100, description="explicit sub-steps per g2 step (stability for large dt)"
    )


class RatesConfig(_Section):
    """Nominal sensor rates [Hz]."""

    wheels_hz: float = Field(50.0, gt=0, le=2000)
    imu_hz: float = Field(50.0, gt=0, le=2000)
    icp_hz: float = Field(10.0, gt=0, le=200)
    vo_hz: float = Field(5.0, gt=0, le=200)
    health_hz: float = Field(1.0, gt=0, le=50)
    clock_reset_s: float = Field(
        2.0,
        gt=0,
        le=3600,
        description="a sensor stamp this far behind the newest means its source restarted "
        "(a log replayed from the start, a driver's clock reset): the estimators start afresh "
        "instead of dropping everything as stale until the clock catches up [s]",
    )
