"""How the online estimator runs a model: the :data:`Predict` callable and its builders.

A :data:`Predict` maps a one-row sample (:class:`~mfrpinp.core.features.Samples`, from the
estimator's :class:`~mfrpinp.core.feature_stream.FeatureStream`) and whether its newest residual
is observed to the step's inertial mean ``μ`` ``[6]`` (m, rad, m/s, rad/s) and its body-increment
std ``σ_inc`` ``[6]``. MFR-PINP's shipped one is the numpy serving forward
(:func:`mfrpinp_predictor`); the torch eager forward (:func:`eager_predictor`) is the training
path's reference. No torch import at module level: the robot side never imports torch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mfrpinp.core.serving import NumpyMFRPINP, numpy_predictor

# (μ [6], σ_inc [6]) of one step from a one-row sample; ``observed``: newest residual observed.
Predict = Callable[[object, bool], tuple[np.ndarray, np.ndarray]]


def mfrpinp_predictor(model) -> Predict:
    """The shipped :data:`Predict` of an MFR-PINP model: the numpy serving forward
    (:mod:`mfrpinp.core.serving`), the same one the inference service builds from a weights
    message. ``model``: a :class:`~mfrpinp.core.serving.NumpyMFRPINP`, or a torch ``MFRPINP``
    whose weights are read *now* (a snapshot: call again after training it further)."""
    if not isinstance(model, NumpyMFRPINP):
        sd = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}
        model = NumpyMFRPINP(model.cfg, sd)
    return numpy_predictor(model)


def eager_predictor(model) -> Predict:
    """The :data:`Predict` of a torch MFR-PINP model through its eager torch forward (the
    training path; the benchmark's and the parity tests' reference). Reads the live model.
    The one torch predictor (:func:`mfrpinp.core.model.inference.predictor`), imported here
    lazily: the robot side never imports torch."""
    from mfrpinp.core.model.inference import predictor

    return predictor(model)
