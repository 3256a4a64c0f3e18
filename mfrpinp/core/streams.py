"""In-memory sensor streams: what the simulator produces, what logs hold, what replay publishes.

Every stream is a set of equal-length numpy arrays with an ``int64`` ``stamp_ns`` (measurement
time, strictly increasing within a stream). Units: rad/s, m/s², m, rad. Planar poses are
``[x, y, θ]`` with θ wrapped to (−π, π].
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, NamedTuple

import numpy as np


def _check(name: str, stamp_ns: np.ndarray, **arrays: np.ndarray | None) -> None:
    if stamp_ns.ndim != 1 or stamp_ns.dtype != np.int64:
        raise ValueError(f"{name}.stamp_ns must be a 1-D int64 array")
    if stamp_ns.size > 1 and np.any(np.diff(stamp_ns) <= 0):
        raise ValueError(f"{name}.stamp_ns must be strictly increasing")
    for key, a in arrays.items():
        if a is None:
            continue
        if a.shape[0] != stamp_ns.shape[0]:
            raise ValueError(f"{name}.{key} has {a.shape[0]} rows, stamps have {stamp_ns.shape[0]}")


@dataclass(frozen=True)
class WheelStream:
    stamp_ns: np.ndarray  # [N] int64
    omega: np.ndarray  # [N, 2] float64, [ω_L, ω_R] rad/s (measured by the encoders)
    # A wheel odometry's own body twist [u, v, θ̇] (m/s, m/s, rad/s) and its covariance, when
    # the log has one (nav_msgs/Odometry); ``omega`` is then derived from it (g1 inverted).
    twist: np.ndarray | None = None  # [N, 3], or None
    twist_cov: np.ndarray | None = None  # [N, 3, 3], or None

    def __post_init__(self) -> None:
        _check("wheels", self.stamp_ns, omega=self.omega, twist=self.twist, cov=self.twist_cov)
        if (self.twist is None) != (self.twist_cov is None):
            raise ValueError("wheels.twist and wheels.twist_cov come together")


@dataclass(frozen=True)
class ImuStream:
    """IMU samples in the body frame. A log without an IMU holds an empty stream (N = 0): the
    filters then run without it and the model's IMU features are masked (``imu_valid`` 0)."""

    stamp_ns: np.ndarray  # [N] int64
    gyro: np.ndarray  # [N, 3] rad/s, body frame
    accel: np.ndarray  # [N, 3] m/s², specific force (gravity included, z ≈ +9.81 at rest)
    mag: np.ndarray | None = None  # [N, 3] normalised field, body frame; None when absent
    # Body yaw [rad] from the IMU's own orientation estimate (sensor_msgs/Imu.orientation,
    # mounting applied), or None; a heading measurement like ``mag``'s.
    yaw: np.ndarray | None = None  # [N]

    def __post_init__(self) -> None:
        _check("imu", self.stamp_ns, gyro=self.gyro, accel=self.accel, mag=self.mag, yaw=self.yaw)

    @staticmethod
    def empty() -> ImuStream:
        """The stream of a log that has no IMU."""
        return ImuStream(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))


@dataclass(frozen=True)
class OdomStream:
    """A high-fidelity odometry source (LiDAR ICP or visual odometry)."""

    source: str  # "icp" | "vo"
    stamp_ns: np.ndarray  # [N] int64
    pose: np.ndarray  # [N, 3] [x, y, θ] in the odometry frame
    pose_cov: np.ndarray  # [N, 3, 3]
    twist: np.ndarray | None = None  # [N, 3] body [u, v, θ̇], or None
    twist_cov: np.ndarray | None = None  # [N, 3, 3], or None

    def __post_init__(self) -> None:
        _check(
            self.source,
            self.stamp_ns,
            pose=self.pose,
            pose_cov=self.pose_cov,
            twist=self.twist,
            twist_cov=self.twist_cov,
        )


@dataclass(frozen=True)
class TruthStream:
    stamp_ns: np.ndarray  # [N] int64
    state: np.ndarray  # [N, 6] true [x, y, θ, ẋ, ẏ, θ̇] in the inertial frame
    friction: np.ndarray | None = None  # [N] terrain friction multiplier (simulator only)

    def __post_init__(self) -> None:
        _check("truth", self.stamp_ns, state=self.state, friction=self.friction)


class FusedStream(NamedTuple):
    """Fused (ground-truth filter) states: unpacks as ``stamp_ns, state, cov``."""

    stamp_ns: np.ndarray  # [N] int64
    state: np.ndarray  # [N, 6] [x, y, θ, ẋ, ẏ, θ̇] inertial
    cov: np.ndarray  # [N, 6, 6]


SENSOR_STREAMS = ("wheels", "imu", "icp", "vo")


@dataclass(frozen=True)
class Event:
    """One sensor sample of a log: its stamp, stream name and row index in that stream."""

    stamp_ns: int
    stream: str  # one of SENSOR_STREAMS
    index: int


@dataclass(frozen=True)
class SensorLog:
    """A whole recording: sensor streams, optional truth and free-form metadata."""

    wheels: WheelStream
    imu: ImuStream
    icp: OdomStream | None = None
    vo: OdomStream | None = None
    truth: TruthStream | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        """Number of samples per present stream."""
        out = {"wheels": len(self.wheels.stamp_ns), "imu": len(self.imu.stamp_ns)}
        for name in ("icp", "vo", "truth"):
            s = getattr(self, name)
            if s is not None:
                out[name] = len(s.stamp_ns)
        return out

    def withheld(self, stream: str, start_ns: int, end_ns: int) -> SensorLog:
        """A copy with ``stream``'s samples stamped in ``[start_ns, end_ns)`` removed.

        Used to make HF-denied segments (e.g. ICP withheld for 30 s) from a full log.
        """
        s = getattr(self, stream)
        if s is None:
            return self
        keep = (s.stamp_ns < start_ns) | (s.stamp_ns >= end_ns)
        n = len(s.stamp_ns)
        kw = {
            f.name: (v[keep] if isinstance(v, np.ndarray) and v.shape[:1] == (n,) else v)
            for f in fields(s)
            for v in [getattr(s, f.name)]
        }
        return replace(self, **{stream: type(s)(**kw)})

    @property
    def has_imu(self) -> bool:
        return len(self.imu.stamp_ns) > 0

    def span_ns(self) -> tuple[int, int]:
        """First and last stamp of the wheels and IMU (the IMU may be empty)."""
        ends = [self.wheels.stamp_ns] + ([self.imu.stamp_ns] if self.has_imu else [])
        return min(int(a[0]) for a in ends), max(int(a[-1]) for a in ends)

    def start_ns(self) -> int:
        return self.span_ns()[0]

    def duration_s(self) -> float:
        t0, t1 = self.span_ns()
        return (t1 - t0) * 1e-9


def merged_events(log: SensorLog, streams: tuple[str, ...] = SENSOR_STREAMS) -> list[Event]:
    """All samples of the named streams of ``log`` in stamp order (ties keep ``streams``' order)."""
    stamps, order, idx = [], [], []
    for k, name in enumerate(streams):
        s = getattr(log, name)
        if s is None:
            continue
        n = len(s.stamp_ns)
        stamps.append(s.stamp_ns)
        order.append(np.full(n, k))
        idx.append(np.arange(n))
    t, o, i = (np.concatenate(a) for a in (stamps, order, idx))
    perm = np.lexsort((o, t))
    return [Event(int(t[j]), streams[int(o[j])], int(i[j])) for j in perm]
