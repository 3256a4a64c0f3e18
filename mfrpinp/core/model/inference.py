"""Inference and held-out metrics for any learned model (:class:`StateModel`) — no training.

* :func:`predict_states`: one-step predictions in inertial coordinates, with σ.
* :func:`predictor`: the online estimator's ``predict`` around a torch model.
* :func:`evaluate` → :class:`Metrics`: the paper's one-step RMSE / NLL (the same type for
  MFR-PINP and the DKF); :func:`physics_baselines`: the same figures for g1 / g2.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mfrpinp.config import RobotParams
from mfrpinp.core.features import Samples, state_error
from mfrpinp.core.increments import from_increment, std_from_increment
from mfrpinp.core.model.batch import Batch
from mfrpinp.core.model.interface import StateModel
from mfrpinp.core.physics import g1, g2
from mfrpinp.core.stats import gaussian_nll, paper_rmse, rmse_by_state


@torch.inference_mode()
def predict_states(
    model: StateModel,
    samples: Samples,
    chunk: int = 8192,
    residual_observed: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Inertial one-step predictions ``[B, 6]`` (float64) of any :class:`StateModel`.

    Keys: ``mu``, ``sigma`` (the per-state σ rotated into the inertial frame by
    :func:`std_from_increment`), ``sigma_inc`` (σ in the model's own body-increment space: what
    the online filter rotates into a full process-noise covariance), and ``mu_<head>`` /
    ``sigma_<head>`` for each of the model's partial predictions (:meth:`OneStep.heads`:
    MFR-PINP's ``low``, the DKF's ``prior``).

    ``residual_observed`` ``[B]`` bool: whether each sample's newest context residual was
    observed (HF anchors at k−1 and k; default: all, as in training). Where it is not — inside
    a recursion — MFR-PINP leaves the persistence term ``β·ρ_k`` out: ρ_k would be the model's
    own previous correction, and re-applying it compounds (seen: HF-denied drift 1.27 m vs
    0.27 m).

    Called once per step online: the train/eval toggle (a walk over every submodule) only
    happens when the model is in training mode, and a batch that fits one chunk is not copied.
    """
    was_training = model.training
    if was_training:
        model.eval()
    out: dict[str, list[np.ndarray]] = {"mu": [], "sigma": [], "sigma_inc": []}
    try:
        for i in range(0, len(samples), chunk):
            whole = len(samples) <= chunk
            part = samples if whole else samples.select(slice(i, i + chunk))
            b = Batch.from_samples(part)
            if residual_observed is not None:
                obs = np.asarray(residual_observed, dtype=bool).reshape(-1)
                obs = obs if whole else obs[i : i + chunk]
                b = b.replace(residual_observed=torch.as_tensor(obs, dtype=torch.float32))
            p = model.predict(b)
            a = part.anchor
            out["mu"].append(from_increment(p.mu.double().numpy(), a))
            out["sigma"].append(std_from_increment(p.sigma.double().numpy(), a))
            out["sigma_inc"].append(p.sigma.double().numpy())
            for name, (mu, sigma) in p.heads().items():
                out.setdefault(f"mu_{name}", []).append(from_increment(mu.double().numpy(), a))
                sd = std_from_increment(sigma.double().numpy(), a)
                out.setdefault(f"sigma_{name}", []).append(sd)
    finally:
        if was_training:
            model.train()
    return {k: np.concatenate(v) if v else np.zeros((0, 6)) for k, v in out.items()}


def predictor(model: StateModel) -> Callable[[Samples, bool], tuple[np.ndarray, np.ndarray]]:
    """The online estimator's ``predict`` (:data:`mfrpinp.core.predictors.Predict`) around a
    torch model's eager forward: a one-row sample and whether its newest residual was
    observed → its inertial mean ``[6]`` and its σ in increment space ``[6]``. It reads the
    live model (no snapshot), so it follows further training."""

    def predict(one: Samples, observed: bool) -> tuple[np.ndarray, np.ndarray]:
        p = predict_states(model, one, residual_observed=np.array([observed]))
        return p["mu"][0], p["sigma_inc"][0]

    return predict


@dataclass
class HeadMetrics:
    """Held-out one-step RMSE / NLL of one partial prediction (:meth:`OneStep.heads`)."""

    rmse: float
    nll: float


@dataclass
class Metrics:
    """Held-out one-step metrics (paper RMSE/NLL over the six states, θ wrapped).

    ``heads``: the same figures for each of the model's partial predictions (MFR-PINP:
    ``"low"``, the LF NP alone; the DKF: ``"prior"``, its process model before the update).
    """

    n: int
    rmse: float
    nll: float
    rmse_per_state: list[float]
    nll_per_state: list[float]
    heads: dict[str, HeadMetrics]

    def as_dict(self) -> dict[str, Any]:
        """Flat, JSON-ready: the heads as ``rmse_<head>`` / ``nll_<head>`` (so MFR-PINP's
        summaries keep their ``rmse_low`` / ``nll_low``)."""
        d: dict[str, Any] = {
            "n": self.n,
            "rmse": self.rmse,
            "nll": self.nll,
            "rmse_per_state": list(self.rmse_per_state),
            "nll_per_state": list(self.nll_per_state),
        }
        for name, h in self.heads.items():
            d[f"rmse_{name}"], d[f"nll_{name}"] = h.rmse, h.nll
        return d


def _nll_per_state(err: np.ndarray, std: np.ndarray) -> list[float]:
    v = std**2
    return [float(x) for x in np.mean(0.5 * (np.log(2 * math.pi * v) + err**2 / v), axis=0)]


def evaluate(model: StateModel, samples: Samples) -> Metrics:
    """Held-out metrics of the model's estimate and of each of its partial predictions on the
    labelled rows of ``samples`` (ValueError if there are none)."""
    s = samples.select(samples.has_label)
    if len(s) == 0:
        raise ValueError("no labelled samples to evaluate on")
    p = predict_states(model, s)
    y = s.label_state()
    e = state_error(p["mu"], y)
    heads = {}
    for key in p:
        if key.startswith("mu_"):
            name = key[3:]
            e_h = state_error(p[key], y)
            heads[name] = HeadMetrics(paper_rmse(e_h), gaussian_nll(e_h, p[f"sigma_{name}"]))
    return Metrics(
        n=len(s),
        rmse=paper_rmse(e),
        nll=gaussian_nll(e, p["sigma"]),
        rmse_per_state=[float(v) for v in rmse_by_state(e)],
        nll_per_state=_nll_per_state(e, p["sigma"]),
        heads=heads,
    )


def physics_baselines(
    robot: RobotParams, heldout: Samples, train: Samples | None = None
) -> dict[str, dict[str, Any]]:
    """One-step g1 and g2 dead reckoning from the same anchors, on labelled held-out samples.

    NLL uses a homoscedastic σ per state fitted (RMS error) on ``train`` when given.
    """
    out: dict[str, dict[str, Any]] = {}
    for name, g in (("g1", g1), ("g2", g2)):
        res: dict[str, Any] = {}
        for split, s in (("heldout", heldout), ("train", train)):
            if s is None:
                continue
            s = s.select(s.has_label)
            dt = s.tgt_x[:, 2]
            e = state_error(g(s.anchor, s.tgt_x[:, :2], dt, robot), s.label_state())
            res[split] = e
        e = res["heldout"]
        d: dict[str, Any] = {
            "n": int(e.shape[0]),
            "rmse": paper_rmse(e),
            "rmse_per_state": [float(v) for v in rmse_by_state(e)],
        }
        if "train" in res:
            sd = np.maximum(rmse_by_state(res["train"]), 1e-9)
            d["nll"] = gaussian_nll(e, np.broadcast_to(sd, e.shape))
        out[name] = d
    return out
