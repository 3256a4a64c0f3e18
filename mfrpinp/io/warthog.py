"""Reader for the Warthog CSV format (Norlab DRIVE dataset, see docs/log-formats.md).

One row per ~50 ms. Wheel speeds (~4 Hz) and ICP poses (~4–5 Hz) are *held* between updates;
we de-duplicate them so each stream carries only real measurements, at the time they first
appeared:

- wheels: a row is a new measurement when either wheel value differs from the previous row
  (the first row always counts). A held zero during standstill is therefore one message — the
  log cannot tell a repeated zero from a held one.
- ICP: a row is a new pose when ``icp_index`` changes; ``icp_index == 0`` means "no pose yet"
  (the recording's placeholder identity pose) and is skipped. Yaw comes from the quaternion.
  The log has no covariance; the one in ``ReplayConfig`` is reported.
- IMU: a row is a new sample when any gyro or accel value changes (in practice every row).

Stamps are parsed as integers (a float64 cannot hold ROS nanosecond stamps exactly).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from mfrpinp.config import ReplayConfig
from mfrpinp.core.geometry import quaternion_to_yaw
from mfrpinp.core.streams import ImuStream, OdomStream, SensorLog, WheelStream
from mfrpinp.errors import MfrpinpError

REQUIRED_COLUMNS = (
    "stamp_ns",
    "wheel_left_rad_s",
    "wheel_right_rad_s",
    "icp_index",
    "icp_pos_x",
    "icp_pos_y",
    "icp_quat_x",
    "icp_quat_y",
    "icp_quat_z",
    "icp_quat_w",
    "gyro_x",
    "gyro_y",
    "gyro_z",
    "accel_x",
    "accel_y",
    "accel_z",
)


class LogFormatError(MfrpinpError):
    """A log file that cannot be read; the message names the file, line and column."""


def is_warthog_csv(path: Path) -> bool:
    """True when the file's header has the Warthog columns."""
    try:
        with path.open(newline="") as fh:
            header = fh.readline().strip().split(",")
    except (OSError, UnicodeDecodeError):
        return False
    return all(c in header for c in REQUIRED_COLUMNS)


def _changed(a: np.ndarray) -> np.ndarray:
    """[N] bool: row differs from the previous row (first row True). ``a`` is [N, k]."""
    out = np.ones(a.shape[0], dtype=bool)
    out[1:] = np.any(a[1:] != a[:-1], axis=1)
    return out


def read_warthog_csv(path: str | Path, replay: ReplayConfig | None = None) -> SensorLog:
    """Parse a Warthog CSV into de-duplicated streams (no truth: ICP is the HF source).

    Raises:
        LogFormatError: missing columns, a non-numeric or non-finite value, bad stamps.
    """
    replay = replay or ReplayConfig()
    path = Path(path)
    if path.stat().st_size > replay.max_file_bytes:
        raise LogFormatError(f"{path}: larger than replay.max_file_bytes={replay.max_file_bytes}")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise LogFormatError(f"{path}: empty file") from None
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise LogFormatError(f"{path}: missing column(s) {', '.join(missing)}")
        col = {name: header.index(name) for name in REQUIRED_COLUMNS}
        stamps: list[int] = []
        values: list[list[float]] = []
        float_cols = [c for c in REQUIRED_COLUMNS if c != "stamp_ns"]
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise LogFormatError(
                    f"{path}:{lineno}: {len(row)} fields, header has {len(header)}"
                )
            try:
                stamps.append(int(row[col["stamp_ns"]]))
            except ValueError:
                raise LogFormatError(
                    f"{path}:{lineno}: stamp_ns {row[col['stamp_ns']]!r} is not an integer"
                ) from None
            vals = []
            for c in float_cols:
                try:
                    v = float(row[col[c]])
                except ValueError:
                    raise LogFormatError(
                        f"{path}:{lineno}: column {c}: {row[col[c]]!r} is not a number"
                    ) from None
                if not math.isfinite(v):
                    raise LogFormatError(f"{path}:{lineno}: column {c} is not finite ({v})")
                vals.append(v)
            values.append(vals)
    if len(stamps) < 2:
        raise LogFormatError(f"{path}: needs at least two data rows")
    t = np.asarray(stamps, dtype=np.int64)
    if np.any(np.diff(t) <= 0):
        bad = int(np.argmax(np.diff(t) <= 0)) + 3
        raise LogFormatError(f"{path}:{bad}: stamp_ns is not strictly increasing")
    v = np.asarray(values, dtype=np.float64)
    f = {c: v[:, i] for i, c in enumerate(float_cols)}

    omega = np.stack([f["wheel_left_rad_s"], f["wheel_right_rad_s"]], axis=1)
    w_new = _changed(omega)
    imu_raw = np.stack(
        [f[k] for k in ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")], 1
    )
    i_new = _changed(imu_raw)
    idx = f["icp_index"]
    c_new = _changed(idx[:, None]) & (idx != 0)

    yaw = quaternion_to_yaw(f["icp_quat_x"], f["icp_quat_y"], f["icp_quat_z"], f["icp_quat_w"])
    pose = np.stack([f["icp_pos_x"], f["icp_pos_y"], yaw], axis=1)[c_new]
    cov = np.diag([replay.icp_pos_std_m**2, replay.icp_pos_std_m**2, replay.icp_yaw_std_rad**2])
    icp = OdomStream(
        source="icp",
        stamp_ns=t[c_new],
        pose=pose,
        pose_cov=np.broadcast_to(cov, (pose.shape[0], 3, 3)).copy(),
    )
    return SensorLog(
        wheels=WheelStream(stamp_ns=t[w_new], omega=omega[w_new]),
        imu=ImuStream(stamp_ns=t[i_new], gyro=imu_raw[i_new, :3], accel=imu_raw[i_new, 3:]),
        icp=icp if len(icp.stamp_ns) else None,
        meta={"format": "warthog-csv", "source": str(path), "rows": len(t)},
    )
