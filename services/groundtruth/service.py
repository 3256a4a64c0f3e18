"""groundtruth service: fuses the sensor streams with the UKF, publishes state/groundtruth.

A thin adapter: subscribe, validate (the schemas do), hand to :class:`GroundTruthFuser`, publish
what comes out on its fixed 50 Hz output grid. All fusion logic lives in the core.
"""

from __future__ import annotations

import logging
import threading

import numpy as np
from pydantic import ValidationError

from mfrpinp.bus.qos import SENSOR
from mfrpinp.bus.service import ServiceRuntime
from mfrpinp.config import Config
from mfrpinp.core.groundtruth import GroundTruthFuser
from mfrpinp.core.hf_drift import Odometer
from mfrpinp.core.reorder import ReorderBuffer
from mfrpinp.core.stream_clock import reset_ns
from mfrpinp.core.ukf import InertialEstimate
from mfrpinp.core.units import NS
from mfrpinp.schemas import FusedState, Imu, Odometry, Wheels

log = logging.getLogger(__name__)


def source_label(cfg: Config) -> str:
    """``ukf`` for the full fusion, ``ukf-lf`` when only encoders and IMU are fused."""
    return "ukf" if set(cfg.groundtruth.sources) & {"icp", "vo"} else "ukf-lf"


def run(cfg: Config, install_signals: bool = True) -> int:
    fuser = GroundTruthFuser(cfg)
    reorder = ReorderBuffer(int(cfg.groundtruth.reorder_s * NS), reset_ns(cfg))
    lock = threading.Lock()  # the health thread reads counters while the dispatcher fuses
    label = source_label(cfg)
    with ServiceRuntime(cfg, "groundtruth", install_signals=install_signals) as rt:
        pub = rt.bus.publisher(rt.keys.groundtruth, SENSOR)
        seq = 0
        odometer = Odometer()  # distance travelled: consumers grow the HF drift with it

        def publish(outs: list[InertialEstimate]) -> None:
            nonlocal seq
            for o in outs:
                try:
                    msg = FusedState(
                        stamp_ns=o.stamp_ns,
                        seq=seq,
                        mean=o.mean,
                        cov=0.5 * (o.cov + o.cov.T),
                        # A full-sensor filter with no LiDAR/VO pose for hf_fresh_s is an
                        # encoders+IMU filter for now: say so (consumers skip it as truth).
                        source=label if fuser.is_high_fidelity(o.stamp_ns) else "ukf-lf",
                        distance_m=odometer.add(o.stamp_ns, o.mean),
                    )
                except ValidationError:
                    # The UKF guarantees finite SPD state; if that ever breaks we refuse to
                    # publish it rather than spread NaN downstream.
                    rt.bus.counters.inc("output_refused")
                    log.error("refusing to publish a non-finite/invalid state at %d", o.stamp_ns)
                    continue
                pub.put(msg)
                seq += 1

        def feed(kind: str, m) -> list[InertialEstimate]:
            if kind == "wheels":
                return fuser.feed_wheels(m.stamp_ns, m.omega, m.twist, m.twist_cov)
            if kind == "imu":
                return fuser.feed_imu(m.stamp_ns, m.gyro, m.accel, m.mag, m.yaw)
            return fuser.feed_odom(kind, m.stamp_ns, m.pose, np.asarray(m.pose_cov))

        def handler(kind: str):
            # The key, not the payload's `source` field, says which sensor an odometry is.
            def on_sample(m, _k: str) -> None:
                outs: list[InertialEstimate] = []
                with lock:
                    for _, (k, msg) in reorder.push(m.stamp_ns, (kind, m)):
                        outs += feed(k, msg)
                publish(outs)

            return on_sample

        def counters() -> dict[str, int]:
            with lock:
                c = {f"ukf.{k}": v for k, v in fuser.counters().items()}
                c["reorder.too_late"] = reorder.too_late
                c["reorder.restarts"] = reorder.restarts
                return c

        rt.bus.subscribe(rt.keys.wheels, Wheels, handler("wheels"), SENSOR)
        rt.bus.subscribe(rt.keys.imu, Imu, handler("imu"), SENSOR)
        for source in ("icp", "vo"):
            rt.bus.subscribe(rt.keys.odom(source), Odometry, handler(source), SENSOR)
        rt.extra_counters.append(counters)
        rt.info.update({"sources": ",".join(cfg.groundtruth.sources), "label": label})
        rt.status = "ok"
        log.info(
            "groundtruth: fusing %s at %g Hz", cfg.groundtruth.sources, cfg.groundtruth.output_hz
        )
        rt.stop.wait()
    return 0
