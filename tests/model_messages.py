"""Model messages for the tests that exercise the weights path: one place builds them."""

from __future__ import annotations

import time

from mfrpinp.config import Config
from mfrpinp.schemas import Weights


def random_weights(cfg: Config, version: int, seed: int = 0) -> Weights:
    """A valid, unsigned weights message for ``cfg``: a randomly initialised MFR-PINP (torch
    seeded by ``seed``) with neutral feature statistics (zero means, unit stds, output scale
    0.1), stamped now."""
    import torch

    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.features import F_DIM, RES_DIM, STATE_DIM, X_DIM
    from mfrpinp.core.model.networks import MFRPINP
    from mfrpinp.io.checkpoint import model_to_weights

    torch.manual_seed(seed)
    dims = {"x": X_DIM, "f": F_DIM, "lf": STATE_DIM, "res": RES_DIM, "rhat": STATE_DIM}
    stats: dict[str, list[float]] = {}
    for prefix, n in dims.items():
        stats[f"{prefix}_mean"] = [0.0] * n
        stats[f"{prefix}_std"] = [1.0] * n
    stats["out_scale"] = [0.1] * STATE_DIM
    model = MFRPINP(cfg.model, FeatureStats.from_dict(stats))
    return model_to_weights(model, cfg, version, stamp_ns=time.time_ns())
