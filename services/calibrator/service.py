"""calibrator service: conformal q̂ from out-of-sample (estimate, ground truth) pairs.

Subscribes state/estimate and state/groundtruth, pairs them (:mod:`mfrpinp.core.pairing`),
feeds the conformal calibrator (:mod:`mfrpinp.core.conformal`), publishes model/quantile every
``calibrator.publish_every`` pairs, signed with ``security.signing_key``, and answers queries
for the latest quantile so a late inference gets it at once.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from mfrpinp.bus.qos import BULK, SENSOR
from mfrpinp.bus.service import ServiceRuntime
from mfrpinp.config import Config
from mfrpinp.core.conformal import ConformalCalibrator
from mfrpinp.core.pairing import EstimateTruthPairer, Pair
from mfrpinp.io.keys import KeyFileError, signer_from_config
from mfrpinp.schemas import Estimate, FusedState, Quantile

log = logging.getLogger(__name__)


def run(cfg: Config, install_signals: bool = True) -> int:
    try:
        signer = signer_from_config(cfg.security, "calibrator")
    except KeyFileError as exc:
        log.error("cannot start: %s", exc)
        return 2
    cc = cfg.calibrator
    cal = ConformalCalibrator(cc.alpha, cc.window, cc.mode, cc.aci_gamma, cc.window)
    pairer = EstimateTruthPairer(cc.truth_buffer, cc.max_pending, cfg.model.hf_max_age_s)
    lock = threading.Lock()
    latest: list[Quantile | None] = [None]
    version = 0
    since_publish = 0

    with ServiceRuntime(cfg, "calibrator", install_signals=install_signals) as rt:
        pub = rt.bus.publisher(rt.keys.quantile, BULK)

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
            since_publish = 0
            version += 1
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
            )
            if signer is not None:
                msg = signer.sign(msg)
            latest[0] = msg
            rt.gauges.update(
                {"q_hat": msg.q_hat, "coverage": st.coverage_joint or 0.0, "alpha_t": st.alpha_t}
            )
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

        def counters() -> dict[str, int]:
            with lock:
                return {f"pairs.{k}": v for k, v in pairer.counters.items()}

        rt.bus.subscribe(rt.keys.estimate, Estimate, on_estimate, SENSOR)
        rt.bus.subscribe(rt.keys.groundtruth, FusedState, on_truth, SENSOR)
        rt.bus.serve_latest(rt.keys.quantile, lambda: latest[0])
        rt.extra_counters.append(counters)
        rt.info.update({"mode": cc.mode, "alpha": str(cc.alpha), "window": str(cc.window)})
        if signer is not None:
            rt.info.update({"signing_key_id": signer.key_id, "run_id": signer.run_id})
        rt.status = "ok"
        t0 = time.monotonic()
        rt.stop.wait()
        log.info("calibrator: %d quantiles in %.0f s", version, time.monotonic() - t0)
    return 0
