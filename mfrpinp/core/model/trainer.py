"""The training loop (Algorithm 1, training phase) and held-out metrics — pure, no file I/O.

One :class:`Trainer` owns everything that changes while training: the model, the Adam
optimiser, the replay buffer, the seeded generator (batches and latent noise), the counters and
the metrics history. Same seed, same data, same thread count → the same curve, bit for bit.

Replay (Algorithm 1's ``D_rb^low`` and ``D_rb^high``): two FIFO :class:`ReplayBuffer` s of
``TrainConfig.buffer_size`` samples each. :attr:`Trainer.buffer` holds HF samples (anchor and
label are HF states; rows without a label are dropped from a batch); :attr:`Trainer.lf_buffer`
holds LF samples, whose anchors need not be HF states — online, the inference's own published
estimates, so the LF NP learns on the anchors it will see in a recursion — and which need no
label (the LF target is g1). Each iteration draws an HF batch and, when the LF buffer has
samples, an LF batch of the same size: the LF ELBO is computed on the LF batch, the residual
ELBO on the HF batch. Offline (no LF samples) both ELBOs use the HF batch.

Robustness: a batch with a non-finite input is refused with :class:`ValueError` when it is added
(it is never trained on). A non-finite loss or gradient skips the step — weights and optimiser
state are left as they were — and is counted in ``counters["skipped"]``; so is a step that
would leave non-finite weights (they are restored).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from mfrpinp.config import ModelConfig, RobotParams, TrainConfig
from mfrpinp.core.features import (
    IMU_DIM,
    X_DIM,
    FeatureStats,
    Samples,
    from_increment,
    gaussian_nll,
    paper_rmse,
    rmse_by_state,
    state_error,
    std_from_increment,
)
from mfrpinp.core.model.networks import MFRPINP, LossParts, to_tensors
from mfrpinp.core.physics import g1, g2
from mfrpinp.core.units import NS


def hide_imu(
    b: dict[str, torch.Tensor], p: float, generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """A copy of batch ``b`` where each point (the target and every context point,
    independently) has its IMU features ``[g_z, a_x, a_y, flag]`` zeroed with probability
    ``p``: what the features are online when no IMU sample is fresh enough (a late or lost
    sample), so the model has seen it. Tensors of ``b`` are not modified."""
    out = dict(b)
    for key in ("tgt_x", "ctx_x"):
        x = b[key]
        hide = torch.rand(x.shape[:-1], generator=generator) < p
        keep = torch.ones_like(x)
        keep[..., X_DIM - IMU_DIM :] = (~hide).to(x.dtype)[..., None]
        out[key] = x * keep
    return out


def hide_persistence(
    b: dict[str, torch.Tensor], p: float, generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """A copy of batch ``b`` whose ``residual_observed`` ``[B]`` is 0 for each row with
    probability ``p`` (and where it already was): the persistence term ``β·ρ_k`` is left out
    there, as served inside a recursion. Tensors of ``b`` are not modified."""
    out = dict(b)
    obs = b.get("residual_observed")
    if obs is None:
        obs = torch.ones(b["anchor"].shape[0], dtype=torch.float32)
    keep = (torch.rand(obs.shape, generator=generator) >= p).to(obs.dtype)
    out["residual_observed"] = obs * keep
    return out


# Buffer field: the next row holds this row's next wheel step (same stream, labelled, HF-anchored).
CHAIN = "chain_next"


def _chainable(s: Samples) -> np.ndarray:
    """``[B]`` bool: labelled and HF-anchored (``residual_observed``), so chainable."""
    return s.has_label & np.asarray(s.residual_observed, dtype=bool)


def _follows(prev_stamp_ns: np.ndarray, s: Samples) -> np.ndarray:
    """``[B]`` bool: sample ``i`` of ``s`` is the step right after a step whose target stamp
    is ``prev_stamp_ns[i]`` (its anchor instant ``stamp − Δ`` is that stamp, to 1 µs)."""
    start = s.stamp_ns - np.round(s.tgt_x[:, 2] * NS).astype(np.int64)
    return np.abs(start - prev_stamp_ns) <= 1000


def _chains_on(s: Samples) -> np.ndarray:
    """``[B]`` bool: sample ``i+1`` of ``s`` is the next wheel step after sample ``i``, both
    chainable (:func:`_chainable`): a pair the multi-step loss may chain."""
    out = np.zeros(len(s), dtype=bool)
    if len(s) > 1:
        ok = _chainable(s)
        nxt = s.select(slice(1, None))
        out[:-1] = _follows(s.stamp_ns[:-1], nxt) & ok[:-1] & ok[1:]
    return out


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


class ReplayBuffer:
    """Fixed-capacity FIFO of samples, stored as tensors (:func:`to_tensors` layout).

    Each row also records whether the next row holds its next wheel step (``CHAIN``: set
    within an :meth:`add` and from the newest row on to the next add's first sample when that
    is its next step; cleared when the successor is overwritten by another step), so that
    chains of consecutive steps can be drawn for the multi-step loss (:meth:`sample_windows`)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._data: dict[str, torch.Tensor] | None = None
        self._next = 0
        self._size = 0
        self._starts: tuple[int, torch.Tensor] | None = None  # window_starts' cache
        # (target stamp, chainable) of the newest row added, to chain the next add on to it.
        self._last: tuple[int, bool] | None = None

    def __len__(self) -> int:
        return self._size

    def add(self, samples: Samples) -> None:
        """Append samples (the oldest are dropped beyond capacity). Refuses non-finite inputs."""
        if len(samples) == 0:
            return
        samples.check_finite(need_label=True)
        if len(samples) > self.capacity:
            samples = samples.select(slice(len(samples) - self.capacity, None))
        t = to_tensors(samples)
        t["label"] = torch.nan_to_num(t["label"], nan=0.0)
        t[CHAIN] = torch.as_tensor(_chains_on(samples))
        if self._data is None:
            self._data = {k: v.new_zeros((self.capacity, *v.shape[1:])) for k, v in t.items()}
        elif t["ctx_x"].shape[1:] != self._data["ctx_x"].shape[1:]:
            raise ValueError("samples have a different context length than the buffer")
        for k, v in t.items():
            if k == CHAIN and k not in self._data:  # restored from before chains: none known
                self._data[k] = v.new_zeros((self.capacity, *v.shape[1:]))
            elif k not in self._data:  # a buffer restored from before this field: observed
                self._data[k] = v.new_ones((self.capacity, *v.shape[1:]))
        n = len(samples)
        idx = (self._next + torch.arange(n)) % self.capacity
        # The newest row before this batch chains on to its first sample when that is its
        # next step (online samples arrive a few steps at a time).
        before = (self._next - 1) % self.capacity
        link = False
        if self._size and self._last is not None and len(samples) <= self.capacity - 1:
            first = samples.select(slice(0, 1))
            link = bool(_follows(np.array([self._last[0]]), first)[0])
            link &= self._last[1] and bool(_chainable(first)[0])
        for k, v in t.items():
            self._data[k][idx] = v
        self._data[CHAIN][before] = link
        self._last = (int(samples.stamp_ns[-1]), bool(_chainable(samples)[-1]))
        self._next = (self._next + n) % self.capacity
        self._size = min(self.capacity, self._size + n)
        self._starts = None

    def rows(self) -> dict[str, torch.Tensor]:
        """The stored rows, oldest first: ``{field: [len(self), ...]}`` (copies, in the
        :func:`to_tensors` layout; label NaNs stored as 0). Empty dict when nothing was added.
        What persistence writes; :meth:`from_rows` rebuilds the same buffer from it."""
        if self._data is None or self._size == 0:
            return {}
        n = self._size
        # Once full, the oldest row sits where the next one will be written.
        start = self._next if n == self.capacity else 0
        order = (start + torch.arange(n)) % self.capacity
        return {k: v[order].contiguous() for k, v in self._data.items()}

    @classmethod
    def from_rows(cls, rows: dict[str, torch.Tensor], capacity: int) -> ReplayBuffer:
        """A buffer of ``capacity`` holding ``rows`` (oldest first, as :meth:`rows` gives;
        only the newest ``capacity`` are kept). Raises ValueError if the fields have
        different row counts."""
        buf = cls(capacity)
        if not rows:
            return buf
        sizes = {v.shape[0] for v in rows.values()}
        if len(sizes) != 1:
            raise ValueError("replay rows have different row counts per field")
        n = sizes.pop()
        keep = min(n, buf.capacity)
        data = {}
        for k, v in rows.items():
            full = v.new_zeros((buf.capacity, *v.shape[1:]))
            full[:keep] = v[n - keep :]
            data[k] = full
        if CHAIN in data:  # the newest kept row's successor is not in the buffer
            data[CHAIN][keep - 1 :] = False
        buf._data = data
        buf._size = keep
        buf._next = keep % buf.capacity
        return buf

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """A uniformly drawn batch (with replacement) of ``min(batch_size, len)`` rows."""
        if self._data is None or self._size == 0:
            raise RuntimeError("the replay buffer is empty")
        n = min(batch_size, self._size)
        idx = torch.randint(0, self._size, (n,), generator=generator)
        return {k: v[idx] for k, v in self._data.items() if k != CHAIN}

    def window_starts(self, k: int) -> torch.Tensor:
        """Buffer rows ``[S]`` that start a chain of ``k`` consecutive wheel steps (rows
        r … r+k−1, positions modulo the capacity, each the next step of the one before)."""
        if self._data is None or self._size == 0:
            return torch.zeros(0, dtype=torch.long)
        if self._starts is None or self._starts[0] != k:
            link = self._data[CHAIN].clone()
            link[self._size :] = False
            ok = torch.ones_like(link)
            for j in range(k - 1):
                ok &= torch.roll(link, -j)
            ok[self._size :] = False
            self._starts = (k, torch.nonzero(ok).reshape(-1))
        return self._starts[1]

    def sample_windows(
        self, k: int, n: int, generator: torch.Generator
    ) -> dict[str, torch.Tensor] | None:
        """``n`` chains of ``k`` consecutive steps, drawn uniformly (with replacement): each
        field ``[n, k, ...]``; None when the buffer holds no such chain."""
        starts = self.window_starts(k)
        if starts.numel() == 0 or self._data is None:
            return None
        pick = starts[torch.randint(0, starts.numel(), (n,), generator=generator)]
        rows = (pick[:, None] + torch.arange(k)[None, :]) % self.capacity
        return {key: v[rows] for key, v in self._data.items() if key != CHAIN}


@dataclass
class StepRecord:
    """What one iteration did (losses are NaN for a skipped step)."""

    iteration: int
    loss: float
    loglik_low: float
    kl_low: float
    loglik_res: float
    kl_res: float
    skipped: bool
    refreshed: bool
    multistep: float = float("nan")  # the multi-step loss term (NaN: off or no chain)


@dataclass
class Metrics:
    """Held-out one-step metrics (paper RMSE/NLL over the six states, θ wrapped)."""

    n: int
    rmse: float
    nll: float
    rmse_per_state: list[float]
    nll_per_state: list[float]
    rmse_low: float
    nll_low: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _nll_per_state(err: np.ndarray, std: np.ndarray) -> list[float]:
    v = std**2
    return [float(x) for x in np.mean(0.5 * (np.log(2 * math.pi * v) + err**2 / v), axis=0)]


@torch.inference_mode()
def predict_states(
    model: MFRPINP,
    samples: Samples,
    chunk: int = 8192,
    residual_observed: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Inertial one-step predictions ``[B, 6]`` (float64): ``mu, sigma, mu_low, sigma_low``,
    and ``sigma_inc``: the fused σ in the model's own body-increment space (what the online
    filter rotates into a full process-noise covariance).

    ``residual_observed`` ``[B]`` bool: whether each sample's newest context residual was
    observed (HF anchors at k−1 and k; default: all, as in training). Where it is not — inside
    a recursion — the persistence term ``β·ρ_k`` is left out: ρ_k would be the model's own
    previous correction, and re-applying it compounds (seen: HF-denied drift 1.27 m vs 0.27 m).

    Called once per step online: the train/eval toggle (a walk over every submodule) only
    happens when the model is in training mode, and a batch that fits one chunk is not copied.
    """
    was_training = model.training
    if was_training:
        model.eval()
    out: dict[str, list[np.ndarray]] = {
        "mu": [],
        "sigma": [],
        "mu_low": [],
        "sigma_low": [],
        "sigma_inc": [],
    }
    try:
        for i in range(0, len(samples), chunk):
            whole = len(samples) <= chunk
            part = samples if whole else samples.select(slice(i, i + chunk))
            b = to_tensors(part)
            if residual_observed is not None:
                obs = np.asarray(residual_observed, dtype=bool).reshape(-1)
                obs = obs if whole else obs[i : i + chunk]
                b["residual_observed"] = torch.as_tensor(obs, dtype=torch.float32)
            p = model.predict(b)
            a = part.anchor
            out["mu"].append(from_increment(p.mu.double().numpy(), a))
            out["sigma"].append(std_from_increment(p.sigma.double().numpy(), a))
            out["sigma_inc"].append(p.sigma.double().numpy())
            out["mu_low"].append(from_increment(p.mu_low.double().numpy(), a))
            out["sigma_low"].append(std_from_increment(p.sigma_low.double().numpy(), a))
    finally:
        if was_training:
            model.train()
    return {k: np.concatenate(v) if v else np.zeros((0, 6)) for k, v in out.items()}


def evaluate(model: MFRPINP, samples: Samples) -> Metrics:
    """Held-out metrics of the fused estimate and of the LF NP alone on labelled ``samples``."""
    s = samples.select(samples.has_label)
    if len(s) == 0:
        raise ValueError("no labelled samples to evaluate on")
    p = predict_states(model, s)
    y = s.label_state()
    e, e_low = state_error(p["mu"], y), state_error(p["mu_low"], y)
    return Metrics(
        n=len(s),
        rmse=paper_rmse(e),
        nll=gaussian_nll(e, p["sigma"]),
        rmse_per_state=[float(v) for v in rmse_by_state(e)],
        nll_per_state=_nll_per_state(e, p["sigma"]),
        rmse_low=paper_rmse(e_low),
        nll_low=gaussian_nll(e_low, p["sigma_low"]),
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


class Trainer:
    """Owns the loop: model, optimiser, buffer, generator, counters, history.

    Args:
        model_cfg / train_cfg: the ``model`` and ``train`` config sections.
        stats: feature statistics (from the training split); ignored when ``model`` is given.
        model: an existing model to continue training (e.g. loaded from a checkpoint).
        seed: overrides ``train_cfg.seed``; it fixes the initial weights, batches and latent
            noise.
    """

    def __init__(
        self,
        model_cfg: ModelConfig,
        train_cfg: TrainConfig,
        stats: FeatureStats | None = None,
        model: MFRPINP | None = None,
        seed: int | None = None,
    ) -> None:
        self.model_cfg, self.cfg = model_cfg, train_cfg
        self.seed = train_cfg.seed if seed is None else int(seed)
        if model is None:
            if stats is None:
                raise ValueError("give either feature statistics or a model")
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed)
                model = MFRPINP(model_cfg, stats)
        self.model = model
        self.model.train()
        gains = {id(p) for p in self.model.gain_parameters()}
        rest = [p for p in self.model.trainable() if id(p) not in gains]
        groups: list[dict[str, Any]] = [{"params": rest}]
        if gains:
            # O(1) physics gains: their own learning rate and no weight decay towards 0.
            groups.append(
                {
                    "params": self.model.gain_parameters(),
                    "lr": train_cfg.gain_lr,
                    "weight_decay": 0.0,
                }
            )
        self.optimizer = torch.optim.Adam(
            groups, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay
        )
        self.generator = torch.Generator().manual_seed(self.seed)
        self.buffer = ReplayBuffer(train_cfg.buffer_size)  # HF samples
        self.lf_buffer = ReplayBuffer(train_cfg.buffer_size)  # LF samples (no label needed)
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

    def add(self, samples: Samples) -> None:
        """Put samples into the replay buffer (refuses non-finite inputs with ValueError)."""
        if samples.context_len != self.model_cfg.context_len:
            raise ValueError(
                f"samples have context {samples.context_len}, "
                f"the model expects {self.model_cfg.context_len}"
            )
        self.buffer.add(samples)
        self.counters["samples_added"] += len(samples)

    def add_lf(self, samples: Samples) -> None:
        """Put LF samples (any anchors, labels ignored) into the LF buffer; ValueError as
        :meth:`add`. Only meaningful with ``lf_target == "g1"`` (else refused)."""
        if self.model_cfg.lf_target != "g1":
            raise ValueError("LF samples need model.lf_target='g1' (they carry no HF label)")
        if samples.context_len != self.model_cfg.context_len:
            raise ValueError(
                f"samples have context {samples.context_len}, "
                f"the model expects {self.model_cfg.context_len}"
            )
        arrays = samples.arrays()
        arrays["label"] = np.full_like(samples.label, np.nan)
        arrays["has_label"] = np.zeros(len(samples), dtype=bool)
        self.lf_buffer.add(Samples(**arrays))
        self.counters["lf_samples_added"] += len(samples)

    # -- one iteration ---------------------------------------------------------------------

    def _loss(
        self, batch: dict[str, torch.Tensor], low: dict[str, torch.Tensor] | None = None
    ) -> LossParts:
        return self.model.loss(batch, self.generator, low)

    def _multistep(self) -> torch.Tensor | None:
        """The multi-step loss (:func:`multistep_nll`, mean over ``train.multistep_windows``
        chains of ``train.multistep_k`` steps, served as in inference: latent means from the
        context, the same IMU dropout, and with ``train.multistep_as_recursion`` no observed
        residual past each chain's first step, as inside a recursion that starts from its
        anchor); None when off or the buffer holds no chain."""
        k, n = self.cfg.multistep_k, self.cfg.multistep_windows
        if k < 2 or self.cfg.multistep_weight == 0:
            return None
        n = n or max(1, self.cfg.batch_size // k)
        w = self.buffer.sample_windows(k, n, self.generator)
        if w is None:
            return None
        if self.cfg.multistep_as_recursion:
            # Served so: past the chain's first step a recursion observes no residual.
            obs = torch.zeros(n, k, dtype=w["residual_observed"].dtype)
            obs[:, 0] = 1.0
            w["residual_observed"] = w["residual_observed"] * obs
        flat = {key: v.reshape(n * k, *v.shape[2:]) for key, v in w.items()}
        if self.model_cfg.imu_features and self.cfg.imu_dropout > 0:
            flat = hide_imu(flat, self.cfg.imu_dropout, self.generator)
        p = self.model.predict(flat)
        shape = (n, k, -1)
        nll = multistep_nll(
            p.mu.reshape(shape), p.sigma.reshape(shape), w["label"], w["anchor"],
            self.model.out_scale,
        )  # fmt: skip
        return nll.mean()

    def step(self, batch: Samples | None = None) -> StepRecord:
        """One Adam step on a buffer batch (or on ``batch``: validated, never if non-finite)."""
        if batch is not None:
            batch.check_finite(need_label=True)
            b = to_tensors(batch)
            b["label"] = torch.nan_to_num(b["label"], nan=0.0)
        else:
            b = self.buffer.sample(self.cfg.batch_size, self.generator)
        # Drawn only when there are LF samples, so offline curves are unchanged by the LF path.
        low = None
        if len(self.lf_buffer):
            low = self.lf_buffer.sample(self.cfg.batch_size, self.generator)
        if not bool(b["has_label"].all()):
            b = {k: v[b["has_label"]] for k, v in b.items()}
            if b["anchor"].shape[0] == 0:
                raise RuntimeError("no labelled rows in the batch")
        if self.model_cfg.imu_features and self.cfg.imu_dropout > 0:
            b = hide_imu(b, self.cfg.imu_dropout, self.generator)
            if low is not None:
                low = hide_imu(low, self.cfg.imu_dropout, self.generator)
        if self.model_cfg.residual_persistence and self.cfg.persistence_dropout > 0:
            b = hide_persistence(b, self.cfg.persistence_dropout, self.generator)
        it = self.counters["iteration"] + 1
        params = self.model.trainable()
        self.optimizer.zero_grad(set_to_none=True)
        parts = self._loss(b, low)
        ms = self._multistep() if batch is None else None
        if ms is not None:
            parts.loss = parts.loss + self.cfg.multistep_weight * ms
        skipped = not bool(torch.isfinite(parts.loss))
        if not skipped:
            parts.loss.backward()
            skipped = not all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params)
        if not skipped and self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        if not skipped:
            saved = [p.detach().clone() for p in params]
            self.optimizer.step()
            if not all(bool(torch.isfinite(p).all()) for p in params):
                with torch.no_grad():
                    for p, s in zip(params, saved, strict=True):
                        p.copy_(s)
                skipped = True
        self.optimizer.zero_grad(set_to_none=True)
        if skipped:
            self.counters["skipped"] += 1
        self.counters["iteration"] = it
        refreshed = it % self.cfg.freeze_every == 0
        if refreshed:
            self.model.refresh_frozen()
            self.counters["refreshes"] += 1
        nan = float("nan")
        rec = StepRecord(
            iteration=it,
            loss=nan if skipped else float(parts.loss.detach()),
            loglik_low=nan if skipped else float(parts.loglik_low.detach()),
            kl_low=nan if skipped else float(parts.kl_low.detach()),
            loglik_res=nan if skipped else float(parts.loglik_res.detach()),
            kl_res=nan if skipped else float(parts.kl_res.detach()),
            multistep=nan if skipped or ms is None else float(ms.detach()),
            skipped=skipped,
            refreshed=refreshed,
        )
        self.history.append(rec)
        return rec

    def evaluate(self, samples: Samples) -> Metrics:
        """Held-out metrics now; recorded in :attr:`evals` at the current iteration."""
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
