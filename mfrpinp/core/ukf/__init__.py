"""Ground-truth unscented Kalman filter: a generic engine and a planar robot filter on top.

* :mod:`.engine` — :class:`UnscentedKalmanFilter` (Merwe sigma points, pluggable angle-aware
  mean/residual/add, ``Q`` as a rate × dt, ``P −= K S Kᵀ`` with ``S = Pzz + R``, SPD repair).
* :mod:`.planar` — :class:`PlanarUkf`: robot_localization-style per-sensor fusion with a stated
  input policy, gating, timeouts, counters, and the paper's inertial 6-state as output;
  :mod:`.planar_model` its state and process model (RK4 motion, inertial output map),
  :mod:`.planar_measurements` its measurement side (outcomes, per-sensor state, covariances,
  relative and differential poses).
* :mod:`.settings` — :class:`UkfConfig` / :class:`SensorFusionConfig` (pydantic).
"""

from mfrpinp.core.ukf.engine import (
    CovarianceError,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
    UpdateResult,
    angle_add_fn,
    angle_mean_fn,
    angle_residual_fn,
    ensure_pd,
    unscented_transform,
)
from mfrpinp.core.ukf.planar import InertialEstimate, PlanarUkf
from mfrpinp.core.ukf.planar_measurements import REJECT_REASONS, FusionOutcome
from mfrpinp.core.ukf.planar_model import OUTPUT_NAMES, STATE_NAMES
from mfrpinp.core.ukf.settings import (
    RL_COMPONENTS,
    PlanarStateValues,
    SensorFusionConfig,
    UkfConfig,
    fuse_vector,
)

__all__ = [
    "OUTPUT_NAMES",
    "REJECT_REASONS",
    "RL_COMPONENTS",
    "STATE_NAMES",
    "CovarianceError",
    "FusionOutcome",
    "InertialEstimate",
    "MerweScaledSigmaPoints",
    "PlanarStateValues",
    "PlanarUkf",
    "SensorFusionConfig",
    "UkfConfig",
    "UnscentedKalmanFilter",
    "UpdateResult",
    "angle_add_fn",
    "angle_mean_fn",
    "angle_residual_fn",
    "ensure_pd",
    "fuse_vector",
    "unscented_transform",
]
