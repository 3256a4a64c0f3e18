"""Drive the shipped :class:`~mfrpinp.core.estimator.OnlineEstimator` over a recorded log.

The evaluation and the benchmark use this, so their figures are the robot's estimator's: the
same filter, fed the same messages in stamp order as the inference service is over the bus
(at equal stamps: IMU, then wheels, then the HF state). An HF state stamped ``s`` is delivered
at ``s + groundtruth.reorder_s``, as the ground-truth service releases it: it is late data,
fused through the estimator's late-state path. HF states inside a *denied* window are withheld,
which is what a robot sees when its LiDAR and cameras are lost. Pure: no I/O, no bus.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.estimator import OnlineEstimator
from mfrpinp.core.predictors import Predict
from mfrpinp.core.streams import ImuStream

_IMU, _WHEELS, _HF = 0, 1, 2


@dataclass(frozen=True)
class ReplayStreams:
    """The recorded streams an estimator replay reads (:func:`replay_estimator`, and through it
    the denial scores and recursion samples), named once here instead of passed as a list.

    ``wheel_ns`` ``[K]`` int64 and ``omega`` ``[K, 2]`` wheel speeds [rad/s]; ``imu`` the IMU
    stream (None: none); ``hf_ns`` ``[M]`` int64, ``hf_state`` ``[M, 6]`` and ``hf_cov``
    ``[M, 6, 6]`` (None: the estimator's default R) the HF (fused) states; ``hf_distance``
    ``[M]`` the HF odometry's distance travelled at each [m]
    (:func:`mfrpinp.core.hf_drift.travelled_m`; None: the estimator's own odometer).
    """

    wheel_ns: np.ndarray
    omega: np.ndarray
    imu: ImuStream | None
    hf_ns: np.ndarray
    hf_state: np.ndarray
    hf_cov: np.ndarray | None
    hf_distance: np.ndarray | None = None


@dataclass
class EstimatorRun:
    """Estimates at wheel rows ``index`` (wheel-stream rows, increasing).

    ``mean [K, 6]``, ``cov [K, 6, 6]`` (uncalibrated, propagated), ``learned [K]`` bool,
    ``hf_age_s [K]`` (NaN before any HF state), ``denied_s [K]`` time since the denial began
    (NaN outside a denial), ``ms [K]`` compute per step, ``gyro_bias [K]`` the filter's bias
    estimate [rad/s], ``drift_std [K, 3]`` the HF odometry's drift std in ``[x, y, θ]``
    (:mod:`mfrpinp.core.hf_drift`), ``anchor_std [K, 6]`` the part of ``std`` that is the last
    fused HF state's own error (``StepEstimate.anchor_std``), and the estimator's counters.
    """

    index: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    learned: np.ndarray
    hf_age_s: np.ndarray
    denied_s: np.ndarray
    ms: np.ndarray
    gyro_bias: np.ndarray
    counters: dict[str, int]
    drift_std: np.ndarray | None = None
    anchor_std: np.ndarray | None = None

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diagonal(self.cov, axis1=1, axis2=2), 0.0))


def replay_estimator(
    cfg: Config,
    streams: ReplayStreams,
    t_from: int,
    t_to: int,
    deny_from: int | None = None,
    model=None,
    predict: Predict | None = None,
) -> EstimatorRun:
    """Run a fresh estimator over ``[t_from, t_to]`` (ns) of a log.

    Args:
        streams: the log's wheels, IMU (fed when ``fuse_gyro`` or IMU features want it), HF
            states and their distance travelled.
        deny_from: HF states stamped after this are withheld (None: never).
        model / predict: the learned model and how to run it (None: the physics filter).
    """
    import time

    wheel_ns, omega, imu = streams.wheel_ns, streams.omega, streams.imu
    hf_ns, hf_state, hf_cov = streams.hf_ns, streams.hf_state, streams.hf_cov
    hf_distance = streams.hf_distance
    est = OnlineEstimator(cfg)
    if model is not None:
        est.set_model(model, 1, predict)
    ev: list[tuple[int, int, int]] = []
    wi = np.nonzero((wheel_ns >= t_from) & (wheel_ns <= t_to))[0]
    ev += [(int(wheel_ns[i]), _WHEELS, int(i)) for i in wi]
    if imu is not None:
        ii = np.nonzero((imu.stamp_ns >= t_from - 2 * 10**8) & (imu.stamp_ns <= t_to))[0]
        ev += [(int(imu.stamp_ns[i]), _IMU, int(i)) for i in ii]
    hi = np.nonzero((hf_ns >= t_from) & (hf_ns <= t_to))[0]
    if deny_from is not None:
        hi = hi[hf_ns[hi] <= deny_from]
    lag = int(cfg.groundtruth.reorder_s * 1e9)
    ev += [(int(hf_ns[i]) + lag, _HF, int(i)) for i in hi]
    ev.sort()
    rows: list[tuple] = []
    for t, kind, i in ev:
        if kind == _IMU:
            est.on_imu(t, imu.gyro[i], imu.accel[i])
        elif kind == _HF:
            est.on_hf(
                int(hf_ns[i]),
                hf_state[i],
                None if hf_cov is None else hf_cov[i],
                None if hf_distance is None else float(hf_distance[i]),
            )
        else:
            t0 = time.perf_counter()
            out = est.on_wheels(t, omega[i])
            ms = (time.perf_counter() - t0) * 1e3
            if out is None:
                continue
            den = np.nan if deny_from is None or t <= deny_from else (t - deny_from) / 1e9
            age = np.nan if out.hf_age_s is None else out.hf_age_s
            rows.append(
                (i, out.mean, out.cov, out.mode == "learned", age, den, ms, out.gyro_bias,
                 out.drift_std, out.anchor_std)
            )  # fmt: skip
    if not rows:
        z = np.zeros((0, 6))
        return EstimatorRun(
            np.zeros(0, np.int64), z, np.zeros((0, 6, 6)), np.zeros(0, bool), np.zeros(0),
            np.zeros(0), np.zeros(0), np.zeros(0), dict(est.counters), np.zeros((0, 3)),
            np.zeros((0, 6)),
        )  # fmt: skip
    cols = list(zip(*rows, strict=True))
    return EstimatorRun(
        index=np.asarray(cols[0], dtype=np.int64),
        mean=np.stack(cols[1]),
        cov=np.stack(cols[2]),
        learned=np.asarray(cols[3], dtype=bool),
        hf_age_s=np.asarray(cols[4], dtype=float),
        denied_s=np.asarray(cols[5], dtype=float),
        ms=np.asarray(cols[6], dtype=float),
        gyro_bias=np.asarray(cols[7], dtype=float),
        counters=dict(est.counters),
        drift_std=np.stack(cols[8]),
        anchor_std=np.stack(cols[9]),
    )
