"""Comparators for the evaluation: the transformer deep Kalman filter (:mod:`.dkf`).

The DKF implements the same model interface as MFR-PINP
(:class:`~mfrpinp.core.model.StateModel`), so it is trained by the same loop and predicted and
scored by the same :func:`~mfrpinp.core.model.predict_states` and
:func:`~mfrpinp.core.model.evaluate`.

The other comparators reuse the project's own parts: g1/g2 dead reckoning
(:mod:`mfrpinp.core.physics`), the LF-only UKF (:mod:`mfrpinp.core.groundtruth` with
``config/lf-only.yaml``) and conformal calibration (:mod:`mfrpinp.core.conformal`).
"""

from mfrpinp.core.baselines.dkf import (
    DeepKalmanFilter,
    DkfLoss,
    DkfOutput,
    DkfTrainer,
    dkf_predictor,
)

__all__ = [
    "DeepKalmanFilter",
    "DkfLoss",
    "DkfOutput",
    "DkfTrainer",
    "dkf_predictor",
]
