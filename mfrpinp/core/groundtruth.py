"""Ground-truth fusion: raw sensor samples in, fused states on a fixed output grid out.

Pure (no I/O, no clock): the groundtruth service and ``mfrpinp groundtruth --log`` both drive
:class:`GroundTruthFuser`, so online and offline fusion are the same code.

Output timing follows measurement stamps, never the wall clock: outputs are due on a fixed grid
of period ``1 / output_hz`` (the first tick at the first fused stamp rounded up to the grid). A
tick is emitted when the first sample stamped after it arrives, *before* that sample is fused:
the output is the filter state predicted to the tick from every sample stamped ≤ tick. It is
*peeked* (filter time does not move), so the next sample is fused at its own stamp. A sample
arriving late for a tick already emitted is still fused (within the UKF's late tolerance) and
counts from the next tick on. No output is extrapolated more than ``max_output_gap_s`` past the
last fused data: during a total sensor blackout the output stops instead of inventing states.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.physics import wheel_twist
from mfrpinp.core.stream_clock import Tick, classify, reset_ns
from mfrpinp.core.streams import FusedStream, SensorLog, merged_events
from mfrpinp.core.ukf import FusionOutcome, InertialEstimate, PlanarUkf
from mfrpinp.core.units import NS as _NS


def mag_heading(mag: Sequence[float]) -> float:
    """Heading [rad] from a body-frame magnetometer reading, for a world field along +x.

    A level robot with yaw θ sees ``m_b = [cos θ, −sin θ, ·]``, so ``θ = atan2(−m_y, m_x)``.
    """
    return math.atan2(-float(mag[1]), float(mag[0]))


class GroundTruthFuser:
    """Feeds a :class:`PlanarUkf` with wheel, IMU and odometry samples; emits grid outputs.

    Each ``feed_*`` returns the outputs that became due, as ``InertialEstimate`` (stamp,
    mean [6], cov [6, 6]). Streams not in ``cfg.groundtruth.sources`` are counted and ignored.
    """

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.ukf = PlanarUkf(cfg.ukf)
        self.sources = set(cfg.groundtruth.sources)
        self.period_ns = int(round(_NS / cfg.groundtruth.output_hz))
        self.max_gap_ns = int(cfg.groundtruth.max_output_gap_s * _NS)
        self._hold_ns = int(1.5 * _NS / cfg.rates.wheels_hz) if cfg.groundtruth.hold_wheels else 0
        self._measured_twist = cfg.groundtruth.wheel_odometry == "twist"
        self._last_wheels: tuple[int, np.ndarray] | None = None
        self.held = 0
        self._next_tick: int | None = None
        self._last_used_ns: int | None = None
        self.last_hf_ns: int | None = None  # stamp of the newest ICP/VO pose fused
        self.skipped: dict[str, int] = {}
        self.clock_resets = 0
        self._reset_ns = reset_ns(cfg)

    def _check_clock(self, t_ns: int) -> None:
        """A stamp ``rates.clock_reset_s`` behind the filter means the sources restarted (a log
        replayed again, a driver's clock reset; :mod:`mfrpinp.core.stream_clock`): start a fresh
        filter instead of rejecting every sample as out of order until the old clock is caught
        up. A smaller step back is left to the UKF (its late tolerance, its out_of_order
        count): the reference is the filter's time, which only fused samples move."""
        if classify(t_ns, self.ukf.time_ns, self._reset_ns, equal_is_new=True) is not Tick.RESTART:
            return
        self.ukf = PlanarUkf(self.cfg.ukf)
        self._last_wheels, self._next_tick, self._last_used_ns = None, None, None
        # The old time line's newest pose lies in the new one's future: kept, every output for
        # as long as the jump would pass as high fidelity without a pose.
        self.last_hf_ns = None
        self.clock_resets += 1

    # -- inputs --------------------------------------------------------------------------
    def feed_wheels(
        self,
        t_ns: int,
        omega: Sequence[float],
        twist: Sequence[float] | None = None,
        twist_cov: np.ndarray | Sequence[Sequence[float]] | None = None,
    ) -> list[InertialEstimate]:
        """``omega`` = [ω_L, ω_R] rad/s, converted to (v, θ̇) with the robot's g1 kinematics.

        With ``groundtruth.wheel_odometry: twist`` and a wheel odometry's own body ``twist``
        ``[u, v, θ̇]`` with its ``[3, 3]`` covariance, that twist is fused instead (as
        robot_localization fuses an odometry's twist): its vy and covariances are kept.
        """
        if not self._wanted("wheels"):
            return []
        self._check_clock(t_ns)
        omega = np.asarray(omega, dtype=float)
        if np.all(np.isfinite(omega)):
            self._last_wheels = (t_ns, omega)
        outs = self.due_before(t_ns)
        if twist is not None and twist_cov is not None and self._measured_twist:
            outcome = self.ukf.update_twist("wheels", t_ns, twist, np.asarray(twist_cov))
        else:
            v, w = wheel_twist(omega, self.cfg.robot)
            outcome = self.ukf.update_wheel_twist("wheels", t_ns, float(v), float(w))
        self._used(t_ns, outcome)
        return outs

    def feed_imu(
        self,
        t_ns: int,
        gyro: Sequence[float],
        accel: Sequence[float],
        mag: Sequence[float] | None = None,
        yaw: float | None = None,
    ) -> list[InertialEstimate]:
        """Body-frame gyro [rad/s] and specific force [m/s²]; a heading from the IMU's own
        orientation (``yaw`` [rad]) or else from its magnetometer (``mag``), fused when
        ``ukf.sensors.imu.fuse`` selects yaw."""
        if not self._wanted("imu"):
            return []
        self._check_clock(t_ns)
        if yaw is None and mag is not None:
            yaw = mag_heading(mag)
        outs = self._hold(t_ns) + self.due_before(t_ns)
        self._used(t_ns, self.ukf.update_imu("imu", t_ns, gyro=gyro, accel=accel, yaw=yaw))
        return outs

    def feed_odom(
        self,
        source: str,
        t_ns: int,
        pose: Sequence[float],
        pose_cov: np.ndarray | Sequence[Sequence[float]],
    ) -> list[InertialEstimate]:
        """A pose ``[x, y, θ]`` with its ``[3, 3]`` covariance from ICP or VO."""
        if not self._wanted(source):
            return []
        self._check_clock(t_ns)
        outs = self._hold(t_ns) + self.due_before(t_ns)
        outcome = self.ukf.update_pose(source, t_ns, pose, np.asarray(pose_cov))
        self._used(t_ns, outcome)
        if outcome.used or outcome.status == "seeded":
            self.last_hf_ns = max(t_ns, self.last_hf_ns or t_ns)
        return outs

    def is_high_fidelity(self, t_ns: int) -> bool:
        """Whether an output stamped ``t_ns`` holds LiDAR/VO information: an ICP/VO pose was
        fused at most ``groundtruth.hf_fresh_s`` before it. Otherwise the filter runs on the
        encoders and IMU alone (HF denied), and its output is no ground truth."""
        last = self.last_hf_ns
        return last is not None and t_ns - last <= self.cfg.groundtruth.hf_fresh_s * _NS

    def _hold(self, t_ns: int) -> list[InertialEstimate]:
        """Re-fuse the last wheel reading at ``t_ns`` when the encoders have been silent."""
        if not self._hold_ns or self._last_wheels is None or "wheels" not in self.sources:
            return []
        t_last, omega = self._last_wheels
        if t_ns - t_last < self._hold_ns:
            return []
        self.held += 1
        return self.feed_wheels(t_ns, omega)

    # -- outputs -------------------------------------------------------------------------
    def _wanted(self, source: str) -> bool:
        if source in self.sources:
            return True
        self.skipped[source] = self.skipped.get(source, 0) + 1
        return False

    def _used(self, t_ns: int, outcome: FusionOutcome) -> None:
        if not (outcome.used or outcome.status == "seeded"):
            return
        self._last_used_ns = max(t_ns, self._last_used_ns or t_ns)
        if self._next_tick is None:
            self._next_tick = -(-t_ns // self.period_ns) * self.period_ns

    def due_before(self, t_ns: int) -> list[InertialEstimate]:
        """Outputs for every grid tick strictly before ``t_ns`` not yet emitted.

        Called before a sample stamped ``t_ns`` is fused, so each output is the filter state
        predicted (without moving filter time) from data stamped ≤ its tick. Ticks more than
        ``max_output_gap_s`` past the last used measurement are skipped, not invented.
        """
        out: list[InertialEstimate] = []
        if self._next_tick is None or self._last_used_ns is None or self.ukf.time_ns is None:
            return out
        while self._next_tick < t_ns:
            tick = self._next_tick
            self._next_tick += self.period_ns
            if tick - self._last_used_ns > self.max_gap_ns or tick < self.ukf.time_ns:
                continue
            out.append(self.ukf.peek(tick))
        return out

    def counters(self) -> dict[str, int]:
        """Flat health counters: accepted, gated, rejected, out_of_order (total and per sensor)."""
        flat: dict[str, int] = {}
        totals = {"accepted": 0, "gated": 0, "rejected": 0, "out_of_order": 0}
        for name, c in self.ukf.counters().items():
            if name.startswith("_") or not isinstance(c, dict):
                continue
            vals = {
                "accepted": int(c.get("accepted", 0)),
                "gated": int(c.get("gated", 0)),
                "rejected": int(c.get("rejected_total", 0)),
                "out_of_order": int(c.get("out_of_order", 0)),
            }
            for k, v in vals.items():
                flat[f"{name}.{k}"] = v
                totals[k] += v
        flat.update(totals)
        for name, n in self.skipped.items():
            flat[f"{name}.not_fused"] = n
        flat["wheels.held"] = self.held
        flat["clock_resets"] = self.clock_resets
        return flat


def fuse_log(log: SensorLog, cfg: Config) -> FusedStream:
    """Run the ground-truth filter over a whole log, in stamp order.

    Returns the fused states on the output grid (``cfg.groundtruth.output_hz``).
    """
    fuser = GroundTruthFuser(cfg)
    stamps: list[int] = []
    means: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    for ev in merged_events(log):
        i, t = ev.index, ev.stamp_ns
        if ev.stream == "wheels":
            w = log.wheels
            tw = None if w.twist is None else w.twist[i]
            tw_cov = None if w.twist_cov is None else w.twist_cov[i]
            outs = fuser.feed_wheels(t, w.omega[i], tw, tw_cov)
        elif ev.stream == "imu":
            imu = log.imu
            mag = None if imu.mag is None else imu.mag[i]
            yaw = None if imu.yaw is None else float(imu.yaw[i])
            outs = fuser.feed_imu(t, imu.gyro[i], imu.accel[i], mag, yaw)
        else:
            odom = getattr(log, ev.stream)
            outs = fuser.feed_odom(ev.stream, t, odom.pose[i], odom.pose_cov[i])
        for o in outs:
            stamps.append(o.stamp_ns)
            means.append(o.mean)
            covs.append(o.cov)
    if not stamps:
        raise ValueError("the log produced no fused state (no usable sensor data)")
    return FusedStream(np.asarray(stamps, dtype=np.int64), np.stack(means), np.stack(covs))
