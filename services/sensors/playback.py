"""Turn a :class:`SensorLog` into a time-ordered sequence of wire messages.

Pure: no Zenoh, no clock. The service paces these events against wall time.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from mfrpinp.core.streams import SENSOR_STREAMS, Event, SensorLog, merged_events
from mfrpinp.schemas import FusedState, Imu, Keys, Odometry, Wheels

# The simulator's truth is published too (on sim/truth) for dashboards and evaluation.
STREAMS = (*SENSOR_STREAMS, "truth")


def message(log: SensorLog, ev: Event, seq: int, stamp_offset_ns: int = 0) -> Any:
    """The schema message for one event (``seq`` is the per-stream sequence number)."""
    t = ev.stamp_ns + stamp_offset_ns
    i = ev.index
    if ev.stream == "wheels":
        w = log.wheels
        return Wheels(
            stamp_ns=t,
            seq=seq,
            omega=tuple(w.omega[i]),
            twist=None if w.twist is None else w.twist[i],
            twist_cov=None if w.twist_cov is None else w.twist_cov[i],
        )
    if ev.stream == "imu":
        imu = log.imu
        mag = None if imu.mag is None else imu.mag[i]
        yaw = None if imu.yaw is None else float(imu.yaw[i])
        return Imu(stamp_ns=t, seq=seq, gyro=imu.gyro[i], accel=imu.accel[i], mag=mag, yaw=yaw)
    if ev.stream == "truth":
        # Truth has no covariance; a tiny diagonal keeps the FusedState contract (SPD).
        return FusedState(
            stamp_ns=t, seq=seq, mean=log.truth.state[i], cov=np.eye(6) * 1e-12, source="sim-truth"
        )
    odom = getattr(log, ev.stream)
    return Odometry(
        stamp_ns=t,
        seq=seq,
        source=odom.source,
        pose=odom.pose[i],
        pose_cov=odom.pose_cov[i],
        twist=None if odom.twist is None else odom.twist[i],
        twist_cov=None if odom.twist_cov is None else odom.twist_cov[i],
    )


def key_for(keys: Keys, stream: str) -> str:
    if stream == "wheels":
        return keys.wheels
    if stream == "imu":
        return keys.imu
    if stream == "truth":
        return keys.sim_truth
    return keys.odom(stream)


def iter_messages(
    log: SensorLog, keys: Keys, stamp_offset_ns: int = 0
) -> Iterator[tuple[int, str, Any]]:
    """Yield ``(stamp_ns, key, message)`` in stamp order, with per-stream sequence numbers."""
    seqs = dict.fromkeys(STREAMS, 0)
    for ev in merged_events(log, STREAMS):
        yield (
            ev.stamp_ns + stamp_offset_ns,
            key_for(keys, ev.stream),
            message(log, ev, seqs[ev.stream], stamp_offset_ns),
        )
        seqs[ev.stream] += 1
