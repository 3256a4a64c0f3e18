"""Comparators for the evaluation: the transformer deep Kalman filter (:mod:`.dkf`).

The other comparators reuse the project's own parts: g1/g2 dead reckoning
(:mod:`mfrpinp.core.physics`), the LF-only UKF (:mod:`mfrpinp.core.groundtruth` with
``config/lf-only.yaml``) and conformal calibration (:mod:`mfrpinp.core.conformal`).
"""

from mfrpinp.core.baselines.dkf import (
    DeepKalmanFilter,
    DkfOutput,
    DkfStep,
    DkfTrainer,
    dkf_evaluate,
    dkf_predict_states,
    dkf_predictor,
)

__all__ = [
    "DeepKalmanFilter",
    "DkfOutput",
    "DkfStep",
    "DkfTrainer",
    "dkf_evaluate",
    "dkf_predict_states",
    "dkf_predictor",
]
