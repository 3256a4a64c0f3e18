"""Evaluation scenarios: a log, its configuration, a time split and HF-withheld test segments.

Every scenario splits its log in time: ``[0, train_end)`` trains the learned models,
``[train_end, calib_end)`` calibrates the conformal quantile (never trained on), and
``[calib_end, 1)`` is the held-out test part. Trajectory comparisons run on consecutive test
*segments* of ``segment_s`` inside the test part, during which the high-fidelity streams
(``withheld``) are removed from what the estimators and the LF-only UKF see: they start from the
last fused state before the segment (data from the past) and run recursively.

* ``sim-stationary`` — one terrain (friction 1.0) throughout.
* ``sim-terrain-change`` — friction drops from 1.0 to 0.5 in the middle of the test part (the
  training and calibration parts are all on the first terrain).
* ``sim-hf-denied`` — LiDAR ICP and VO withheld for ``segment_s ≥ 60 s`` test segments.
* ``warthog`` — the real Warthog log (``../shared/datasets`` or ``--log``), ICP withheld on the
  test segments; robot parameters from :func:`mfrpinp.core.identify.identify` on the
  training part's fused states; the trajectory reference is the log's raw ICP poses (the UKF
  fuses the same wheels and gyro as the estimators it would judge).
* ``bag`` — any real log :func:`mfrpinp.io.logs.open_log` reads (``--log``: a rosbag2 or ROS 1
  bag, a Warthog CSV, a sim ``.npz``), treated as ``warthog`` is (robot parameters identified
  on the training part, ICP/VO withheld on the test segments); the reference is the log's raw
  ICP poses, else its VO poses; the configuration is ``--config`` (default
  ``config/default.yaml``) with ``--set``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mfrpinp.config import Config, load_config
from mfrpinp.core.streams import SensorLog
from mfrpinp.errors import MfrpinpError

SCENARIOS = ("sim-stationary", "sim-terrain-change", "sim-hf-denied", "warthog", "bag")
# Scenarios that read a real log (``--log``); the others simulate theirs.
LOG_SCENARIOS = ("warthog", "bag")
REPO = Path(__file__).resolve().parents[3]


class ScenarioError(MfrpinpError):
    """Unknown scenario, missing log, or a log too short for the scenario."""


@dataclass
class Scenario:
    name: str
    description: str
    cfg: Config
    log: SensorLog
    train_end: float  # fractions of the log's wheel-time span
    calib_end: float
    segment_s: float
    withheld: tuple[str, ...]
    # "truth" (simulator), "icp"/"vo" (the log's raw ICP/VO poses) or "ukf" (the full-sensor
    # fused states)
    reference: str
    notes: list[str] = field(default_factory=list)
    terrain_change_s: float | None = None  # log time of a friction change, if any
    # Each denial starts this long before its window: the estimator runs with HF states over
    # it (past data), as a robot's estimator has been running when its LiDAR is lost.
    warmup_s: float = 20.0
    # Identify the robot's parameters (r_w, L, ...) on the training part's fused states and
    # evaluate with them (a real robot's config holds nominal values).
    identify: bool = False
    # Staggered calibration denials for the trajectory band (why 16: splits.CALIB_STARTS); a quick
    # scenario (tests) uses fewer: its figures are not results, and each start is a replay.
    band_starts: int = 16


def _sim(cfg: Config, duration: float, seed: int) -> SensorLog:
    from mfrpinp.core.sim import simulate

    return simulate(cfg, duration, seed)


def warthog_path(log: str | Path | None) -> Path:
    """The Warthog CSV: ``log``, else ``$MFRPINP_WARTHOG``, else ``../shared/datasets``."""
    if log is not None:
        return Path(log)
    env = os.environ.get("MFRPINP_WARTHOG")
    if env:
        return Path(env)
    return REPO.parent / "shared" / "datasets" / "warthog-grass-a.csv"


def build_scenario(
    name: str,
    seed: int = 0,
    quick: bool = False,
    log: str | Path | None = None,
    overrides: tuple[str, ...] = (),
    config: str | Path | None = None,
    duration: float | None = None,
) -> Scenario:
    """The named scenario. ``quick``: a short log and short segments (for tests).

    Raises:
        ScenarioError: unknown name, missing/unreadable log, or too short a log.
    """
    builders: dict[str, Callable[..., Scenario]] = {
        "sim-stationary": _stationary,
        "sim-terrain-change": _terrain_change,
        "sim-hf-denied": _hf_denied,
        "warthog": _warthog,
        "bag": _bag,
    }
    if name not in builders:
        raise ScenarioError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    if name not in LOG_SCENARIOS and log is not None:
        raise ScenarioError(
            f"--log is only used by the {' and '.join(LOG_SCENARIOS)} scenarios, not {name!r}"
        )
    if name == "bag" and log is None:
        raise ScenarioError("the bag scenario needs --log FILE (a ROS bag, Warthog CSV or .npz)")
    sc = builders[name](seed, quick, log, overrides, config, duration)
    if quick:
        sc.warmup_s = 5.0  # short logs: a short HF-fed run-in before each denial
        sc.band_starts = 4
    return sc


# The simulated scenarios calibrate on a fifth of the log: the band's calibration needs
# denials over varied driving (measured, sim-hf-denied at 0.6/0.7: the test denial's velocity
# errors were twice the 40 s calibration part's, relative to σ, and the band under-covered).
SIM_TRAIN_END, SIM_CALIB_END = 0.6, 0.8


def _cfg(config: str | Path | None, sets: list[str]) -> Config:
    return load_config(config, sets)


def _check_duration(d: float, minimum: float, name: str) -> None:
    if d < minimum:
        raise ScenarioError(f"{name}: a {d:g} s log is too short (need >= {minimum:g} s)")


def _sim_scenario(
    name: str,
    description: str,
    cfg: Config,
    duration: float,
    seed: int,
    segment_s: float,
    terrain_change_s: float | None = None,
) -> Scenario:
    """A simulated scenario: ``duration`` s simulated from ``cfg``, split at
    ``SIM_TRAIN_END``/``SIM_CALIB_END``, ICP and VO withheld on the ``segment_s`` test segments,
    judged against the simulator's truth (what every ``sim-*`` scenario shares; each builder
    only chooses its terrain, duration and segment length)."""
    return Scenario(
        name,
        description,
        cfg,
        _sim(cfg, duration, seed),
        SIM_TRAIN_END,
        SIM_CALIB_END,
        segment_s,
        ("icp", "vo"),
        "truth",
        terrain_change_s=terrain_change_s,
    )


def _stationary(seed, quick, log, overrides, config, duration) -> Scenario:
    d = duration or (60.0 if quick else 400.0)
    _check_duration(d, 30.0, "sim-stationary")
    cfg = _cfg(config, ["sim.plant.terrain=[{duration_s: 100000, friction: 1.0}]", *overrides])
    seg = 10.0 if quick else 30.0
    return _sim_scenario(
        "sim-stationary",
        "simulated robot, one terrain (friction 1.0); ICP/VO withheld on the trajectory segments",
        cfg,
        d,
        seed,
        seg,
    )


def _terrain_change(seed, quick, log, overrides, config, duration) -> Scenario:
    d = duration or (60.0 if quick else 400.0)
    _check_duration(d, 30.0, "sim-terrain-change")
    change = 0.9 * d  # the middle of the test part [SIM_CALIB_END, 1.0)
    terrain = f"[{{duration_s: {change}, friction: 1.0}}, {{duration_s: 100000, friction: 0.5}}]"
    cfg = _cfg(config, [f"sim.plant.terrain={terrain}", *overrides])
    seg = 10.0 if quick else 30.0
    return _sim_scenario(
        "sim-terrain-change",
        f"simulated robot; friction 1.0 -> 0.5 at t = {change:g} s, mid test part",
        cfg,
        d,
        seed,
        seg,
        terrain_change_s=change,
    )


def _hf_denied(seed, quick, log, overrides, config, duration) -> Scenario:
    seg = 10.0 if quick else 60.0
    # 800 s: the test part (its last fifth) holds two 60 s denials, not one draw.
    d = duration or (60.0 if quick else 800.0)
    _check_duration(d, 30.0, "sim-hf-denied")
    cfg = _cfg(config, ["sim.plant.terrain=[{duration_s: 100000, friction: 1.0}]", *overrides])
    return _sim_scenario(
        "sim-hf-denied",
        f"simulated robot; LiDAR ICP and VO withheld for {seg:g} s test segments",
        cfg,
        d,
        seed,
        seg,
    )


def _real_log(
    name: str, path: Path, cfg: Config, quick: bool, description: str, need_icp: bool
) -> Scenario:
    """A scenario on a real log (``warthog``, ``bag``): split 0.6/0.7, HF withheld on the test
    segments, robot parameters identified on the training part; the reference is the log's raw
    ICP poses, else (``need_icp`` False) its VO poses.

    Raises:
        ScenarioError: unreadable log, no ICP (nor VO) poses, or shorter than 30 s.
    """
    from mfrpinp.io.logs import open_log
    from mfrpinp.io.warthog import LogFormatError

    try:
        sl = open_log(path, cfg)
    except LogFormatError as exc:
        raise ScenarioError(str(exc)) from None
    # Fewer than this many poses cannot anchor a trajectory reference.
    min_poses = 20

    def enough(s) -> bool:
        return s is not None and len(s.stamp_ns) >= min_poses

    if enough(sl.icp):
        reference = "icp"
    elif enough(sl.vo) and not need_icp:
        reference = "vo"
    else:
        have = ", ".join(
            f"{k} {len(getattr(sl, k).stamp_ns)} poses" for k in ("icp", "vo") if getattr(sl, k)
        )
        what = "ICP" if need_icp else "ICP or VO"
        hint = ""
        if str(sl.meta.get("source", "")).startswith("rosbag"):
            t = cfg.ros.topics_for_bags()
            hint = (
                f" (read ICP from {t.icp!r}, VO from {t.vo!r}: set ros.bag_topics.icp / .vo to "
                "the bag's odometry topics)"
            )
        raise ScenarioError(
            f"{path}: the {name} scenario needs a log with {what} poses (at least {min_poses}) as "
            f"the trajectory reference; it has {have or 'neither ICP nor VO'}{hint}"
        )
    _check_duration(sl.duration_s(), 30.0, name)
    notes = []
    if reference == "vo":
        notes.append(
            "reference: the log's raw VO poses, in VO's own (drifting) frame; the full-sensor UKF "
            "fuses VO differentially, so the position figures include the offset between the "
            "two frames at each segment's start (ICP poses, when a log has them, are the better "
            "reference)"
        )
    return Scenario(
        name,
        f"{description}; ICP/VO withheld on the test segments; robot parameters identified on "
        f"the training part; reference: the log's raw {reference.upper()} poses",
        cfg,
        sl,
        0.6,
        0.7,
        10.0 if quick else 30.0,
        ("icp", "vo"),
        reference,
        notes=notes,
        identify=True,
    )


def _warthog(seed, quick, log, overrides, config, duration) -> Scenario:
    path = warthog_path(log)
    base = config if config is not None else REPO / "config" / "warthog.yaml"
    cfg = _cfg(base, list(overrides))
    return _real_log(
        "warthog", path, cfg, quick, f"real Clearpath Warthog log ({path.name})", need_icp=True
    )


def _bag(seed, quick, log, overrides, config, duration) -> Scenario:
    path = Path(log)
    cfg = _cfg(config if config is not None else REPO / "config" / "default.yaml", list(overrides))
    return _real_log("bag", path, cfg, quick, f"real robot log ({path.name})", need_icp=False)
