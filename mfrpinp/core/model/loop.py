"""The one training loop (Algorithm 1, training phase) for any :class:`StateModel` — pure, no I/O.

:class:`TrainingLoop` owns everything that changes while training: the model, the Adam
optimiser, the replay buffers, the seeded generator (batches, dropout masks, latent noise), the
counters and the history. MFR-PINP's :class:`~mfrpinp.core.model.trainer.Trainer` and the DKF's
:class:`~mfrpinp.core.baselines.dkf.DkfTrainer` are this loop with their model built in; both
therefore train alike. Same seed, same data, same thread count → the same curve, bit for bit.

One iteration (:meth:`TrainingLoop.step`):

1. draw a batch of ``train.batch_size`` rows from :attr:`~TrainingLoop.buffer` (HF samples;
   rows without a label are dropped) and, when the LF buffer holds samples, an LF batch of the
   same size from :attr:`~TrainingLoop.lf_buffer`;
2. IMU dropout (``train.imu_dropout``, where the model's features carry the IMU): each point's
   IMU features zeroed, as online when no IMU sample is fresh enough; persistence dropout
   (``train.persistence_dropout``, for models that read ``residual_observed``);
3. the model's loss, plus the multi-step term (``train.multistep_k`` ≥ 2);
4. a non-finite loss or gradient skips the step — weights and optimiser state are left as they
   were — and is counted in ``counters["skipped"]``; so is a step that would leave non-finite
   weights (they are restored); otherwise the gradient is clipped (``train.grad_clip``) and
   Adam steps.

A batch with a non-finite input is refused with :class:`ValueError` when it is added (it is
never trained on).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import torch

from mfrpinp.config import TrainConfig
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.features import IMU_DIM, X_DIM, Samples
from mfrpinp.core.model.batch import Batch
from mfrpinp.core.model.buffer import ReplayBuffer
from mfrpinp.core.model.inference import Metrics, evaluate
from mfrpinp.core.model.interface import StateModel

M = TypeVar("M")


def seeded_model(
    model: M | None, stats: FeatureStats | None, seed: int, build: Callable[[FeatureStats], M]
) -> M:
    """``model`` when given (e.g. loaded from a checkpoint), else ``build(stats)`` with torch's
    global generator seeded by ``seed`` inside a forked RNG state: the initial weights follow
    the seed and the caller's random state is left as it was.

    Raises:
        ValueError: neither a model nor feature statistics.
    """
    if model is not None:
        return model
    if stats is None:
        raise ValueError("give either feature statistics or a model")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build(stats)


def hide_imu(b: Batch, p: float, generator: torch.Generator) -> Batch:
    """A copy of batch ``b`` where each point (the target and every context point,
    independently) has its IMU features ``[g_z, a_x, a_y, flag]`` zeroed with probability
    ``p``: what the features are online when no IMU sample is fresh enough (a late or lost
    sample), so the model has seen it. Tensors of ``b`` are not modified."""
    b = Batch.of(b)
    out = {}
    for key in ("tgt_x", "ctx_x"):  # this order: the masks' draws from ``generator``
        x = getattr(b, key)
        hide = torch.rand(x.shape[:-1], generator=generator) < p
        keep = torch.ones_like(x)
        keep[..., X_DIM - IMU_DIM :] = (~hide).to(x.dtype)[..., None]
        out[key] = x * keep
    return b.replace(**out)


def hide_persistence(b: Batch, p: float, generator: torch.Generator) -> Batch:
    """A copy of batch ``b`` whose ``residual_observed`` ``[B]`` is 0 for each row with
    probability ``p`` (and where it already was): the persistence term ``β·ρ_k`` is left out
    there, as served inside a recursion. Tensors of ``b`` are not modified."""
    b = Batch.of(b)
    obs = b.residual_observed
    keep = (torch.rand(obs.shape, generator=generator) >= p).to(obs.dtype)
    return b.replace(residual_observed=obs * keep)


def multistep_nll(
    mu: torch.Tensor, sigma: torch.Tensor, label: torch.Tensor, anchor: torch.Tensor,
    scale: torch.Tensor,
) -> torch.Tensor:  # fmt: skip
    """Gaussian NLL ``[W]`` of the position error summed over chains of K consecutive steps.

    Args:
        mu / sigma / label: ``[W, K, 6]`` the predicted body increments, their σ, and the HF
            labels, each in the frame of its own (HF) anchor.
        anchor: ``[W, K, 6]`` the anchors (their headings rotate each step into the world).
        scale: ``[6]`` the model's output unit (``out_scale``), to keep the loss O(1).

    The world-frame error ``e = Σ_j R(θ_j)(μ_j − y_j)[:2]`` is what the K steps' errors add to
    inside a recursion: a per-step bias grows K-fold in it while white errors grow with √K, and
    the HF labels' own noise telescopes (``Σ_j R_j y_j`` is the HF displacement over the chain).
    Its covariance is ``Σ_j R_j diag(σ_j²) R_jᵀ`` (independent steps): the one-step σ learns to
    cover what a recursion accumulates.
    """
    th = anchor[..., 2].to(mu.dtype)
    c, s_ = torch.cos(th), torch.sin(th)
    d = (mu - label)[..., :2]
    ex = (c * d[..., 0] - s_ * d[..., 1]).sum(-1)
    ey = (s_ * d[..., 0] + c * d[..., 1]).sum(-1)
    vx, vy = sigma[..., 0] ** 2, sigma[..., 1] ** 2
    sxx = (c * c * vx + s_ * s_ * vy).sum(-1)
    syy = (s_ * s_ * vx + c * c * vy).sum(-1)
    sxy = (c * s_ * (vx - vy)).sum(-1)
    u = (0.5 * (scale[0] + scale[1])) ** 2 * mu.shape[-2]  # the chain's squared unit
    ex, ey, sxx, syy, sxy = ex / u.sqrt(), ey / u.sqrt(), sxx / u, syy / u, sxy / u
    det = (sxx * syy - sxy * sxy).clamp_min(1e-12)
    maha = (syy * ex * ex - 2 * sxy * ex * ey + sxx * ey * ey) / det
    return 0.5 * (maha + torch.log(det)) + math.log(2 * math.pi)


@dataclass
class StepRecord:
    """What one iteration did (losses are NaN for a skipped step).

    ``terms``: the model's named loss parts (:meth:`LossTerms.terms`; MFR-PINP: ``loglik_low``,
    ``kl_low``, ``loglik_res``, ``kl_res``; the DKF: ``mahalanobis``, ``logdet``).
    """

    iteration: int
    loss: float
    skipped: bool
    refreshed: bool = False
    multistep: float = float("nan")  # the multi-step loss term (NaN: off or no chain)
    terms: dict[str, float] = field(default_factory=dict)


class TrainingLoop:
    """The loop around one model (module docstring). Subclasses build the model and say what
    its inputs carry; everything that trains is here.

    Args:
        model: the model (put in training mode).
        train_cfg: the ``train`` config section.
        seed: seeds the batches, dropout masks and latent noise.
        param_groups: Adam's parameter groups (``lr`` / ``weight_decay`` default to
            ``train_cfg``'s).
        context_len: the context length samples must have.
        imu_dropout: overrides ``train.imu_dropout`` for this model (None: the train
            section's; the DKF comparator takes its own, ``dkf.imu_dropout``).
        imu_inputs: whether the model's features carry the IMU (then the IMU dropout
            applies).
        persistence_inputs: whether the model reads ``residual_observed`` (then
            ``train.persistence_dropout`` applies; a model that does not would only have its
            batch draws shifted by the masks).
    """

    def __init__(
        self,
        model: StateModel,
        train_cfg: TrainConfig,
        seed: int,
        param_groups: list[dict[str, Any]],
        context_len: int,
        imu_inputs: bool,
        persistence_inputs: bool,
        imu_dropout: float | None = None,
    ) -> None:
        self.cfg, self.seed, self.context_len = train_cfg, int(seed), int(context_len)
        self.model = model
        self.model.train()
        self.optimizer = torch.optim.Adam(
            param_groups, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay
        )
        self.generator = torch.Generator().manual_seed(self.seed)
        self.buffer = ReplayBuffer(train_cfg.buffer_size)  # HF samples
        self.lf_buffer = ReplayBuffer(train_cfg.buffer_size)  # LF samples (no label needed)
        rate = train_cfg.imu_dropout if imu_dropout is None else float(imu_dropout)
        self.imu_dropout = rate if imu_inputs else 0.0
        self.persistence_dropout = train_cfg.persistence_dropout if persistence_inputs else 0.0
        self.counters = {
            "iteration": 0,
            "skipped": 0,
            "refreshes": 0,
            "samples_added": 0,
            "lf_samples_added": 0,
        }
        self.history: list[StepRecord] = []
        self.evals: list[tuple[int, Metrics]] = []

    # -- data ------------------------------------------------------------------------------

    def _check_context(self, samples: Samples) -> None:
        if samples.context_len != self.context_len:
            raise ValueError(
                f"samples have context {samples.context_len}, the model expects {self.context_len}"
            )

    def add(self, samples: Samples) -> None:
        """Put samples into the replay buffer (refuses non-finite inputs with ValueError)."""
        self._check_context(samples)
        self.buffer.add(samples)
        self.counters["samples_added"] += len(samples)

    # -- one iteration ---------------------------------------------------------------------

    def _multistep(self) -> torch.Tensor | None:
        """The multi-step loss (:func:`multistep_nll`, mean over ``train.multistep_windows``
        chains of ``train.multistep_k`` steps, served as in inference: the model's
        :meth:`~StateModel.predict`, the same IMU dropout, and with
        ``train.multistep_as_recursion`` no observed residual past each chain's first step, as
        inside a recursion that starts from its anchor); None when off or the buffer holds no
        chain."""
        k, n = self.cfg.multistep_k, self.cfg.multistep_windows
        if k < 2 or self.cfg.multistep_weight == 0:
            return None
        n = n or max(1, self.cfg.batch_size // k)
        w = self.buffer.sample_windows(k, n, self.generator)
        if w is None:
            return None
        if self.cfg.multistep_as_recursion:
            # Served so: past the chain's first step a recursion observes no residual.
            obs = torch.zeros(n, k, dtype=w.residual_observed.dtype)
            obs[:, 0] = 1.0
            w = w.replace(residual_observed=w.residual_observed * obs)
        flat = w.map(lambda v: v.reshape(n * k, *v.shape[2:]))
        if self.imu_dropout > 0:
            flat = hide_imu(flat, self.imu_dropout, self.generator)
        p = self.model.predict(flat)
        shape = (n, k, -1)
        nll = multistep_nll(
            p.mu.reshape(shape), p.sigma.reshape(shape), w.label, w.anchor, self.model.out_scale
        )
        return nll.mean()

    def _refresh(self, iteration: int) -> bool:
        """End-of-iteration upkeep of the model (MFR-PINP: its frozen decoder); whether any."""
        return False

    def step(self, batch: Samples | None = None) -> StepRecord:
        """One Adam step on a buffer batch (or on ``batch``: validated, never if non-finite)."""
        if batch is not None:
            batch.check_finite(need_label=True)
            b = Batch.from_samples(batch)
            b = b.replace(label=torch.nan_to_num(b.label, nan=0.0))
        else:
            b = self.buffer.sample(self.cfg.batch_size, self.generator)
        # Drawn only when there are LF samples, so offline curves are unchanged by the LF path.
        low = None
        if len(self.lf_buffer):
            low = self.lf_buffer.sample(self.cfg.batch_size, self.generator)
        if not bool(b.has_label.all()):
            b = b.select(b.has_label)
            if len(b) == 0:
                raise RuntimeError("no labelled rows in the batch")
        # Draw order (HF mask, LF mask, persistence mask) is part of the seeded curve.
        if self.imu_dropout > 0:
            b = hide_imu(b, self.imu_dropout, self.generator)
            if low is not None:
                low = hide_imu(low, self.imu_dropout, self.generator)
        if self.persistence_dropout > 0:
            b = hide_persistence(b, self.persistence_dropout, self.generator)
        it = self.counters["iteration"] + 1
        params = self.model.trainable()
        self.optimizer.zero_grad(set_to_none=True)
        parts = self.model.loss(b, self.generator, low)
        loss = parts.loss
        ms = self._multistep() if batch is None else None
        if ms is not None:
            loss = loss + self.cfg.multistep_weight * ms
        skipped = not bool(torch.isfinite(loss))
        if not skipped:
            loss.backward()
            skipped = not all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params)
        if not skipped and self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        if not skipped:
            saved = [p.detach().clone() for p in params]
            self.optimizer.step()
            if not all(bool(torch.isfinite(p).all()) for p in params):
                # Restore the weights; Adam's moments have moved, but they are finite (the
                # gradient was) and the next good step continues from them.
                with torch.no_grad():
                    for p, s in zip(params, saved, strict=True):
                        p.copy_(s)
                skipped = True
        self.optimizer.zero_grad(set_to_none=True)
        if skipped:
            self.counters["skipped"] += 1
        self.counters["iteration"] = it
        refreshed = self._refresh(it)
        nan = float("nan")
        rec = StepRecord(
            iteration=it,
            loss=nan if skipped else float(loss.detach()),
            skipped=skipped,
            refreshed=refreshed,
            multistep=nan if skipped or ms is None else float(ms.detach()),
            terms={k: nan if skipped else float(v.detach()) for k, v in parts.terms().items()},
        )
        self.history.append(rec)
        return rec

    def evaluate(self, samples: Samples) -> Metrics:
        """Held-out metrics now (:func:`~mfrpinp.core.model.inference.evaluate`); recorded in
        :attr:`evals` at the current iteration."""
        m = evaluate(self.model, samples)
        self.evals.append((self.counters["iteration"], m))
        return m

    # -- state for checkpoints --------------------------------------------------------------

    def optimizer_arrays(self) -> dict[str, torch.Tensor]:
        """Adam moments by parameter name (``optim.exp_avg.<name>`` …) for a checkpoint."""
        names = {id(p): n for n, p in self.model.named_parameters() if p.requires_grad}
        out: dict[str, torch.Tensor] = {}
        for p, st in self.optimizer.state.items():
            name = names[id(p)]
            for key in ("exp_avg", "exp_avg_sq", "step"):
                if key in st:
                    out[f"optim.{key}.{name}"] = torch.as_tensor(st[key]).detach().clone().float()
        return out

    def load_optimizer_arrays(self, arrays: dict[str, torch.Tensor]) -> None:
        """Inverse of :meth:`optimizer_arrays` (missing entries leave a fresh Adam state)."""
        for name, p in self.model.named_parameters():
            if not p.requires_grad or f"optim.exp_avg.{name}" not in arrays:
                continue
            self.optimizer.state[p] = {
                "step": arrays[f"optim.step.{name}"].reshape(()).clone(),
                "exp_avg": arrays[f"optim.exp_avg.{name}"].clone(),
                "exp_avg_sq": arrays[f"optim.exp_avg_sq.{name}"].clone(),
            }
