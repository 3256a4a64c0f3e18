"""Open any supported log, the one reader every command uses (``sensors --source``,
``groundtruth``, ``train``, ``eval``, ``identify``, the trainer's ``--seed-log``, ``bench``).

Formats (docs/log-formats.md), told apart by the file itself: a sim ``.npz`` (zip magic), a
Warthog CSV (its header), a rosbag2 bag (``.db3``, ``.mcap``, a bag folder) or a ROS 1 ``.bag``
(:mod:`mfrpinp.io.bag`). Wheels are required; the IMU, ICP and VO may be absent, and the log
says once what each absence turns off (:func:`absent_streams`, also in ``meta["absent"]``).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

from mfrpinp.config import Config
from mfrpinp.core.streams import SensorLog
from mfrpinp.io.simlog import load_log
from mfrpinp.io.warthog import LogFormatError, is_warthog_csv, read_warthog_csv

log = logging.getLogger(__name__)

ABSENT = {
    "imu": "no IMU: the ground-truth filter fuses no gyro or accelerometer (wheels and any "
    "ICP/VO only) and the model's IMU features are masked (imu_valid = 0, as IMU dropout in "
    "training)",
    "hf": "no ICP or VO: no high-fidelity reference; fused states are encoders+IMU only "
    "('ukf-lf'), so train/identify/eval fit to those (or to the simulator's truth with --hf "
    "truth), and the trainer's HF buffer stays empty online",
}


def absent_streams(data: SensorLog) -> dict[str, str]:
    """What the log lacks, each with what that disables (keys ``imu``, ``hf``)."""
    out: dict[str, str] = {}
    if not data.has_imu:
        out["imu"] = ABSENT["imu"]
    if data.icp is None and data.vo is None:
        out["hf"] = ABSENT["hf"]
    return out


def open_log(path: str | Path, cfg: Config | None = None) -> SensorLog:
    """Load a sim ``.npz`` log, a Warthog CSV, a rosbag2 bag or a ROS 1 bag.

    ``cfg`` supplies ``replay`` (size limit, default covariances) and, for bags, ``ros``
    (topics, IMU mounting) and ``robot`` (wheel odometry -> wheel speeds).

    Raises:
        LogFormatError: the file is missing, of an unknown kind, or malformed.
    """
    from mfrpinp.io.bag import is_bag, read_bag

    cfg = cfg or Config()
    p = Path(path)
    if is_bag(p):
        data = read_bag(p, cfg)
    elif not p.is_file():
        raise LogFormatError(f"{p}: no such file")
    else:
        with p.open("rb") as fh:
            magic = fh.read(4)
        if magic.startswith(b"PK"):
            data = load_log(p, cfg.replay.max_file_bytes)
        elif is_warthog_csv(p):
            data = read_warthog_csv(p, cfg.replay)
        else:
            raise LogFormatError(
                f"{p}: neither a sim .npz log, a Warthog CSV nor a ROS bag (.db3, .mcap, .bag or "
                "a rosbag2 folder; see docs/log-formats.md)"
            )
    absent = absent_streams(data)
    for what in absent.values():
        log.warning("%s: %s", p, what)
    return replace(data, meta={**data.meta, "absent": absent}) if absent else data
