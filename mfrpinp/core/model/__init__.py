"""The learned one-step models (torch): the interface, MFR-PINP, the training loop, inference.

* :mod:`.interface` — :class:`StateModel` (``predict``, ``loss``, ``out_scale``): what MFR-PINP
  and the DKF comparator (:mod:`mfrpinp.core.baselines.dkf`) both implement.
* :mod:`.batch` — :class:`Batch`, the typed tensors of a batch of samples; :func:`to_tensors`.
* :mod:`.networks` — :class:`LowFidelityNP`, :class:`ResidualNP`, :class:`MFRPINP` (fusion,
  frozen LF decoder, ELBO loss, inference-time :meth:`MFRPINP.predict`); their building blocks
  (MLPs, batch-first attention, :class:`Gaussian`) are :mod:`.layers`.
* :mod:`.buffer` — :class:`ReplayBuffer` (with the chains the multi-step loss draws).
* :mod:`.loop` — :class:`TrainingLoop`, the one training iteration for any model (IMU dropout,
  non-finite skip and restore, clipping, Adam); :class:`StepRecord`.
* :mod:`.trainer` — :class:`Trainer`, the loop around MFR-PINP (Algorithm 1's training phase).
* :mod:`.inference` — :func:`predict_states`, :func:`predictor`, :func:`evaluate` →
  :class:`Metrics`, :func:`physics_baselines`.

Features come from :mod:`mfrpinp.core.features`; checkpoints are :mod:`mfrpinp.io.checkpoint`.
"""

from mfrpinp.core.model.batch import Batch, to_tensors
from mfrpinp.core.model.buffer import ReplayBuffer
from mfrpinp.core.model.inference import (
    HeadMetrics,
    Metrics,
    evaluate,
    physics_baselines,
    predict_states,
    predictor,
)
from mfrpinp.core.model.interface import LossTerms, OneStep, StateModel
from mfrpinp.core.model.layers import Gaussian
from mfrpinp.core.model.loop import StepRecord, TrainingLoop
from mfrpinp.core.model.networks import MFRPINP, LossParts, LowFidelityNP, Prediction, ResidualNP
from mfrpinp.core.model.trainer import Trainer

__all__ = [
    "MFRPINP",
    "Batch",
    "Gaussian",
    "HeadMetrics",
    "LossParts",
    "LossTerms",
    "LowFidelityNP",
    "Metrics",
    "OneStep",
    "Prediction",
    "ReplayBuffer",
    "ResidualNP",
    "StateModel",
    "StepRecord",
    "Trainer",
    "TrainingLoop",
    "evaluate",
    "physics_baselines",
    "predict_states",
    "predictor",
    "to_tensors",
]
