"""The online estimator's guard rails: whether one learned step may enter the recursion.

A young model inside a recursion can diverge. A learned estimate is refused (the estimator
takes the g2 step instead, counted as ``model_rejected``) when it is non-finite, has σ ≤ 0,
strays more than ``max_step_deviation_m`` from the g2 position for the same step, or its
velocity / yaw rate differ from the wheel kinematics (g1, which does not depend on the anchor,
so a diverging recursion cannot vouch for itself) by more than ``max_velocity_deviation_m_s`` /
``max_yaw_rate_deviation_rad_s``, or its velocity correction to the g2 step (body frame) exceeds
``max_velocity_correction_scales`` times the model's ``out_scale`` (the RMS one-step g2 error
it was trained on). The thresholds are ``inference.*`` (:class:`~mfrpinp.config.InferenceConfig`).
"""

from __future__ import annotations

import math

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.increments import to_increment_one


def plausible_step(
    mean: np.ndarray,
    std: np.ndarray,
    phys: np.ndarray,
    kin: np.ndarray,
    anchor: np.ndarray,
    cfg: Config,
    out_scale: np.ndarray | None = None,
) -> bool:
    """The guard rails (module docstring) for one learned step ``mean``/``std`` ``[6]`` from
    ``anchor`` ``[6]``, given the g2 (``phys``) and g1 (``kin``) steps from the same anchor.
    ``out_scale`` ``[6]``: the model's correction unit (None: that check is skipped, e.g. for
    a model without one)."""
    ic = cfg.inference
    # One step's six numbers: Python floats (numpy's per-call cost dominates on arrays this
    # small); the same operations as on arrays (np.hypot: math.hypot can differ in the last bit).
    m, sd = np.asarray(mean, dtype=float).tolist(), np.asarray(std, dtype=float).tolist()
    if not (all(map(math.isfinite, m)) and all(map(math.isfinite, sd)) and min(sd) > 0):
        return False
    ph, kn = np.asarray(phys, dtype=float).tolist(), np.asarray(kin, dtype=float).tolist()
    ok = (
        np.hypot(m[0] - ph[0], m[1] - ph[1]) <= ic.max_step_deviation_m
        and np.hypot(m[3] - kn[3], m[4] - kn[4]) <= ic.max_velocity_deviation_m_s
        and abs(m[5] - kn[5]) <= ic.max_yaw_rate_deviation_rad_s
    )
    if ok and out_scale is not None:
        a = np.asarray(anchor, dtype=float).tolist()
        inc_m, inc_p = to_increment_one(m, a), to_increment_one(ph, a)
        lim = (ic.max_velocity_correction_scales * out_scale[3:5]).tolist()
        ok = abs(inc_m[3] - inc_p[3]) <= lim[0] and abs(inc_m[4] - inc_p[4]) <= lim[1]
    return bool(ok)
