"""The live view's server (``mfrpinp foxglove``, :mod:`mfrpinp.apps.liveview`): subscribes to
the robot's keys through the :class:`~mfrpinp.bus.bus.Bus` and serves them with
``foxglove-sdk`` on the topics of :mod:`mfrpinp.apps.liveview.topics`.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from mfrpinp.apps.liveview.topics import (
    CALIBRATION_SCHEMA,
    ESTIMATE_STATS_SCHEMA,
    VIEW_STATS_SCHEMA,
    topic_names,
)
from mfrpinp.bus.bus import Bus
from mfrpinp.config import Config
from mfrpinp.core.conformal import sidak_z
from mfrpinp.core.geometry import yaw_to_quaternion
from mfrpinp.core.hf_drift import world_std
from mfrpinp.core.signing import TrustedKeys, Verdict
from mfrpinp.core.units import NS
from mfrpinp.schemas import Estimate, FusedState, Keys, Quantile

log = logging.getLogger(__name__)


# -- pure helpers ----------------------------------------------------------------------------


class Trajectory:
    """The last ``max_points`` 2-D positions [m] of one source, thinned by distance.

    A point is kept only once it lies ``step_m`` or more from the last kept one, so a robot
    standing still does not push its history out. ``points()`` is shape (n, 2).
    """

    def __init__(self, max_points: int, step_m: float) -> None:
        self._pts: collections.deque[tuple[float, float]] = collections.deque(maxlen=max_points)
        self._step2 = step_m * step_m

    def add(self, x: float, y: float) -> bool:
        if self._pts:
            lx, ly = self._pts[-1]
            if (x - lx) ** 2 + (y - ly) ** 2 < self._step2:
                return False
        self._pts.append((float(x), float(y)))
        return True

    def points(self) -> np.ndarray:
        return np.array(self._pts, dtype=float).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self._pts)


def band_ellipse(
    center_xy: Sequence[float], band_xy: Sequence[float], cov_xy: np.ndarray | None, n: int
) -> np.ndarray:
    """Shape (n, 2): the ellipse around ``center_xy`` [m] whose axis-aligned bounding box has
    half-widths ``band_xy`` [m] and whose orientation is that of the 2×2 covariance ``cov_xy``
    (its correlation only; None or a degenerate one: axis-aligned).

    With ``Σ = D R D`` (``D = diag(band)``, ``R`` the correlation of ``cov_xy``) the points are
    ``center + L (cos t, sin t)`` for ``L Lᵀ = Σ``; the extent of that ellipse along x is
    ``sqrt(Σ_xx) = band_x``, along y ``band_y``.
    """
    bx, by = float(band_xy[0]), float(band_xy[1])
    rho = 0.0
    if cov_xy is not None:
        c = np.asarray(cov_xy, dtype=float)
        den = math.sqrt(max(c[0, 0], 0.0) * max(c[1, 1], 0.0))
        if den > 0 and math.isfinite(den):
            rho = float(np.clip(c[0, 1] / den, -1.0, 1.0))
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    # Cholesky of [[bx², ρ bx by], [ρ bx by, by²]], written out (defined for |ρ| = 1 too).
    x = bx * np.cos(t)
    y = by * (rho * np.cos(t) + math.sqrt(max(1.0 - rho * rho, 0.0)) * np.sin(t))
    return np.stack([center_xy[0] + x, center_xy[1] + y], axis=1)


def _finite(*values: Any) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(v, dtype=float)))) for v in values)


# -- the view --------------------------------------------------------------------------------


class LiveView:
    """Bus subscriptions -> Foxglove channels in ``context`` (a ``foxglove.Context``).

    Pose messages are logged as they arrive (bus dispatcher thread); :meth:`tick` (the caller's
    loop, at ``foxglove.scene_hz``) logs the scene and the counters.
    """

    def __init__(
        self, cfg: Config, bus: Bus, context: Any, trusted: TrustedKeys | None = None
    ) -> None:
        import foxglove
        from foxglove.channels import PoseInFrameChannel, SceneUpdateChannel

        from mfrpinp.ros import cdr

        self.cfg, self.bus, self._trusted = cfg, bus, trusted
        self._cdr = cdr
        self._z = sidak_z(cfg.calibrator.alpha)
        self._frame = cfg.ros.frame_id
        fc = cfg.foxglove
        self.topics = topic_names(cfg.robot_id)
        pose_schema = foxglove.Schema(
            name=cdr.POSE_WITH_COVARIANCE_STAMPED,
            encoding="ros2msg",
            data=cdr.ros2msg_definition(cdr.POSE_WITH_COVARIANCE_STAMPED).encode(),
        )

        def json_channel(topic: str, schema: dict[str, Any]) -> Any:
            s = foxglove.Schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            return foxglove.Channel(topic, schema=s, message_encoding="json", context=context)

        t = self.topics
        self._ch = {
            "estimate_pose": foxglove.Channel(
                t["estimate_pose"], schema=pose_schema, message_encoding="cdr", context=context
            ),
            "groundtruth_pose": foxglove.Channel(
                t["groundtruth_pose"], schema=pose_schema, message_encoding="cdr", context=context
            ),
            "truth_pose": PoseInFrameChannel(t["truth_pose"], context=context),
            "scene": SceneUpdateChannel(t["scene"], context=context),
            "estimate_stats": json_channel(t["estimate_stats"], ESTIMATE_STATS_SCHEMA),
            "calibration": json_channel(t["calibration"], CALIBRATION_SCHEMA),
            "view_stats": json_channel(t["view_stats"], VIEW_STATS_SCHEMA),
        }
        self._lock = threading.Lock()
        self._traj = {
            name: Trajectory(fc.trajectory_points, fc.trajectory_step_m)
            for name in ("estimate", "groundtruth", "truth")
        }
        self._last: Estimate | None = None
        self._last_stamp: dict[str, int] = {}
        self.nonfinite_dropped = 0
        self.quantiles_refused = 0
        self.keys = Keys(cfg.key_prefix, cfg.robot_id)
        bus.subscribe(self.keys.estimate, Estimate, self._on_estimate, queue_depth=1000)
        bus.subscribe(self.keys.groundtruth, FusedState, self._on_groundtruth, queue_depth=1000)
        bus.subscribe(self.keys.sim_truth, FusedState, self._on_truth, queue_depth=1000)
        bus.subscribe(self.keys.quantile, Quantile, self._on_quantile)

    # -- bus handlers (dispatcher thread) ------------------------------------------------
    def _drop(self, what: str) -> None:
        self.nonfinite_dropped += 1
        log.warning("dropped %s: a derived value is not finite", what)

    def _log_pose_cdr(self, name: str, stamp_ns: int, pose: Sequence[float], cov36: Any) -> bool:
        try:
            payload = self._cdr.pose_with_covariance_to_cdr(stamp_ns, pose, cov36, self._frame)
        except self._cdr.CdrError:
            self._drop(name)
            return False
        self._ch[name].log(payload)
        return True

    def _on_estimate(self, m: Estimate, _key: str) -> None:
        try:
            # A covariance that overflows (q̂² · cov_raw) is refused there as non_finite.
            pose_cov, _ = self._cdr.estimate_covariances(m, unknown_variance=0.0)
        except self._cdr.CdrError:
            self._drop("estimate")
            return
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is checked, not raised
            band = self._band(m)
        if not _finite(band):
            self._drop("estimate")
            return
        if not self._log_pose_cdr("estimate_pose", m.target_stamp_ns, m.mean[:3], pose_cov):
            return
        self._ch["estimate_stats"].log(
            {
                "target_stamp_ns": m.target_stamp_ns,
                "weights_version": m.model_version,
                "quantile_version": m.quantile_version,
                "q_hat": m.q_hat,
                "learned": int(m.mode == "learned"),
                "latency_ms": m.latency_us / 1e3,
                "hf_age_s": m.hf_age_s,
                "band_x_m": float(band[0]),
                "band_y_m": float(band[1]),
                "band_theta_rad": float(band[2]),
            }
        )
        with self._lock:
            self._last = m
            self._traj["estimate"].add(m.mean[0], m.mean[1])
            self._last_stamp["estimate"] = m.target_stamp_ns

    def _band(self, m: Estimate) -> np.ndarray:
        """The published band on all six states, with the drift at the joint box's z."""
        drift = None if m.drift_std is None else self._z * np.asarray(m.drift_std)
        return world_std(np.asarray(m.std), drift)

    def _on_groundtruth(self, m: FusedState, _key: str) -> None:
        from mfrpinp.ros.cdr import embed_cov

        cov = embed_cov(np.asarray(m.cov)[:3, :3], unknown_variance=0.0)
        if self._log_pose_cdr("groundtruth_pose", m.stamp_ns, m.mean[:3], cov):
            with self._lock:
                self._traj["groundtruth"].add(m.mean[0], m.mean[1])
                self._last_stamp["groundtruth"] = m.stamp_ns

    def _on_truth(self, m: FusedState, _key: str) -> None:
        from foxglove.messages import Pose, PoseInFrame, Quaternion, Vector3

        qx, qy, qz, qw = (float(v) for v in yaw_to_quaternion(m.mean[2]))
        self._ch["truth_pose"].log(
            PoseInFrame(
                timestamp=_timestamp(m.stamp_ns),
                frame_id=self._frame,
                pose=Pose(
                    position=Vector3(x=m.mean[0], y=m.mean[1], z=0.0),
                    orientation=Quaternion(x=qx, y=qy, z=qz, w=qw),
                ),
            )
        )
        with self._lock:
            self._traj["truth"].add(m.mean[0], m.mean[1])
            self._last_stamp["truth"] = m.stamp_ns

    def _on_quantile(self, m: Quantile, _key: str) -> None:
        if self._trusted is not None and self._trusted.verify(m) is not Verdict.OK:
            self.quantiles_refused += 1
            return
        self._ch["calibration"].log(
            {
                "version": m.version,
                "q_hat": m.q_hat,
                "coverage": m.coverage_joint,
                "target_coverage": 1.0 - m.alpha,
                "n": m.n,
                "mode": m.mode,
            }
        )

    # -- periodic (caller's thread) ------------------------------------------------------
    def counters(self) -> dict[str, int]:
        snap = self.bus.counters.snapshot()
        return {
            "received": sum(v for k, v in snap.items() if k.startswith("rx:")),
            "rejected": sum(v for k, v in snap.items() if k.startswith("rejected:")),
            "nonfinite_dropped": self.nonfinite_dropped,
            "quantiles_refused": self.quantiles_refused,
        }

    def tick(self) -> None:
        """Log the scene (when someone subscribes to it) and the counters."""
        self._ch["view_stats"].log(self.counters())
        if self._ch["scene"].has_sinks():
            scene = self.scene()
            if scene is not None:
                self._ch["scene"].log(scene)

    def scene(self) -> Any | None:
        """The ``foxglove.SceneUpdate`` of the trajectories and the ellipse (None: no data)."""
        from foxglove.messages import (
            Color,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            SceneEntity,
            SceneUpdate,
        )

        with self._lock:
            trajs = {k: t.points() for k, t in self._traj.items() if len(t)}
            last, stamps = self._last, dict(self._last_stamp)
        if not stamps:
            return None
        stamp = _timestamp(max(stamps.values()))
        colors = {
            "estimate": Color(r=0.12, g=0.47, b=0.71, a=1.0),
            "groundtruth": Color(r=0.17, g=0.63, b=0.17, a=1.0),
            "truth": Color(r=0.9, g=0.9, b=0.9, a=1.0),
            "ellipse": Color(r=1.0, g=0.5, b=0.05, a=1.0),
        }

        def entity(eid: str, pts: np.ndarray, kind: Any, color: Any) -> Any:
            line = LinePrimitive(
                type=kind,
                thickness=2.0,
                scale_invariant=True,  # pixels: readable at any zoom
                points=[Point3(x=float(x), y=float(y), z=0.0) for x, y in pts],
                color=color,
            )
            return SceneEntity(timestamp=stamp, frame_id=self._frame, id=eid, lines=[line])

        entities = [
            entity(f"trajectory/{k}", p, LinePrimitiveLineType.LineStrip, colors[k])
            for k, p in trajs.items()
            if len(p) >= 2
        ]
        if last is not None:
            band = self._band(last)
            cov = None if last.cov_raw is None else np.asarray(last.cov_raw)[:2, :2]
            pts = band_ellipse(last.mean[:2], band[:2], cov, self.cfg.foxglove.ellipse_points)
            if _finite(pts):
                entities.append(
                    entity("ellipse", pts, LinePrimitiveLineType.LineLoop, colors["ellipse"])
                )
            else:
                self._drop("ellipse")
        return SceneUpdate(entities=entities)


def _timestamp(stamp_ns: int) -> Any:
    from foxglove.messages import Timestamp

    sec, nsec = divmod(int(stamp_ns), NS)
    return Timestamp(sec, nsec)


def run_foxglove(cfg: Config, echo: Any = print) -> int:
    """Serve the live view until SIGINT/SIGTERM; 0 on a clean stop, 2 when it cannot start."""
    try:
        import foxglove
    except ImportError:
        echo("error: the live view needs foxglove-sdk: pip install 'mfrpinp[viz]'")
        return 2
    from mfrpinp.bus.service import ServiceRuntime

    trusted = None
    if cfg.security.require_signatures:
        from mfrpinp.io.keys import KeyFileError, load_trusted_keys

        try:
            trusted = load_trusted_keys(cfg.security.trusted_keys)
        except KeyFileError as exc:
            echo(f"error: {exc}")
            return 2
    host, port = cfg.foxglove.host_port()
    context = foxglove.Context()
    try:
        server = foxglove.start_server(
            name=f"mfrpinp {cfg.robot_id}", host=host, port=port, context=context
        )
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types (port in use)
        echo(f"error: cannot serve Foxglove on {cfg.foxglove.url}: {exc}")
        return 2
    try:
        with ServiceRuntime(cfg, "foxglove") as rt:
            view = LiveView(cfg, rt.bus, context, trusted)
            rt.extra_counters.append(view.counters)
            rt.info["url"] = cfg.foxglove.url
            rt.status = "ok"
            echo(
                f"mfrpinp foxglove: serving {cfg.key_prefix}/{cfg.robot_id} on "
                f"ws://{host}:{server.port} (Foxglove: Open connection -> Foxglove WebSocket)"
            )
            period = 1.0 / cfg.foxglove.scene_hz
            while not rt.stop.wait(period):
                view.tick()
    finally:
        server.stop()
    return 0
