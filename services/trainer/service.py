"""trainer service: Algorithm 1's training phase, online, over the bus.

* The dispatcher thread receives wheels, state/groundtruth and state/estimate, keeps a few
  seconds of each and, every ``trainer.build_every`` wheel samples, builds new samples with
  :class:`~mfrpinp.core.online_samples.OnlineSampleBuilder` (the *shared* feature builder):
  HF samples (HF anchors and labels) for the HF replay buffer, LF samples (anchored on the
  inference's estimates) for the LF replay buffer — Algorithm 1's two buffers.
* Once ``warmup_samples`` HF samples are buffered (or at once from ``--seed-log``), feature
  statistics are fitted on them and a training thread runs :class:`Trainer` steps
  continuously (non-finite batches skipped inside it).
* Trained as served: every ``trainer.recursion_every_s`` of stream time the training thread runs
  the shipped estimator with the current model over the newest ``train.recursion_deny_s`` of
  the stream, HF withheld (:func:`~mfrpinp.core.recursion_samples.online_recursion_samples`),
  and those samples — anchored on the model's own recursion, labelled with the HF motion —
  join the HF buffer, as the offline eval's do.
* Weights are published (BULK QoS) every K iterations or T seconds, and served to late joiners
  by a queryable. A weights message is built from finite arrays only; anything else is refused
  and counted, never published.
* The state (weights, optimiser, counters, both replay buffers, weights version) is checkpointed
  atomically every ``checkpoint_every_s`` and on SIGTERM; a restart resumes from it, so the
  weights version keeps increasing.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from pydantic import ValidationError

from mfrpinp.bus.qos import BULK, SENSOR
from mfrpinp.bus.service import ServiceRuntime
from mfrpinp.config import Config
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.features import Samples
from mfrpinp.core.log_samples import TrainingInputError, log_samples
from mfrpinp.core.model.trainer import Trainer
from mfrpinp.core.online_samples import OnlineSampleBuilder
from mfrpinp.core.recursion_samples import RecentStreams, online_recursion_samples
from mfrpinp.core.signing import Signer
from mfrpinp.core.stream_clock import reset_ns
from mfrpinp.core.streams import SensorLog
from mfrpinp.core.units import NS
from mfrpinp.io.checkpoint import (
    CheckpointError,
    load_checkpoint,
    model_to_weights,
    save_checkpoint,
)
from mfrpinp.io.keys import KeyFileError, signer_from_config
from mfrpinp.io.replay import load_replay, save_replay
from mfrpinp.schemas import Estimate, FusedState, Imu, Weights, Wheels

log = logging.getLogger(__name__)


class TrainerState:
    """Trainer + versioning + persistence; shared by the dispatcher and the training thread."""

    def __init__(self, cfg: Config, state_dir: Path | None, signer: Signer | None = None) -> None:
        self.cfg = cfg
        self.signer = signer  # signs every weights message (None: security off)
        # The online batch may differ from the offline one (trainer.batch_size).
        batch = cfg.trainer.batch_size or cfg.train.batch_size
        self.train_cfg = cfg.train.model_copy(update={"batch_size": batch})
        self.state_dir = state_dir
        self.lock = threading.Lock()
        self.trainer: Trainer | None = None
        self.pending: list[Samples] = []
        self.intake: collections.deque[tuple[str, Samples]] = collections.deque()
        self.version = 0
        self.latest: Weights | None = None
        self.counters = {"publish_refused": 0, "samples_refused": 0, "resumed": 0}
        if state_dir is not None and (state_dir / "checkpoint" / "meta.json").is_file():
            self._resume(state_dir)

    # -- persistence -----------------------------------------------------------------------
    def _resume(self, d: Path) -> None:
        try:
            ck = load_checkpoint(d / "checkpoint", self.cfg)
            tr = Trainer(self.cfg.model, self.train_cfg, model=ck.model)
            if ck.optimizer:
                tr.load_optimizer_arrays(ck.optimizer)
            tr.counters.update({k: int(v) for k, v in ck.meta.get("counters", {}).items()})
            cap = self.cfg.train.buffer_size
            if (d / "replay.safetensors").is_file():
                tr.buffer = load_replay(d / "replay.safetensors", cap)
            if (d / "replay_lf.safetensors").is_file():
                tr.lf_buffer = load_replay(d / "replay_lf.safetensors", cap)
            self.version = int(ck.meta.get("extra", {}).get("weights_version", 0))
        except (CheckpointError, OSError, ValueError, KeyError) as exc:
            log.error("cannot resume from %s (%s); starting fresh", d, exc)
            return
        self.trainer = tr
        self.counters["resumed"] = 1
        log.info(
            "resumed: iteration %d, weights v%d, %d HF + %d LF samples",
            tr.counters["iteration"],
            self.version,
            len(tr.buffer),
            len(tr.lf_buffer),
        )
        self.publishable()

    def checkpoint(self) -> bool:
        if self.state_dir is None or self.trainer is None:
            return False
        with self.lock:
            tr = self.trainer
            self.state_dir.mkdir(parents=True, exist_ok=True)
            save_checkpoint(
                self.state_dir / "checkpoint",
                tr.model,
                self.cfg,
                counters=dict(tr.counters),
                optimizer=tr.optimizer_arrays(),
                extra={"weights_version": self.version},
            )
            save_replay(tr.buffer, self.state_dir / "replay.safetensors")
            save_replay(tr.lf_buffer, self.state_dir / "replay_lf.safetensors")
        return True

    # -- data and training -------------------------------------------------------------------
    def add(self, s: Samples, fidelity: str = "high") -> None:
        """Called on the dispatcher thread: never waits for a training step."""
        self.intake.append((fidelity, s))

    def _drain(self) -> None:
        """Move new samples into the buffers (lock held, between training steps)."""
        while self.intake:
            fidelity, s = self.intake.popleft()
            if fidelity == "low":
                self._add_lf(s)
            else:
                self._add(s)

    def _add_lf(self, s: Samples) -> None:
        if self.trainer is None:
            return  # before warm-up there are no estimates worth learning from anyway
        try:
            self.trainer.add_lf(s)
        except ValueError:
            self.counters["samples_refused"] += 1

    def _add(self, s: Samples) -> None:
        try:
            if self.trainer is not None:
                self.trainer.add(s)
                return
            s.check_finite(need_label=True)
        except ValueError:
            self.counters["samples_refused"] += 1
            return
        self.pending.append(s)
        if sum(len(p) for p in self.pending) >= self.cfg.trainer.warmup_samples:
            allsamp = Samples.concat(self.pending)
            self.pending = []
            self.trainer = Trainer(self.cfg.model, self.train_cfg, stats=FeatureStats.fit(allsamp))
            self.trainer.add(allsamp)
            log.info("warm-up done: training on %d samples", len(allsamp))

    def seed(self, s: Samples, name: str) -> None:
        """Start from a recorded log's samples: training starts at once, without warm-up.

        A trainer resumed from its checkpoint already holds its replay buffer (possibly with
        this very log in it), so the seed is not added twice.
        """
        with self.lock:
            if self.trainer is not None:
                log.info("seed log %s not added: resumed from a checkpoint", name)
                return
            try:
                s.check_finite(need_label=True)
            except ValueError as exc:
                log.error("seed log %s refused: %s", name, exc)
                self.counters["samples_refused"] += 1
                return
            allsamp = Samples.concat([*self.pending, s])
            self.pending = []
            self.trainer = Trainer(self.cfg.model, self.train_cfg, stats=FeatureStats.fit(allsamp))
            self.trainer.add(allsamp)
            self.counters["seed_samples"] = self.counters.get("seed_samples", 0) + len(s)
            log.info("seeded from %s: training on %d samples", name, len(allsamp))

    def add_recursion_samples(self, recent: RecentStreams, lock: threading.Lock) -> int:
        """Samples anchored on the current model's recursion over the newest denial window
        of ``recent`` (read under ``lock``) into the HF buffer; returns how many."""
        if self.trainer is None:
            return 0
        with lock:
            snap = recent.snapshot()
        with self.lock:
            model = self.trainer.model
            model.eval()
            try:
                s = online_recursion_samples(self.cfg, snap, model)
            except ValueError as exc:  # bad stream content: counted, training goes on
                log.warning("recursion samples refused: %s", exc)
                self.counters["samples_refused"] += 1
                s = None
            finally:
                model.train()
        if s is None or len(s) == 0:
            return 0
        self.add(s, "high")
        self.counters["recursion_samples"] = self.counters.get("recursion_samples", 0) + len(s)
        return len(s)

    def step(self) -> bool:
        with self.lock:
            self._drain()
            if self.trainer is None:
                return False
            self.trainer.step()
            if len(self.trainer.history) > 1000:
                del self.trainer.history[:-100]  # an online run is unbounded; keep it small
            return True

    def publishable(self) -> Weights | None:
        """Bump the version and build the weights message (None if refused)."""
        with self.lock:
            if self.trainer is None:
                return None
            try:
                msg = model_to_weights(
                    self.trainer.model,
                    self.cfg,
                    self.version + 1,
                    stamp_ns=time.time_ns(),
                    meta={"iteration": int(self.trainer.counters["iteration"])},
                )
                if self.signer is not None:
                    msg = self.signer.sign(msg)
            except (ValidationError, CheckpointError, ValueError) as exc:
                self.counters["publish_refused"] += 1
                log.error("refusing to publish weights: %s", exc)
                return None
            self.version += 1
            self.latest = msg
            return msg

    def health(self) -> tuple[dict[str, int], dict[str, float]]:
        with self.lock:
            c = dict(self.counters)
            g: dict[str, float] = {"weights_version": float(self.version)}
            if self.trainer is None:
                c["buffer"] = sum(len(p) for p in self.pending)
                return c, g
            tr = self.trainer
            c.update({f"trainer.{k}": int(v) for k, v in tr.counters.items()})
            c["buffer"] = len(tr.buffer)
            c["buffer_lf"] = len(tr.lf_buffer)
            good = [r.loss for r in tr.history[-20:] if not r.skipped]
            if good:
                g["loss"] = float(np.mean(good))
            return c, g


def load_seed_logs(paths: Sequence[Path], cfg: Config) -> list[tuple[str, SensorLog]]:
    """Open the seed logs (fails fast, before the service starts, on a bad file)."""
    from mfrpinp.io.logs import open_log

    return [(str(p), open_log(p, cfg)) for p in paths]


def run(
    cfg: Config,
    state_dir: Path | None = None,
    install_signals: bool = True,
    seed_logs: Sequence[tuple[str, SensorLog]] = (),
) -> int:
    """Run the trainer until stopped. ``seed_logs``: recorded logs (see :func:`load_seed_logs`)
    whose samples start the training at once (their HF states: the log's fused states, or the
    ground-truth UKF run over it)."""
    torch.set_num_threads(cfg.trainer.threads)
    try:
        signer = signer_from_config(cfg.security, "trainer")
    except KeyFileError as exc:
        log.error("cannot start: %s", exc)
        return 2
    st = TrainerState(cfg, state_dir, signer)
    builder = OnlineSampleBuilder(cfg)
    tc = cfg.trainer
    # What the robot just did, for samples anchored on the model's own recursion.
    recent = RecentStreams(
        cfg.train.recursion_warm_s + cfg.train.recursion_deny_s + 2.0, reset_ns(cfg)
    )
    recent_lock = threading.Lock()  # the dispatcher writes, the training thread reads

    with ServiceRuntime(cfg, "trainer", install_signals=install_signals) as rt:
        pub = rt.bus.publisher(rt.keys.weights, BULK)

        lf_ok = cfg.model.lf_target == "g1"  # LF samples carry no HF label

        def on_wheels(m: Wheels, _k: str) -> None:
            with recent_lock:
                recent.add_wheels(m.stamp_ns, m.omega)
            hf, lf = builder.add_wheels(m.stamp_ns, np.asarray(m.omega))
            if hf is not None:
                st.add(hf, "high")
            if lf is not None and lf_ok:
                st.add(lf, "low")

        def on_hf(m: FusedState, _k: str) -> None:
            if not m.high_fidelity:  # encoders+IMU only (HF denied): not a label
                rt.bus.counters.inc("hf_lf_only_ignored")
                return
            builder.add_hf(m.stamp_ns, np.asarray(m.mean))
            with recent_lock:
                recent.add_hf(m.stamp_ns, m.mean, m.cov)

        def on_estimate(m: Estimate, _k: str) -> None:
            builder.add_estimate(m.target_stamp_ns, np.asarray(m.mean))

        def on_imu(m: Imu, _k: str) -> None:
            if cfg.model.imu_features:
                builder.add_imu(m.stamp_ns, float(m.gyro[2]), np.asarray(m.accel)[:2])
            with recent_lock:
                recent.add_imu(m.stamp_ns, m.gyro, m.accel)

        def counters() -> dict[str, int]:
            c, g = st.health()
            rt.gauges.update(g)
            # Stream time of the online samples (stale stamps, restarted clocks) and the recent
            # streams behind the recursion samples; plain ints, read without the dispatcher.
            c.update({f"samples.{k}": v for k, v in builder.counters().items()})
            c["recent.dropped"], c["recent.restarts"] = recent.dropped, recent.restarts
            return c

        rt.bus.subscribe(rt.keys.wheels, Wheels, on_wheels, SENSOR)
        rt.bus.subscribe(rt.keys.groundtruth, FusedState, on_hf, SENSOR)
        rt.bus.subscribe(rt.keys.estimate, Estimate, on_estimate, SENSOR)
        if cfg.model.imu_features or cfg.inference.fuse_gyro:
            rt.bus.subscribe(rt.keys.imu, Imu, on_imu, SENSOR)
        rt.bus.serve_latest(rt.keys.weights, lambda: st.latest)
        rt.extra_counters.append(counters)
        rt.info["state_dir"] = str(state_dir) if state_dir else "none"
        if signer is not None:
            rt.info.update({"signing_key_id": signer.key_id, "run_id": signer.run_id})
        rt.status = "ok"
        if st.latest is not None:
            pub.put(st.latest)

        for name, sl in seed_logs:
            if rt.stop.is_set() or st.counters["resumed"]:
                break
            try:
                samples, source = log_samples(sl, cfg, "auto", name)
            except TrainingInputError as exc:
                log.error("seed log refused: %s", exc)
                st.counters["samples_refused"] += 1
                continue
            log.info("seed log %s: %d samples (HF from %s)", name, len(samples), source)
            st.seed(samples, name)
        last_pub = last_ck = time.monotonic()
        last_rec_ns: int | None = None  # stream time of the last recursion-sample round
        iters_since = 0
        t_start = time.monotonic()
        first_logged = False
        while not rt.stop.is_set():
            if not st.step():
                rt.stop.wait(0.1)  # warming up: wait for samples (or a stop)
                continue
            iters_since += 1
            with recent_lock:
                newest = recent.wheels[-1][0] if recent.wheels else None
            if tc.recursion_every_s > 0 and newest is not None:
                if last_rec_ns is None or last_rec_ns > newest:  # first, or the clock restarted
                    last_rec_ns = newest
                elif newest - last_rec_ns >= tc.recursion_every_s * NS:
                    last_rec_ns = newest
                    n = st.add_recursion_samples(recent, recent_lock)
                    if n:
                        log.info("added %d samples anchored on the model's own recursion", n)
            now = time.monotonic()
            if iters_since >= tc.publish_every_iterations or now - last_pub >= tc.publish_every_s:
                msg = st.publishable()
                if msg is not None:
                    pub.put(msg)
                    if not first_logged:
                        log.info("first weights after %.1f s", now - t_start)
                        rt.info["first_weights_s"] = f"{now - t_start:.1f}"
                        first_logged = True
                iters_since, last_pub = 0, now
            if now - last_ck >= tc.checkpoint_every_s:
                st.checkpoint()
                last_ck = now
        if st.checkpoint():
            log.info("checkpointed to %s", state_dir)
    return 0
