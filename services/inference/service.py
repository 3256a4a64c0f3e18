"""inference service: one estimate per wheel sample, learned once weights arrive.

Thin adapter over :class:`OnlineEstimator`. Everything runs on the bus dispatcher thread, so a
weights swap happens between two steps and never races one. Weights are verified before any
swap — hash (by the codec), config fingerprint and architecture (by ``forward_from_weights``),
finite values — and a bad set is counted, logged and ignored (the old weights stay). The model
is served through the numpy forward (:mod:`mfrpinp.core.serving`), built from the message's
named arrays before the swap, outside the estimator's lock: no torch on the robot side. The
service never waits for the trainer or the calibrator: at start it asks for their latest
weights and quantile once (late joiner), then reacts to what arrives — and asks again each time
the trainer's (calibrator's) liveliness token appears: a holder that (re)starts, or whose link
returns after a partition longer than the session lease, is asked at once rather than waited
for until its next publication. Those replies take the published messages' path (the same
subscription lane, checks, version rule and swap, on the dispatcher); the query itself runs on
the bus's liveliness worker, never on the step path. Counted: ``weights_requeries``,
``weights_requery_replies`` (and ``quantile_``); one info line each.

Weights and quantiles must carry an Ed25519 signature by one of ``security.trusted_keys``
(:mod:`mfrpinp.core.signing`): an unsigned, badly signed or untrusted message is refused,
counted (``weights_unsigned``, ``weights_bad_signature``, ``weights_untrusted_key``,
``weights_bad_hash`` and the same with ``quantile_``) and logged rate-limited, and the model in
use stays. Only a verified message can move the version, by :class:`ModelGate`'s rule (within a
signer run a higher version; a new run — restarted trainer, new key — a later stamp).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from mfrpinp.bus.qos import BULK, SENSOR
from mfrpinp.bus.service import ServiceRuntime
from mfrpinp.config import Config
from mfrpinp.core.estimator import OnlineEstimator
from mfrpinp.core.stats import latency_percentiles
from mfrpinp.io.keys import KeyFileError
from mfrpinp.schemas import Estimate, FusedState, Imu, Quantile, Weights, Wheels
from mfrpinp.services.trusted_models import TrustedModels, trusted_keys

log = logging.getLogger(__name__)


def run(cfg: Config, install_signals: bool = True) -> int:
    try:
        keys = trusted_keys(cfg)
    except KeyFileError as exc:
        log.error("cannot start: %s", exc)
        return 2
    est = OnlineEstimator(cfg)
    q: dict[str, Quantile | None] = {"msg": None}  # the quantile in use (verified)
    seq = 0
    lat_us: list[float] = []
    lock = threading.Lock()  # health thread reads counters

    with ServiceRuntime(cfg, "inference", install_signals=install_signals) as rt:
        models = TrustedModels(cfg, keys, rt.bus.counters.inc, "inference")
        pub = rt.bus.publisher(rt.keys.estimate, SENSOR)
        # Optional ROS 2 output (ros.enabled): the estimate as nav_msgs/Odometry, CDR over the
        # same session. rosbags is imported only then.
        bridge, ros_out = None, None
        if cfg.ros.enabled and cfg.ros.topics.estimate:
            from mfrpinp.ros import cdr
            from mfrpinp.ros.bridge import RosBridge

            bridge = RosBridge(rt.bus.session, cfg.ros, rt.bus.counters)
            ros_out = bridge.publisher(cfg.ros.topics.estimate, cdr.ODOMETRY)
            rt.info["ros_estimate_key"] = ros_out.key

        def on_weights(m: Weights, _k: str) -> None:
            got = models.weights(m)  # verified and built here, outside the estimator's lock
            if got is None:
                return
            with lock:
                est.set_model(got[0], m.version, got[1])
            rt.info["model_version"] = str(m.version)
            if m.sig is not None:
                rt.info["weights_key_id"] = m.sig.key_id
                rt.info["weights_run_id"] = m.sig.run_id

        def on_quantile(m: Quantile, _k: str) -> None:
            # As for weights: a restarted calibrator (new run id) counts from version 1 again.
            if not models.quantile(m):
                return
            q["msg"] = m
            rt.gauges["q_hat"] = m.q_hat
            rt.info["quantile_version"] = str(m.version)

        def on_hf(m: FusedState, _k: str) -> None:
            if not m.high_fidelity:  # encoders+IMU only (HF denied): we fuse those ourselves
                rt.bus.counters.inc("hf_lf_only_ignored")
                return
            with lock:
                est.on_hf(m.stamp_ns, np.asarray(m.mean), np.asarray(m.cov), m.distance_m)

        def on_imu(m: Imu, _k: str) -> None:
            with lock:
                est.on_imu(m.stamp_ns, np.asarray(m.gyro), np.asarray(m.accel))

        def on_wheels(m: Wheels, _k: str) -> None:
            nonlocal seq
            t0 = time.perf_counter()
            with lock:
                out = est.on_wheels(m.stamp_ns, m.omega)
            if out is None:
                return
            std_raw = out.std_raw
            # The calibrator scores learned estimates only: its q̂ is theirs (at this estimate's
            # horizon into an HF denial), the physics fallback's σ (its own propagated
            # covariance) is published as it is.
            qm = q["msg"]
            q_hat = qm.q_hat_at(out.hf_age_s) if qm is not None and out.mode == "learned" else 1.0
            msg = Estimate(
                stamp_ns=out.from_stamp_ns,
                seq=seq,
                target_stamp_ns=out.stamp_ns,
                mean=out.mean,
                std_raw=std_raw,
                std=q_hat * std_raw,
                q_hat=q_hat,
                cov_raw=out.cov,
                hf_age_s=out.hf_age_s,
                drift_std=out.drift_std,
                model_version=out.model_version if out.mode == "learned" else 0,
                quantile_version=qm.version if qm is not None and out.mode == "learned" else 0,
                mode=out.mode,
                latency_us=(time.perf_counter() - t0) * 1e6,
                prior_mean=out.prior,
            )
            pub.put(msg)
            if ros_out is not None:
                try:
                    r = cfg.ros
                    ros_out.put(
                        cdr.estimate_to_cdr(msg, r.frame_id, r.child_frame_id, r.unknown_variance)
                    )
                except Exception:  # noqa: BLE001 - the ROS side must never stop the estimator
                    rt.bus.counters.inc("ros_errors")
                    if rt.bus.counters.get("ros_errors") <= 3:  # rate-limited: the first few
                        log.exception("publishing the estimate to ROS failed")
            seq += 1
            lat_us.append(msg.latency_us)
            if len(lat_us) >= 250:
                pct = latency_percentiles(lat_us)
                rt.gauges.update({"latency_p50_us": pct["p50"], "latency_p99_us": pct["p99"]})
                lat_us.clear()

        def requery_on_appear(what: str, key: str) -> Callable[[str], None]:
            """The liveliness handler (on the bus's liveliness worker) that asks ``key``'s
            holder again when its token appears; the replies are handled on the dispatcher by
            on_weights / on_quantile, which alone touch the model state."""

            def on_appear(token: str) -> None:
                rt.bus.counters.inc(f"{what}_requeries")
                n, attempt = 0, 1
                # The token can reach us a moment before the holder's queryable is routed to
                # us (both are re-declared when a link returns): a query that gets no reply is
                # asked again, twice, shortly after. A holder with nothing yet also answers
                # nothing; it publishes when it has something.
                while True:
                    n = rt.bus.requery(key, timeout_s=1.0)
                    if n or attempt == 3 or rt.stop.wait(0.5 * attempt):
                        break
                    attempt += 1
                rt.bus.counters.inc(f"{what}_requery_replies", n)
                log.info("%s appeared: asked %s again (%d attempt(s)), %d reply(ies) handed on",
                         token, key, attempt, n)  # fmt: skip

            return on_appear

        def counters() -> dict[str, int]:
            with lock:
                return {f"estimator.{k}": int(v) for k, v in est.counters.items()}

        # The sensors first: the physics filter estimates from the next wheel sample on, while
        # the queries below wait (up to their timeouts) for the model's holders.
        rt.bus.subscribe(rt.keys.wheels, Wheels, on_wheels, SENSOR)
        rt.bus.subscribe(rt.keys.groundtruth, FusedState, on_hf, SENSOR)
        if cfg.model.imu_features or cfg.inference.fuse_gyro:  # features, or the gyro update
            rt.bus.subscribe(rt.keys.imu, Imu, on_imu, SENSOR)
        # Late joiner: whatever the trainer and calibrator hold now, at once (before their
        # subscriptions, so no other thread runs on_weights / on_quantile meanwhile).
        w = rt.bus.get_latest(rt.keys.weights, Weights, timeout_s=1.0)
        if w is not None:
            on_weights(w, rt.keys.weights)
        qm = rt.bus.get_latest(rt.keys.quantile, Quantile, timeout_s=0.5)
        if qm is not None:
            on_quantile(qm, rt.keys.quantile)
        rt.bus.subscribe(rt.keys.weights, Weights, on_weights, BULK)
        rt.bus.subscribe(rt.keys.quantile, Quantile, on_quantile, BULK)
        # Re-ask a holder whose token appears (after the subscriptions: replies go to their
        # lanes). No history: the tokens present now are those of the holders just asked (one
        # that appears between that question and this declaration waits for its publication).
        rt.bus.on_liveliness(
            rt.keys.liveliness("trainer"), requery_on_appear("weights", rt.keys.weights)
        )
        rt.bus.on_liveliness(
            rt.keys.liveliness("calibrator"), requery_on_appear("quantile", rt.keys.quantile)
        )
        rt.extra_counters.append(counters)
        rt.info["signatures"] = "required" if models.required else "optional"
        rt.info["trusted_key_ids"] = ",".join(models.keys.ids) or "none"
        rt.status = "ok"
        rt.stop.wait()
        if bridge is not None:
            bridge.close()
    return 0
