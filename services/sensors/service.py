"""sensors service: publishes the simulated robot, or replays a recorded log, over Zenoh.

Paces messages by their measurement stamps against the wall clock, ``speed`` times faster than
real time. Sensor streams use the SENSOR QoS (drop, high priority, express).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from mfrpinp.bus.qos import SENSOR, SENSOR_LOSSLESS
from mfrpinp.bus.service import ServiceRuntime
from mfrpinp.config import Config
from mfrpinp.core.streams import SensorLog
from mfrpinp.services.sensors.playback import STREAMS, iter_messages, key_for

log = logging.getLogger(__name__)


def load_source(cfg: Config, source: str, duration_s: float, seed: int | None) -> SensorLog:
    """``source`` is ``"sim"`` (simulate ``duration_s`` seconds) or a path to any log that
    :func:`mfrpinp.io.logs.open_log` reads (sim ``.npz``, Warthog CSV, rosbag2, ROS 1 bag)."""
    if source == "sim":
        from mfrpinp.core.sim import simulate

        return simulate(cfg, duration_s, seed)
    from mfrpinp.io.logs import open_log

    return open_log(Path(source), cfg)


def run(
    cfg: Config,
    source: str = "sim",
    speed: float = 1.0,
    duration_s: float = 600.0,
    seed: int | None = None,
    loop: bool = False,
    restamp: bool | None = None,
    lossless: bool | None = None,
    install_signals: bool = True,
) -> int:
    """Run the service until the log ends (or forever with ``loop``) or a signal arrives.

    ``restamp``: shift stamps so the first message is "now" (default: True for the simulator,
    False for recorded logs, whose stamps are kept as recorded). ``lossless``: publish with
    BLOCK congestion control so no sample is dropped (default: True for recorded logs — a file
    can wait, and replayed data must arrive whole; False for the live simulator, whose samples
    go out with DROP like a real robot's). Returns the exit code.
    """
    if speed <= 0:
        raise ValueError("speed must be > 0")
    if source == "ros":  # live ROS 2 topics through the bridge (ros section)
        from mfrpinp.services.sensors.ros_in import run_ros

        return run_ros(cfg, install_signals)
    data = load_source(cfg, source, duration_s, seed)
    restamp = (source == "sim") if restamp is None else restamp
    lossless = (source != "sim") if lossless is None else lossless
    qos = SENSOR_LOSSLESS if lossless else SENSOR
    with ServiceRuntime(cfg, "sensors", install_signals=install_signals) as rt:
        pubs = {key_for(rt.keys, s): rt.bus.publisher(key_for(rt.keys, s), qos) for s in STREAMS}
        rt.info.update({"source": source, "speed": str(speed), "qos": qos.name})
        for what in ("bag_rejected", "bag_duplicates"):  # bad bag messages, counted
            for stream, n in data.meta.get(what, {}).items():
                rt.bus.counters.inc(f"{what}:{stream}", n)
        rt.status = "ok"
        published = 0
        lap = 0
        log.info("sensors: publishing %s (%s) at x%g", source, data.counts(), speed)
        while not rt.stop.is_set():
            first, last = data.span_ns()
            offset = (time.time_ns() - first) if restamp else lap * (last - first + 1)
            wall0 = time.monotonic()
            hf_keys = {rt.keys.odom("icp"), rt.keys.odom("vo")}
            for stamp, key, msg in iter_messages(data, rt.keys, offset):
                if key in hf_keys and cfg.sim.hf_denied((stamp - offset - first) * 1e-9):
                    rt.bus.counters.inc("hf_denied")  # the schedule of sim.deny_hf_*
                    continue
                due = wall0 + (stamp - offset - first) * 1e-9 / speed
                delay = due - time.monotonic()
                if delay > 0 and rt.stop.wait(delay):
                    break
                pubs[key].put(msg)
                published += 1
                rt.gauges["published"] = float(published)
            lap += 1
            if not loop:
                break
        rt.status = "stopping"
        log.info("sensors: stopped after %d messages", published)
    return 0
