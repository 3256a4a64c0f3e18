"""calibrator service: conformal q̂ from out-of-sample (estimate, ground truth) pairs, and a
q̂ per horizon into an HF denial from denials it runs itself.

Subscribes state/estimate and state/groundtruth, pairs them (:mod:`mfrpinp.core.pairing`),
feeds the conformal calibrator (:mod:`mfrpinp.core.conformal`), publishes model/quantile every
``calibrator.publish_every`` pairs, signed with ``security.signing_key``, and answers queries
for the latest quantile so a late inference gets it at once.

Live pairs exist only while HF is present, so they calibrate the band a tenth of a second
from an HF state. For the band inside a denial the service keeps the recent wheels, IMU and
HF states, takes the trainer's weights by the same rule as inference
(:mod:`mfrpinp.services.trusted_models`), and every ``calibrator.denial_every_s`` of stream
time runs the shipped estimator over the newest ``calibrator.denial_s`` with the HF states
withheld (:mod:`mfrpinp.core.denial_calibration`, on its own thread, never in a callback).
Its scores, by horizon, give ``q_hat_by_horizon``, which inference applies at each
estimate's ``hf_age_s``.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from mfrpinp.bus.qos import BULK, SENSOR
from mfrpinp.bus.service import ServiceRuntime
from mfrpinp.config import Config
from mfrpinp.core.conformal import ConformalCalibrator, HorizonCalibrator
from mfrpinp.core.denial_calibration import online_denial_scores
from mfrpinp.core.pairing import EstimateTruthPairer, Pair
from mfrpinp.core.recursion_samples import RecentStreams
from mfrpinp.core.stream_clock import reset_ns
from mfrpinp.core.units import NS
from mfrpinp.io.keys import KeyFileError, signer_from_config
from mfrpinp.schemas import Estimate, FusedState, Imu, Quantile, Weights, Wheels
from mfrpinp.services.trusted_models import TrustedModels, trusted_keys

log = logging.getLogger(__name__)


def run(cfg: Config, install_signals: bool = True) -> int:
    try:
        signer = signer_from_config(cfg.security, "calibrator")
        keys = trusted_keys(cfg)
    except KeyFileError as exc:
        log.error("cannot start: %s", exc)
        return 2
    cc = cfg.calibrator
    cal = ConformalCalibrator(cc.alpha, cc.window, cc.mode, cc.aci_gamma, cc.window)
    pairer = EstimateTruthPairer(
        cc.truth_buffer, cc.max_pending, cfg.model.hf_max_age_s, reset_ns=reset_ns(cfg)
    )
    horizon = HorizonCalibrator(cc.alpha, cc.horizon_edges_s, cc.horizon_window)
    lock = threading.Lock()
    latest: list[Quantile | None] = [None]
    version = 0
    since_publish = 0
    # The calibrator's own denials: recent streams and the model in use.
    denials = cc.denial_every_s > 0
    recent = RecentStreams(cc.denial_warm_s + cc.denial_s + 2.0, reset_ns(cfg))
    recent_lock = threading.Lock()  # the dispatcher writes, the denial thread reads
    model: list = [None]  # (forward, predict) of the verified weights in use
    scored_to: list[int | None] = [None]  # end of the last window scored [ns]

    with ServiceRuntime(cfg, "calibrator", install_signals=install_signals) as rt:
        pub = rt.bus.publisher(rt.keys.quantile, BULK)
        models = TrustedModels(cfg, keys, rt.bus.counters.inc, "calibrator")

        def consume(pairs: list[Pair], stamp_ns: int) -> Quantile | None:
            """Feed pairs to the calibrator; the quantile message when one is due (lock held)."""
            nonlocal version, since_publish
            for p in pairs:
                try:
                    cal.add(p.truth, p.mean, p.std_raw)
                except ValueError:
                    rt.bus.counters.inc("bad_pairs")
            since_publish += len(pairs)
            st = cal.state()
            if st is None or since_publish < cc.publish_every:
                return None
            return publishable(st, stamp_ns)

        def publishable(st, stamp_ns: int) -> Quantile:
            """The next quantile message from the live state ``st`` and the per-horizon q̂s
            (lock held)."""
            nonlocal version, since_publish
            since_publish = 0
            version += 1
            by = horizon.q_hats()
            msg = Quantile(
                stamp_ns=stamp_ns,
                seq=version,
                version=version,
                alpha=cc.alpha,
                q_hat=max(st.q_hat, 1e-6),
                n=st.n,
                coverage_joint=st.coverage_joint,
                coverage_per_state=st.coverage_per_state,
                mode=cc.mode,
                horizon_edges_s=cc.horizon_edges_s if by is not None else None,
                q_hat_by_horizon=tuple(max(v, 1e-6) for v in by) if by is not None else None,
            )
            if signer is not None:
                msg = signer.sign(msg)
            latest[0] = msg
            rt.gauges.update(
                {"q_hat": msg.q_hat, "coverage": st.coverage_joint or 0.0, "alpha_t": st.alpha_t}
            )
            if by is not None:
                edges = cc.horizon_edges_s
                rt.gauges.update({f"q_hat_h{e:g}": v for e, v in zip(edges, by, strict=True)})
            return msg

        def on_estimate(m: Estimate, _k: str) -> None:
            if m.mode != "learned":
                rt.bus.counters.inc("physics_estimates_ignored")
                return
            with lock:
                r = pairer.add_estimate(
                    m.target_stamp_ns, np.asarray(m.mean), np.asarray(m.std_raw)
                )
                msg = consume([r], m.stamp_ns) if isinstance(r, Pair) else None
            if msg is not None:
                pub.put(msg)

        def on_truth(m: FusedState, _k: str) -> None:
            if not m.high_fidelity:  # an encoders+IMU state is no truth to calibrate against
                rt.bus.counters.inc("truth_lf_only_ignored")
                return
            with lock:
                msg = consume(pairer.add_truth(m.stamp_ns, np.asarray(m.mean)), m.stamp_ns)
            if msg is not None:
                pub.put(msg)
            if denials:
                with recent_lock:
                    recent.add_hf(m.stamp_ns, m.mean, m.cov)

        def on_wheels(m: Wheels, _k: str) -> None:
            with recent_lock:
                recent.add_wheels(m.stamp_ns, m.omega)

        def on_imu(m: Imu, _k: str) -> None:
            with recent_lock:
                recent.add_imu(m.stamp_ns, m.gyro, m.accel)

        def on_weights(m: Weights, _k: str) -> None:
            got = models.weights(m)
            if got is not None:
                model[0] = got
                rt.info["model_version"] = str(m.version)

        def run_denial() -> None:
            """One HF-withheld denial over the newest recent data, with the model in use; its
            scores join the per-horizon windows and a quantile with them is published."""
            if model[0] is None:
                return
            with recent_lock:
                snap = recent.snapshot()
            t0 = time.monotonic()
            try:
                got = online_denial_scores(cfg, snap, model[0][0], model[0][1], scored_to[0])
            except (ValueError, FloatingPointError) as exc:
                rt.bus.counters.inc("denials_failed")
                log.warning("own denial failed: %s", exc)
                return
            if got is None:
                return
            ds, scored_to[0] = got
            with lock:
                n = horizon.add(ds.horizon_s, ds.scores)
                st = cal.state()
                msg = publishable(st, int(snap.wheels[-1][0])) if st is not None else None
            rt.bus.counters.inc("denials_run")
            rt.gauges["denial_s_compute"] = time.monotonic() - t0
            log.info(
                "own denial: %d scores in %.1f s, q̂ by horizon %s", n, time.monotonic() - t0,
                horizon.q_hats(),
            )  # fmt: skip
            if msg is not None:
                pub.put(msg)

        def counters() -> dict[str, int]:
            with lock:
                c = {f"pairs.{k}": v for k, v in pairer.counters.items()}
            c["recent.dropped"], c["recent.restarts"] = recent.dropped, recent.restarts
            return c

        rt.bus.subscribe(rt.keys.estimate, Estimate, on_estimate, SENSOR)
        rt.bus.subscribe(rt.keys.groundtruth, FusedState, on_truth, SENSOR)
        if denials:
            rt.bus.subscribe(rt.keys.wheels, Wheels, on_wheels, SENSOR)
            if cfg.model.imu_features or cfg.inference.fuse_gyro:
                rt.bus.subscribe(rt.keys.imu, Imu, on_imu, SENSOR)
            # The trainer's latest first, then the subscription: one thread runs on_weights.
            w = rt.bus.get_latest(rt.keys.weights, Weights, timeout_s=1.0)
            if w is not None:
                on_weights(w, rt.keys.weights)
            rt.bus.subscribe(rt.keys.weights, Weights, on_weights, BULK)
        rt.bus.serve_latest(rt.keys.quantile, lambda: latest[0])
        rt.extra_counters.append(counters)
        rt.info.update({"mode": cc.mode, "alpha": str(cc.alpha), "window": str(cc.window)})
        if signer is not None:
            rt.info.update({"signing_key_id": signer.key_id, "run_id": signer.run_id})
        rt.status = "ok"
        t0 = time.monotonic()
        last_ns: int | None = None  # stream time of the last own denial
        while not rt.stop.wait(0.25):
            if not denials:
                continue
            with recent_lock:
                newest = recent.wheels[-1][0] if recent.wheels else None
            if newest is None:
                continue
            if last_ns is None or last_ns > newest:  # first, or the clock restarted
                last_ns, scored_to[0] = newest, None
            elif newest - last_ns >= cc.denial_every_s * NS:
                last_ns = newest
                run_denial()
        log.info("calibrator: %d quantiles in %.0f s", version, time.monotonic() - t0)
    return 0
