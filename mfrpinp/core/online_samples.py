"""Online sample building for the trainer: the recent streams → new LF and HF samples.

The trainer service receives wheel samples, fused (HF) states and the inference's published
estimates one by one. Every ``trainer.build_every`` wheel samples this builder runs the shared
feature builder (:mod:`mfrpinp.core.features`, the code offline training and inference use) over
the last ``trainer.history_s`` seconds (for HF samples, of the newest HF state: HF states may
arrive up to ``trainer.hf_max_lag_s`` behind the wheels) and returns only the samples it has not
returned before (each target stamp once):

* **HF samples** (``D^high``): anchors and labels are the HF states aligned to the wheel stamps
  (:func:`~mfrpinp.core.features.samples_from_hf`), read through the one label operator
  (:func:`~mfrpinp.core.label_smoother.hf_label_states`, the smoother by default) over the
  history; only labelled ones, and only for wheel stamps at least
  :func:`~mfrpinp.core.label_smoother.label_lag_s` behind the newest HF state, where the
  smoothed label no longer waits on later states (a fixed-lag smoother).
* **LF samples** (``D^low``): anchors are the inference's own estimates at the wheel stamps
  (an estimate is *for* a wheel stamp, ``target_stamp_ns``), no label — the LF NP's target is
  g1 of the anchor, so it learns on the anchors it meets inside a recursion, HF or not.

Stream time (:mod:`mfrpinp.core.stream_clock`): each of the four series has its clock. A stamp
at or behind its series' newest is stale (dropped, counted per series); one more than
``rates.clock_reset_s`` behind it means the source restarted its clock: every series is cleared
(nothing kept belongs to the new time line) and the samples already returned are forgotten, so
the new time line's samples are built and returned from its start (``clock_resets``).

Pure: no bus, no clock.
"""

from __future__ import annotations

import collections

import numpy as np

from mfrpinp.config import Config
from mfrpinp.core.features import Samples, align_imu, align_states, build_samples, samples_from_hf
from mfrpinp.core.label_smoother import hf_label_states, label_lag_s
from mfrpinp.core.stream_clock import StreamClock, Tick, reset_ns
from mfrpinp.core.units import NS


class _Series:
    """A time-ordered ``(stamp_ns, vector)`` history trimmed to a horizon, with its clock."""

    def __init__(self, reset_ns: int) -> None:
        self.items: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self.clock = StreamClock(reset_ns)

    def add(self, t: int, v: np.ndarray) -> Tick:
        """Append unless stale (late or duplicated: the builder only moves forward); on a
        restart the caller clears every series, this one included, before it is appended."""
        tick = self.clock.observe(int(t))
        if tick is not Tick.STALE:
            self.items.append((int(t), np.asarray(v, dtype=np.float64)))
        return tick

    def clear(self) -> None:
        """Forget the items and the clock (another series' source restarted)."""
        self.items.clear()
        self.clock.forget()

    def trim(self, horizon_ns: int) -> None:
        while self.items and self.items[0][0] < horizon_ns:
            self.items.popleft()

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.array([t for t, _ in self.items], dtype=np.int64),
            np.stack([v for _, v in self.items]),
        )

    def __len__(self) -> int:
        return len(self.items)


class OnlineSampleBuilder:
    """Recent wheels + HF states + estimates → new HF and LF samples (see module docstring)."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        r = reset_ns(cfg)
        self.wheels, self.hf, self.est, self.imu = _Series(r), _Series(r), _Series(r), _Series(r)
        self.last_hf_stamp = -1
        self.last_lf_stamp = -1
        self.since_build = 0
        self.clock_resets = 0
        self.returned = {"hf_samples": 0, "lf_samples": 0}  # samples built and returned

    def _series(self) -> dict[str, _Series]:
        return {"wheels": self.wheels, "hf": self.hf, "estimates": self.est, "imu": self.imu}

    def _add(self, series: _Series, t: int, v: np.ndarray) -> bool:
        """Add to ``series`` by its clock (see the module docstring); False when stale."""
        t = int(t)
        if series.clock.peek(t) is Tick.RESTART:
            for s in self._series().values():
                if s is not series:
                    s.clear()
            series.items.clear()  # its clock moves to ``t`` (and counts) in add()
            self.last_hf_stamp = self.last_lf_stamp = -1
            self.since_build = 0
            self.clock_resets += 1
        return series.add(t, v) is not Tick.STALE

    def counters(self) -> dict[str, int]:
        """``hf_samples``/``lf_samples`` returned, ``clock_resets`` and, per series,
        ``stale_<series>`` (stamps dropped as stale)."""
        c = {f"stale_{k}": s.clock.stale for k, s in self._series().items()}
        c["clock_resets"] = self.clock_resets
        c.update(self.returned)
        return c

    def _trim(self, now_ns: int) -> None:
        tc = self.cfg.trainer
        keep = int(tc.history_s * NS)
        horizon = now_ns - keep
        if len(self.hf):
            # The HF states arrive behind the wheels (the ground truth's reorder buffer, its
            # backlog under load): trimmed by the newest wheel alone, a lag beyond history_s left
            # no wheel for any label and the trainer got no HF sample (seen under CI load, ~10 s
            # of lag). Keep the history of the newest HF state too, up to hf_max_lag_s.
            floor = now_ns - int(tc.hf_max_lag_s * NS) - keep
            horizon = max(floor, min(horizon, self.hf.items[-1][0] - keep))
        for s in (self.wheels, self.hf, self.est, self.imu):
            s.trim(horizon)

    def add_wheels(self, t: int, omega: np.ndarray) -> tuple[Samples | None, Samples | None]:
        """A wheel sample; every ``build_every`` of them, the new ``(HF, LF)`` samples."""
        if not self._add(self.wheels, t, omega):
            return None, None
        self._trim(int(t))
        self.since_build += 1
        if self.since_build < self.cfg.trainer.build_every:
            return None, None
        self.since_build = 0
        return self.build_hf(), self.build_lf()

    def add_hf(self, t: int, state: np.ndarray) -> None:
        self._add(self.hf, t, state)

    def add_estimate(self, target_t: int, mean: np.ndarray) -> None:
        self._add(self.est, target_t, mean)

    def add_imu(self, t: int, gyro_z: float, accel_xy: np.ndarray) -> None:
        v = np.array([gyro_z, *np.asarray(accel_xy, dtype=np.float64).reshape(2)])
        if np.all(np.isfinite(v)):
            self._add(self.imu, t, v)

    def _imu_at(self, w_t: np.ndarray) -> np.ndarray | None:
        """IMU features at the wheel stamps, as :func:`~mfrpinp.core.features.align_imu`."""
        age = self.cfg.model.imu_age
        if age is None or not len(self.imu):
            return None
        i_t, i_v = self.imu.arrays()
        return align_imu(w_t, i_t, i_v[:, 0], i_v[:, 1:], age)

    def _enough(self, series: _Series) -> bool:
        return len(self.wheels) >= self.cfg.model.context_len + 2 and len(series) >= 2

    def build_hf(self) -> Samples | None:
        if not self._enough(self.hf):
            return None
        mc = self.cfg.model
        h_t, h_x = self.hf.arrays()
        h_x = hf_label_states(self.cfg, h_t, h_x)
        w_t, w_u = self._wheels_until(int(h_t[-1]) - int(label_lag_s(self.cfg) * NS))
        s = samples_from_hf(
            w_t, w_u, h_t, h_x, self.cfg.robot, mc.context_len, mc.hf_max_age_s, mc.max_step_s,
            imu=self._imu_at(w_t),
        )  # fmt: skip
        s = self._new(s, s.has_label, self.last_hf_stamp)
        if s is not None:
            self.last_hf_stamp = int(s.stamp_ns.max())
            self.returned["hf_samples"] += len(s)
        return s

    def build_lf(self) -> Samples | None:
        if not self._enough(self.est):
            return None
        mc = self.cfg.model
        e_t, e_x = self.est.arrays()
        w_t, w_u = self._wheels_until(int(e_t[-1]))
        # Only the last history_s of them (the wheels may reach further back for lagging HF
        # states, see _trim; the estimates do not lag like that).
        first = int(np.searchsorted(w_t, int(e_t[-1]) - int(self.cfg.trainer.history_s * NS)))
        w_t, w_u = w_t[first:], w_u[first:]
        # Estimates are stamped exactly at wheel stamps: age 0 (a tolerance of 1 ms).
        anchors, valid = align_states(w_t, e_t, e_x, 1e-3)
        none = np.zeros(valid.shape, dtype=bool)
        s = build_samples(
            w_t, w_u, anchors, valid, self.cfg.robot, mc.context_len,
            labels=np.full_like(anchors, np.nan), label_valid=none, max_step_s=mc.max_step_s,
            imu=self._imu_at(w_t),
        )  # fmt: skip
        s = self._new(s, np.ones(len(s), dtype=bool), self.last_lf_stamp)
        if s is not None:
            self.last_lf_stamp = int(s.stamp_ns.max())
            self.returned["lf_samples"] += len(s)
        return s

    def _wheels_until(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Wheel samples stamped ≤ ``t_ns``. The HF state (or estimate) for a wheel stamp arrives
        after it: a newer wheel sample would get an anchor or label extrapolated from an older
        state, which the offline builder never sees. Those samples wait for the next build."""
        w_t, w_u = self.wheels.arrays()
        n = int(np.searchsorted(w_t, t_ns, side="right"))
        return w_t[:n], w_u[:n]

    @staticmethod
    def _new(s: Samples, keep: np.ndarray, last: int) -> Samples | None:
        keep = keep & (s.stamp_ns > last)
        return s.select(np.flatnonzero(keep)) if np.any(keep) else None
