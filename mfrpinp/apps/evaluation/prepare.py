"""A scenario's data made ready to evaluate: the full-sensor fused states (labels, and the
reference on real logs), the robot identified on the training part, the split, the test
segments with the LF-only UKF's run over each, and the calibration reference."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mfrpinp.apps.evaluation.scenarios import Scenario
from mfrpinp.apps.evaluation.splits import Split, segments, split_samples, split_times
from mfrpinp.config import Config
from mfrpinp.core.conformal import ConformalCalibrator
from mfrpinp.core.estimator_replay import ReplayStreams
from mfrpinp.core.features import Samples, align_states, log_imu_features, samples_from_hf
from mfrpinp.core.groundtruth import fuse_log
from mfrpinp.core.hf_drift import travelled_m
from mfrpinp.core.label_smoother import hf_label_states
from mfrpinp.core.streams import FusedStream, SensorLog
from mfrpinp.errors import MfrpinpError


class EvalInputError(MfrpinpError):
    """The scenario's data cannot be evaluated (too few samples, no HF states …)."""


@dataclass
class EvalData:
    """Everything the pipeline reads from the scenario's log, computed once.

    ``cfg``: the scenario's config, with the identified robot where identification ran.
    ``fused``: the full-sensor fused states; ``lf_fused[i]``: the UKF's fused states with the
    HF streams withheld on test segment ``segs[i]`` (wheel rows ``(i0, i1)``).
    ``rec_labels [M, 6]``: the fused states read with the training label operator;
    ``cref [K, 6]`` / ``cref_ok [K]``: those at the wheel rows (the calibration reference, what
    a robot has — never the simulator's truth). ``streams``: what the estimator replays read,
    the log's wheels and IMU with the fused states and the HF odometry's distance travelled at
    each [m]. ``notes``: the report's notes so far, in order.
    """

    cfg: Config
    fused: FusedStream
    cuts: tuple[int, int]
    identified: dict | None
    segs: list[tuple[int, int]]
    lf_fused: list[FusedStream]
    split: Split
    rec_labels: np.ndarray
    cref: np.ndarray
    cref_ok: np.ndarray
    streams: ReplayStreams
    notes: list[str]


def usable_samples(sl: SensorLog, cfg: Config, fused: FusedStream, labels: str) -> Samples:
    """The labelled samples of the shared feature builder. ``labels`` "truth" (and a log with
    truth): labelled with the simulator's truth; else with the fused states through the one
    label operator of training (``train.labels``: smoothed by default)."""
    w = sl.wheels
    if labels == "truth" and sl.truth is not None:
        hf_ns, hf_x = sl.truth.stamp_ns, sl.truth.state
    else:
        hf_ns, hf_x = fused.stamp_ns, hf_label_states(cfg, fused.stamp_ns, fused.state)
    mc = cfg.model
    s = samples_from_hf(
        w.stamp_ns, w.omega, hf_ns, hf_x, cfg.robot, mc.context_len, mc.hf_max_age_s,
        mc.max_step_s, imu=log_imu_features(w.stamp_ns, sl.imu, mc.imu_age),
    )  # fmt: skip
    return s.select(s.has_label)


def prepare(sc: Scenario, labels: str, progress: bool) -> EvalData:
    """Fuse, identify, split and check scenario ``sc``'s log (see :class:`EvalData`).

    Raises:
        EvalInputError: the test part is shorter than one segment, or a part has too few
            samples.
    """
    from tqdm import tqdm

    sl, cfg, notes = sc.log, sc.cfg, list(sc.notes)
    w = sl.wheels
    with tqdm(total=3, desc=f"{sc.name}: fuse", disable=not progress, leave=False) as bar:
        fused = fuse_log(sl, cfg)
        # The split is cut by usable samples (a real robot stands still or loses its LiDAR
        # for stretches of a log), once, before identification uses the training part.
        cuts = split_times(usable_samples(sl, cfg, fused, labels), w.stamp_ns, sc)
        bar.update()
        identified = None
        if sc.identify:
            cfg, fused, identified = _identify(sl, cfg, fused, cuts[0], notes)
        bar.update()
        segs = segments(w.stamp_ns, sc, cuts[1])
        if not segs:
            raise EvalInputError(f"{sc.name}: the test part is shorter than one segment")
        lf_fused = _lf_only_runs(sc, cfg, segs)
        bar.update()

    sp = split_samples(usable_samples(sl, cfg, fused, labels), w.stamp_ns, cuts)
    for part in ("train", "calib", "test"):
        n_min = 2 if part != "calib" else ConformalCalibrator(cfg.calibrator.alpha).min_scores
        if len(getattr(sp, part)) < n_min:
            raise EvalInputError(
                f"{sc.name}: only {len(getattr(sp, part))} {part} samples; the log is too short"
            )
    # The calibration reference is what a robot has: the full-sensor fused states, read with
    # the training label operator (hf_label_states, align_states), never the simulator's truth.
    rec_labels = hf_label_states(cfg, fused.stamp_ns, fused.state)
    cref, cref_ok = align_states(w.stamp_ns, fused.stamp_ns, rec_labels, cfg.model.hf_max_age_s)
    # The HF odometry's drift, which no onboard reference can see, grows with the distance
    # travelled (published apart as drift_std, mfrpinp.core.hf_drift).
    dist = travelled_m(fused.stamp_ns, fused.state)
    streams = ReplayStreams(
        w.stamp_ns, w.omega, sl.imu, fused.stamp_ns, fused.state, fused.cov, dist
    )
    return EvalData(
        cfg=cfg,
        fused=fused,
        cuts=cuts,
        identified=identified,
        segs=segs,
        lf_fused=lf_fused,
        split=sp,
        rec_labels=rec_labels,
        cref=cref,
        cref_ok=cref_ok,
        streams=streams,
        notes=notes,
    )


def _identify(
    sl: SensorLog, cfg: Config, fused: FusedStream, cut: int, notes: list[str]
) -> tuple[Config, FusedStream, dict | None]:
    """Identify the robot on the training part (stamps before ``cut`` [ns]) and re-fuse with
    it; returns ``(cfg, fused, identified)``, unchanged (and a note) when identification fails."""
    from mfrpinp.core.identify import IdentifyError, identify

    w = sl.wheels
    m = fused.stamp_ns < cut
    try:
        res = identify(
            w.stamp_ns[w.stamp_ns < cut],
            w.omega[w.stamp_ns < cut],
            fused.stamp_ns[m],
            fused.state[m],
            cfg.robot,
            max_step_s=cfg.model.max_step_s,
        )
    except IdentifyError as exc:
        # A log whose training part cannot identify the robot still gets evaluated, with the
        # configuration's parameters, and says so.
        notes.append(f"identify failed on the training part ({exc}); config parameters")
        return cfg, fused, None
    cfg = cfg.model_copy(update={"robot": res.robot(cfg.robot)})
    notes.append(
        "robot parameters identified on the training part: "
        + ", ".join(f"{k} {v:.4g}" for k, v in res.params.items())
    )
    return cfg, fuse_log(sl, cfg), res.as_dict()  # re-fused with the identified r_w, L


def _lf_only_runs(sc: Scenario, cfg: Config, segs: list[tuple[int, int]]) -> list[FusedStream]:
    """The UKF's fused states with ``sc.withheld`` withheld on each test segment, one run per
    segment: what the LF-only UKF comparator sees in that denial. Each segment is a denial of
    its own, entered with the HF-fed state, as for the estimators (with all withheld in one
    run, a segment right after another would start the UKF from the previous denial's drift).
    """
    sl = sc.log
    w = sl.wheels
    out = []
    for i0, i1 in segs:
        denied = sl
        for stream in sc.withheld:
            denied = denied.withheld(stream, int(w.stamp_ns[i0]) + 1, int(w.stamp_ns[i1]) + 1)
        out.append(fuse_log(denied, cfg))
    return out
