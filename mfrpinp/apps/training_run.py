"""``mfrpinp train``: offline MFR-PINP training over logs (the logic behind the thin CLI).

For each log: high-fidelity states (the ground-truth UKF over the whole log,
:func:`mfrpinp.core.groundtruth.fuse_log`; with ``hf="truth"`` the log's truth stream), then
samples by
:func:`mfrpinp.core.log_samples.log_samples`, split in time (the final
``train.heldout_fraction`` of every log is held out). Normalisation is fitted on the
training split only. Writes ``OUT/checkpoint/`` (safetensors + JSON), ``OUT/curves.csv``,
``OUT/rmse.png``, ``OUT/nll.png`` and ``OUT/summary.json``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.features import Samples, split_heldout
from mfrpinp.core.log_samples import HfMode, TrainingInputError, log_samples
from mfrpinp.core.streams import SensorLog

log = logging.getLogger(__name__)

CURVE_FIELDS = (
    "iteration",
    "loss",
    "loglik_low",
    "kl_low",
    "loglik_res",
    "kl_res",
    "skipped",
    "heldout_rmse",
    "heldout_nll",
    "heldout_rmse_low",
    "heldout_nll_low",
)


@dataclass
class LogData:
    name: str
    hf_source: str
    train: Samples
    heldout: Samples


def prepare(logs: Sequence[tuple[str, SensorLog]], cfg: Config, hf: HfMode) -> list[LogData]:
    """Samples of every log, split into training and held-out parts."""
    out = []
    for name, sl in logs:
        s, source = log_samples(sl, cfg, hf, name)
        train, held = split_heldout(s, cfg.train.heldout_fraction)
        if len(train) < 2 or len(held) < 1:
            raise TrainingInputError(
                f"{name}: only {len(s)} usable samples (context {cfg.model.context_len}); "
                "the log is too short or has too few high-fidelity states"
            )
        log.info(
            "%s: HF from %s, %d train / %d held-out samples", name, source, len(train), len(held)
        )
        out.append(LogData(name, source, train, held))
    return out


def _even(s: Samples, n: int) -> Samples:
    if len(s) <= n:
        return s
    return s.select(np.linspace(0, len(s) - 1, n).round().astype(np.int64))


def _fmt(v: float | None) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.8g}"


def _plot(out: Path, evals: list[tuple[int, Any]], base: dict[str, dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    its = [i for i, _ in evals]
    for key, fname, ylabel, logy in (
        ("rmse", "rmse.png", "held-out one-step RMSE (6 states)", True),
        ("nll", "nll.png", "held-out Gaussian NLL", False),
    ):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        ax.plot(its, [getattr(m, key) for _, m in evals], "o-", ms=3, label="MFR-PINP (fused)")
        ax.plot(
            its, [getattr(m.heads["low"], key) for _, m in evals], "s--", ms=3, label="LF NP only"
        )
        for name, style in (("g1", ":"), ("g2", "-.")):
            if key in base.get(name, {}):
                ax.axhline(base[name][key], ls=style, c="grey", label=f"{name} dead reckoning")
        if logy:
            ax.set_yscale("log")
        elif evals:
            # The fused curve and the baselines set the range; the LF NP's NLL (σ at its floor
            # while it tracks g1, by design) can be orders of magnitude off the chart.
            fused = [getattr(m, key) for _, m in evals]
            refs = [base[n][key] for n in ("g1", "g2") if key in base.get(n, {})]
            lo = min(fused + refs)
            hi = max([float(np.percentile(fused, 90)), *refs])
            pad = 0.1 * abs(hi - lo) + 1e-9
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)


def run_training(
    cfg: Config,
    log_paths: Sequence[str | Path],
    out: str | Path,
    iterations: int | None = None,
    seed: int | None = None,
    hf: HfMode = "auto",
    progress: bool = True,
) -> dict[str, Any]:
    """Train offline on ``log_paths``; write the outputs into ``out``; return the summary."""
    from tqdm import tqdm

    from mfrpinp.core.model import Trainer, physics_baselines
    from mfrpinp.io.checkpoint import fingerprint, save_checkpoint
    from mfrpinp.io.logs import open_log

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    iterations = cfg.train.iterations if iterations is None else int(iterations)
    seed = cfg.train.seed if seed is None else int(seed)
    data = prepare([(str(p), open_log(p, cfg)) for p in log_paths], cfg, hf)
    train = Samples.concat([d.train for d in data])
    held = _even(Samples.concat([d.heldout for d in data]), cfg.train.max_eval_samples)
    stats = FeatureStats.fit(train)
    trainer = Trainer(cfg.model, cfg.train, stats, seed=seed)
    trainer.add(train)
    base = physics_baselines(cfg.robot, held, train)

    rows: list[dict[str, str]] = []
    m0 = trainer.evaluate(held)
    rows.append(
        {
            "iteration": "0",
            "heldout_rmse": _fmt(m0.rmse),
            "heldout_nll": _fmt(m0.nll),
            "heldout_rmse_low": _fmt(m0.heads["low"].rmse),
            "heldout_nll_low": _fmt(m0.heads["low"].nll),
        }
    )
    t0 = time.perf_counter()
    bar = tqdm(range(iterations), desc="train", unit="it", disable=not progress, leave=False)
    try:
        for _ in bar:
            r = trainer.step()
            row = {
                "iteration": str(r.iteration),
                "loss": _fmt(r.loss),
                "loglik_low": _fmt(r.terms["loglik_low"]),
                "kl_low": _fmt(r.terms["kl_low"]),
                "loglik_res": _fmt(r.terms["loglik_res"]),
                "kl_res": _fmt(r.terms["kl_res"]),
                "skipped": str(int(r.skipped)),
            }
            if r.iteration % cfg.train.eval_every == 0 or r.iteration == iterations:
                m = trainer.evaluate(held)
                row.update(
                    heldout_rmse=_fmt(m.rmse),
                    heldout_nll=_fmt(m.nll),
                    heldout_rmse_low=_fmt(m.heads["low"].rmse),
                    heldout_nll_low=_fmt(m.heads["low"].nll),
                )
                bar.set_postfix(rmse=f"{m.rmse:.4g}", nll=f"{m.nll:.3g}")
            rows.append(row)
    except KeyboardInterrupt:
        log.warning(
            "interrupted at iteration %d; writing what there is", trainer.counters["iteration"]
        )
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    done = trainer.counters["iteration"]
    if trainer.evals[-1][0] != done:
        m = trainer.evaluate(held)
        rows[-1].update(
            heldout_rmse=_fmt(m.rmse),
            heldout_nll=_fmt(m.nll),
            heldout_rmse_low=_fmt(m.heads["low"].rmse),
            heldout_nll_low=_fmt(m.heads["low"].nll),
        )
    final = trainer.evals[-1][1]
    with (out / "curves.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CURVE_FIELDS)
        w.writeheader()
        for row in rows:
            w.writerow({k: row.get(k, "") for k in CURVE_FIELDS})
    _plot(out, trainer.evals, base)
    summary = {
        "logs": [
            {
                "name": d.name,
                "hf_source": d.hf_source,
                "train": len(d.train),
                "heldout": len(d.heldout),
            }
            for d in data
        ],
        "fingerprint": fingerprint(cfg),
        "seed": seed,
        "iterations": done,
        "seconds": elapsed,
        "iterations_per_s": done / elapsed if elapsed > 0 else None,
        "batch_size": cfg.train.batch_size,
        "train_samples": len(train),
        "heldout_samples": len(held),
        "counters": dict(trainer.counters),
        "initial": m0.as_dict(),
        "final": final.as_dict(),
        "baselines": base,
    }
    save_checkpoint(
        out / "checkpoint",
        trainer.model,
        cfg,
        counters=trainer.counters,
        optimizer=trainer.optimizer_arrays(),
        extra={"final_heldout": final.as_dict(), "baselines": base, "seed": seed},
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
