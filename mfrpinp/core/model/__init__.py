"""The MFR-PINP model (torch): networks, training loop and held-out metrics.

* :mod:`.networks` — :class:`LowFidelityNP`, :class:`ResidualNP`, :class:`MFRPINP` (fusion,
  frozen LF decoder, ELBO loss, inference-time :meth:`MFRPINP.predict`).
* :mod:`.trainer` — :class:`Trainer` (Algorithm 1's training phase), :class:`ReplayBuffer`,
  :func:`evaluate`, :func:`physics_baselines`, :func:`predict_states`.

Features come from :mod:`mfrpinp.core.features`; checkpoints are :mod:`mfrpinp.io.checkpoint`.
"""

from mfrpinp.core.model.networks import (
    MFRPINP,
    Gaussian,
    LossParts,
    LowFidelityNP,
    Prediction,
    ResidualNP,
    to_tensors,
)
from mfrpinp.core.model.trainer import (
    Metrics,
    ReplayBuffer,
    StepRecord,
    Trainer,
    evaluate,
    physics_baselines,
    predict_states,
)

__all__ = [
    "MFRPINP",
    "Gaussian",
    "LossParts",
    "LowFidelityNP",
    "Metrics",
    "Prediction",
    "ReplayBuffer",
    "ResidualNP",
    "StepRecord",
    "Trainer",
    "evaluate",
    "physics_baselines",
    "predict_states",
    "to_tensors",
]
