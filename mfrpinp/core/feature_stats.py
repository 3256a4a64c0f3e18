"""Feature normalisation: :class:`FeatureStats`, fitted on training samples only.

Shapes and units of the standardised features: :mod:`mfrpinp.core.features`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from mfrpinp.core.features import F_DIM, RES_DIM, STATE_DIM, X_DIM, Samples
from mfrpinp.core.geometry import wrap_angle
from mfrpinp.core.stats import rmse_by_state


@dataclass(frozen=True)
class FeatureStats:
    """Normalisation statistics, from training samples only; saved with the checkpoint.

    ``*_mean``/``*_std`` standardise the model inputs. ``out_scale`` ``[6]`` is the unit in which
    both NPs express their corrections and σ: the per-increment RMS one-step error of the g2
    prior on the training data (the error scale the residual NP has to beat), floored at
    ``1e-6``. σ floors (``ModelConfig.sigma_floor``) are fractions of it.
    """

    x_mean: np.ndarray
    x_std: np.ndarray
    f_mean: np.ndarray
    f_std: np.ndarray
    lf_mean: np.ndarray
    lf_std: np.ndarray
    res_mean: np.ndarray
    res_std: np.ndarray
    rhat_mean: np.ndarray
    rhat_std: np.ndarray
    out_scale: np.ndarray

    @staticmethod
    def fit(s: Samples) -> FeatureStats:
        """Statistics of ``s`` (the training split); needs at least 2 labelled samples."""
        lab = s.has_label
        if len(s) < 2 or lab.sum() < 2:
            raise ValueError(f"need >= 2 labelled training samples, got {int(lab.sum())}")

        def ms(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            a = a.reshape(-1, a.shape[-1])
            return a.mean(0), np.maximum(a.std(0), 1e-6)

        xm, xs = ms(np.concatenate([s.ctx_x, s.tgt_x[:, None]], axis=1))
        # The IMU-fresh flag is binary and, in logs with a healthy IMU, always 1: its data std
        # would be the 1e-6 floor, and a single late IMU sample online (flag 0) would enter the
        # network as -1e6 (seen: such steps kicked HF-denied recursions into divergence).
        xm[X_DIM - 1], xs[X_DIM - 1] = 0.5, 0.5
        # Likewise a log with perfectly regular stamps (a fixed-rate logger or simulator) has a
        # step Δ of std ~0; one late or lost sample online would then blow up. Floor its std at
        # 10 % of the mean step, so a doubled step is ~10 σ, not 1e4.
        xs[2] = max(xs[2], 0.1 * abs(xm[2]))
        fm, fs = ms(np.concatenate([s.ctx_f, s.tgt_f[:, None]], axis=1))
        lm, ls = ms(s.prior_g1)
        rm, rs = ms(s.ctx_res)
        hm, hs = ms(s.prior_g2 - s.prior_g1)
        e2 = s.label[lab] - s.prior_g2[lab]
        e2[:, 2] = wrap_angle(e2[:, 2])
        scale = np.maximum(rmse_by_state(e2), 1e-6)
        return FeatureStats(xm, xs, fm, fs, lm, ls, rm, rs, hm, hs, scale)

    def to_dict(self) -> dict[str, list[float]]:
        return {f.name: [float(v) for v in getattr(self, f.name)] for f in fields(self)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> FeatureStats:
        sizes = {"x": X_DIM, "f": F_DIM, "lf": STATE_DIM, "res": RES_DIM, "rhat": STATE_DIM}
        out = {}
        for f in fields(FeatureStats):
            if f.name not in d:
                raise ValueError(f"feature statistics lack {f.name!r}")
            a = np.asarray(d[f.name], dtype=np.float64)
            n = STATE_DIM if f.name == "out_scale" else sizes[f.name.rsplit("_", 1)[0]]
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise ValueError(f"feature statistic {f.name!r} must be {n} finite numbers")
            if (f.name.endswith("_std") or f.name == "out_scale") and np.any(a <= 0):
                raise ValueError(f"feature statistic {f.name!r} must be positive")
            out[f.name] = a
        return FeatureStats(**out)
