"""The two QoS presets of the system (DESIGN §4)."""

from __future__ import annotations

from dataclasses import dataclass

import zenoh


@dataclass(frozen=True)
class QoS:
    """Publisher QoS plus the depth of the subscriber-side queue.

    ``queue_depth`` bounds the per-subscription inbox; when it is full the *oldest* sample is
    dropped (latest wins), so a slow consumer never stalls Zenoh's threads.
    """

    name: str
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool
    queue_depth: int


# Sensor streams: never block the producer, deliver fast, newest data wins.
SENSOR = QoS("sensor", zenoh.CongestionControl.DROP, zenoh.Priority.INTERACTIVE_HIGH, True, 512)
# Replayed sensor logs: same priority, but a file can wait and recorded data must not be lost.
SENSOR_LOSSLESS = QoS(
    "sensor-lossless", zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, True, 512
)
# Bulk data (weights, quantiles, health): must arrive whole (32 MB with DROP were lost on
# loopback), and at a priority below the sensors so it never delays them.
BULK = QoS("bulk", zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_LOW, False, 16)
