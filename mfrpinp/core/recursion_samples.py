"""Training samples anchored on the estimator's own recursion: the model trained as it is served.

Inside an HF denial the estimator's anchor ``x̂_k`` is its own previous estimate (drifted
velocity, heading off by the gyro's residual bias), and the newest context residual is its own
correction, not an observed one. A model trained only on HF anchors has never seen such inputs
(measured: its one-step error beats g2's by 23 %, yet inside a recursion its velocity is worse
than g2's). These samples show it exactly those inputs:

* anchors and context: the states of the shipped estimator
  (:func:`~mfrpinp.core.estimator_replay.replay_estimator`, the same filter the robot runs, with
  the current model or g2) over denial windows of a *training* log, built by the one feature
  builder (:func:`~mfrpinp.core.features.build_samples`), ``residual_observed`` False;
* label: the HF one-step motion ``to_increment(x^HF_{k+1}, x^HF_k)`` — what the robot really
  did over the step, in the body frame — read from the label states (the smoothed HF states,
  :func:`~mfrpinp.core.label_smoother.hf_label_states`, while the estimator is fed the fused
  ones, as a robot's is). From a drifted anchor the model is taught the true
  motion (displacement, heading change, body velocity, yaw rate), never to jump back towards
  the HF state, which it cannot know inside a denial.

Pure: no I/O.
"""

from __future__ import annotations

import collections
import copy

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.estimator_replay import ReplayStreams, replay_estimator
from mfrpinp.core.features import Samples, align_states, build_samples, log_imu_features
from mfrpinp.core.increments import to_increment
from mfrpinp.core.label_smoother import hf_label_states
from mfrpinp.core.predictors import Predict
from mfrpinp.core.stream_clock import StreamClock, Tick
from mfrpinp.core.streams import ImuStream
from mfrpinp.core.units import NS


def denial_windows(t_from: int, t_to: int, deny_s: float, warm_s: float) -> list[tuple[int, int]]:
    """Back-to-back ``(deny_from, deny_to)`` windows [ns] in ``[t_from, t_to]``, each preceded
    by ``warm_s`` of HF-fed warm-up (so a window starts ``warm_s`` after the previous one's end).
    """
    out, t = [], t_from + int(warm_s * NS)
    while t + int(deny_s * NS) <= t_to:
        out.append((t, t + int(deny_s * NS)))
        t += int((deny_s + warm_s) * NS)
    return out


def recursion_samples(
    cfg: Config,
    streams: ReplayStreams,
    windows: list[tuple[int, int]],
    warm_s: float,
    model=None,
    predict: Predict | None = None,
    label_state: np.ndarray | None = None,
) -> Samples:
    """Labelled samples anchored on the estimator's recursion over each denial window.

    Args:
        streams: the (training) log's wheels, IMU and fused HF states (an HF distance only
            sets the replay's drift_std, which the samples do not read).
        windows: ``(deny_from, deny_to)`` [ns]; each run starts ``warm_s`` before with HF.
        model / predict: the model whose recursion anchors the samples (None: g2's filter).
        label_state: ``[M, 6]`` the states the labels are read from, at ``streams.hf_ns``
            (default: :func:`~mfrpinp.core.label_smoother.hf_label_states` of its states).

    Returns:
        Samples with ``residual_observed`` False and HF one-step labels (see module docstring);
        empty when no window yields a full context.
    """
    mc = cfg.model
    wheel_ns, omega, hf_ns = streams.wheel_ns, streams.omega, streams.hf_ns
    if label_state is None:
        label_state = hf_label_states(cfg, hf_ns, streams.hf_state)
    hf, hf_ok = align_states(wheel_ns, hf_ns, label_state, mc.hf_max_age_s)
    feats = log_imu_features(wheel_ns, streams.imu, mc.imu_age)
    parts: list[Samples] = []
    for t0, t1 in windows:
        r = replay_estimator(
            cfg, streams, t0 - int(warm_s * NS), t1, deny_from=t0, model=model, predict=predict
        )
        inside = r.index[np.isfinite(r.denied_s)]
        if inside.size < mc.context_len + 2:
            continue
        anchors = np.full((wheel_ns.shape[0], 6), np.nan)
        anchors[r.index] = r.mean
        valid = np.zeros(wheel_ns.shape[0], dtype=bool)
        valid[r.index] = True
        s = build_samples(
            wheel_ns, omega, np.nan_to_num(anchors), valid, cfg.robot, mc.context_len,
            labels=hf, label_valid=hf_ok, max_step_s=mc.max_step_s, imu=feats,
        )  # fmt: skip
        # Only targets inside the denial (their whole window is the recursion's), labelled
        # with the HF motion of the step.
        k = s.index
        keep = (k >= inside[0] + mc.context_len) & (k + 1 <= inside[-1])
        keep &= hf_ok[k] & hf_ok[np.minimum(k + 1, len(hf) - 1)]
        s = s.select(keep)
        if len(s) == 0:
            continue
        a = s.arrays()
        a["label"] = to_increment(hf[s.index + 1], hf[s.index])
        a["has_label"] = np.ones(len(s), dtype=bool)
        a["residual_observed"] = np.zeros(len(s), dtype=bool)
        parts.append(Samples(**a))
    if not parts:
        return build_samples(
            wheel_ns[:0], omega[:0], np.zeros((0, 6)), np.zeros(0, bool), cfg.robot,
            mc.context_len,
        )  # fmt: skip
    return Samples.concat(parts)


class RecentStreams:
    """The last ``keep_s`` of wheels, IMU and HF states, as arrays for
    :func:`recursion_samples` — the online trainer's view of what the robot just did.

    Fed one message at a time (stamps must increase per stream; others are dropped and counted
    in ``dropped``; one more than ``reset_ns`` behind its stream's newest means the source
    restarted its clock — :mod:`mfrpinp.core.stream_clock` — and everything kept is cleared,
    counted in ``restarts``); :meth:`window` returns
    ``(deny_from, deny_to)`` for the newest denial that fits: ``warm_s`` of HF-fed run-in,
    then ``deny_s`` whose HF states are withheld — but whose HF states exist, so every step
    can be labelled.
    """

    def __init__(self, keep_s: float, reset_ns: int) -> None:
        """``keep_s``: how much of each stream is kept [s]; ``reset_ns``: a stamp this far behind
        its stream's newest is a restarted clock (``rates.clock_reset_s``)."""
        self.keep_ns = int(keep_s * NS)
        self.reset_ns = int(reset_ns)
        self.wheels: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self.imu: collections.deque[tuple[int, np.ndarray, np.ndarray]] = collections.deque()
        self.hf: collections.deque[tuple[int, np.ndarray, np.ndarray]] = collections.deque()
        self._clocks = {k: StreamClock(self.reset_ns) for k in ("wheels", "imu", "hf")}
        self.dropped = 0
        self.restarts = 0

    def snapshot(self) -> RecentStreams:
        """A copy to read while the original keeps being fed (its arrays are not mutated)."""
        out = RecentStreams(self.keep_ns / NS, self.reset_ns)
        out.wheels, out.imu, out.hf = (
            collections.deque(self.wheels),
            collections.deque(self.imu),
            collections.deque(self.hf),
        )
        out._clocks = {k: copy.copy(c) for k, c in self._clocks.items()}
        return out

    def _push(self, stream: str, item: tuple) -> None:
        q: collections.deque = getattr(self, stream)
        tick = self._clocks[stream].observe(item[0])
        if tick is Tick.RESTART:
            # A source restarted its clock (a log replayed again): what is kept belongs to
            # another time line, and keeping it would refuse every new sample.
            for name, clock in self._clocks.items():
                getattr(self, name).clear()
                if name != stream:
                    clock.forget()
            self.restarts += 1
        elif tick is Tick.STALE:
            self.dropped += 1
            return
        q.append(item)
        while q and q[0][0] < item[0] - self.keep_ns:
            q.popleft()

    def add_wheels(self, t_ns: int, omega: np.ndarray) -> None:
        self._push("wheels", (int(t_ns), np.asarray(omega, dtype=float).reshape(2)))

    def add_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        g = np.asarray(gyro, dtype=float).reshape(3)
        a = np.asarray(accel, dtype=float).reshape(3)
        self._push("imu", (int(t_ns), g, a))

    def add_hf(self, t_ns: int, state: np.ndarray, cov: np.ndarray) -> None:
        s = np.asarray(state, dtype=float).reshape(6)
        c = np.asarray(cov, dtype=float).reshape(6, 6)
        self._push("hf", (int(t_ns), s, c))

    def window(self, deny_s: float, warm_s: float) -> tuple[int, int] | None:
        """The newest ``(deny_from, deny_to)`` with HF states and wheels over all of
        ``[deny_from − warm_s, deny_to]``, or None."""
        if not self.wheels or not self.hf:
            return None
        t_to = min(self.wheels[-1][0], self.hf[-1][0])
        t_from = max(self.wheels[0][0], self.hf[0][0])
        deny_to = t_to
        deny_from = deny_to - int(deny_s * NS)
        if deny_from - int(warm_s * NS) < t_from:
            return None
        return deny_from, deny_to

    def streams(self) -> ReplayStreams:
        """What is kept, as arrays: ``wheel_ns [K]``, ``omega [K, 2]``, ``imu`` (None when no
        IMU sample is kept), ``hf_ns [M]``, ``hf_state [M, 6]``, ``hf_cov [M, 6, 6]``; no HF
        distance (the estimator counts its own)."""
        wn = np.array([t for t, _ in self.wheels], dtype=np.int64)
        om = np.array([u for _, u in self.wheels]).reshape(-1, 2)
        imu = None
        if self.imu:
            imu = ImuStream(
                np.array([t for t, _, _ in self.imu], dtype=np.int64),
                np.stack([g for _, g, _ in self.imu]),
                np.stack([a for _, _, a in self.imu]),
            )
        hn = np.array([t for t, _, _ in self.hf], dtype=np.int64)
        hs = np.stack([s for _, s, _ in self.hf]).reshape(-1, 6)
        hc = np.stack([c for _, _, c in self.hf]).reshape(-1, 6, 6)
        return ReplayStreams(wn, om, imu, hn, hs, hc)


def online_recursion_samples(
    cfg: Config, recent: RecentStreams, model=None, predict: Predict | None = None
) -> Samples | None:
    """Samples anchored on the model's own recursion over the newest denial that fits in
    ``recent`` (``train.recursion_deny_s`` after ``recursion_warm_s``); None when none fits."""
    tc = cfg.train
    win = recent.window(tc.recursion_deny_s, tc.recursion_warm_s)
    if win is None:
        return None
    return recursion_samples(cfg, recent.streams(), [win], tc.recursion_warm_s, model, predict)
