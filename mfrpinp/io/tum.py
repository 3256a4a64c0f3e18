"""TUM trajectory files (``timestamp x y z qx qy qz qw``, one pose per line) and position APE.

The format is the one evo (``evo_ape tum REF EST``) and the TUM RGB-D tools read: timestamps in
seconds, position in metres, orientation as a unit quaternion, space separated. Our states are
planar: ``z = 0`` and the quaternion is the rotation by θ about +z,
``(0, 0, sin θ/2, cos θ/2)``.

:func:`position_ape` is our absolute pose error on positions (evo's ``APE`` with
``PoseRelation.translation_part`` and no alignment): the two trajectories are associated by
nearest timestamp within ``max_diff`` seconds (each reference pose takes the closest estimate),
then statistics of the Euclidean position error are taken. A test checks it against evo.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mfrpinp.core.geometry import yaw_to_quaternion
from mfrpinp.core.units import NS


def write_tum(path: str | Path, stamp_ns: np.ndarray, state: np.ndarray) -> Path:
    """Write planar states ``[N, ≥3]`` (``x, y, θ`` first) at ``stamp_ns [N]`` as a TUM file.

    Timestamps are written as exact decimal seconds of the integer nanosecond stamps (9
    decimals); non-finite rows are skipped (a TUM file has no way to say "missing").
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    state = np.asarray(state, dtype=np.float64)
    if state.ndim != 2 or state.shape[1] < 3 or state.shape[0] != stamp_ns.shape[0]:
        raise ValueError("stamp_ns [N] and state [N, >=3] expected")
    q = yaw_to_quaternion(state[:, 2])
    lines = ["# timestamp x y z qx qy qz qw"]
    for t, s, qq in zip(stamp_ns.tolist(), state, q, strict=True):
        if not np.all(np.isfinite(s[:3])):
            continue
        sec, frac = divmod(int(t), NS)
        lines.append(
            f"{sec}.{frac:09d} {s[0]:.9f} {s[1]:.9f} 0.0 "
            f"{qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}"
        )
    p.write_text("\n".join(lines) + "\n")
    return p


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t [N] s float64, xyz [N, 3], quat [N, 4] (qx, qy, qz, qw))`` from a TUM file."""
    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{n}: expected 8 numbers, got {len(parts)}")
        rows.append([float(v) for v in parts])
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    return a[:, 0], a[:, 1:4], a[:, 4:8]


def associate(
    t_ref: np.ndarray, t_est: np.ndarray, max_diff: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i_ref, i_est)``: for each reference stamp the nearest estimate stamp, kept
    when they differ by at most ``max_diff`` seconds (both arrays sorted, in seconds)."""
    t_ref, t_est = np.asarray(t_ref, float), np.asarray(t_est, float)
    if t_ref.size == 0 or t_est.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    j = np.searchsorted(t_est, t_ref).clip(1, t_est.size - 1) if t_est.size > 1 else None
    if j is None:
        near = np.zeros(t_ref.size, dtype=np.int64)
    else:
        left, right = j - 1, j
        near = np.where(np.abs(t_est[left] - t_ref) <= np.abs(t_est[right] - t_ref), left, right)
    keep = np.abs(t_est[near] - t_ref) <= max_diff
    return np.nonzero(keep)[0].astype(np.int64), near[keep].astype(np.int64)


def position_ape(
    t_ref: np.ndarray,
    xyz_ref: np.ndarray,
    t_est: np.ndarray,
    xyz_est: np.ndarray,
    max_diff: float = 0.01,
) -> dict[str, float]:
    """Absolute position error (no alignment): ``rmse, mean, median, max, n`` [m]."""
    i, j = associate(t_ref, t_est, max_diff)
    if i.size == 0:
        raise ValueError("no poses could be associated by timestamp")
    e = np.linalg.norm(np.asarray(xyz_est)[j] - np.asarray(xyz_ref)[i], axis=1)
    return {
        "rmse": float(math.sqrt(np.mean(e**2))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "max": float(np.max(e)),
        "n": int(e.size),
    }


def tum_position_ape(ref: str | Path, est: str | Path, max_diff: float = 0.01) -> dict[str, float]:
    """:func:`position_ape` of two TUM files."""
    tr, pr, _ = read_tum(ref)
    te, pe, _ = read_tum(est)
    return position_ape(tr, pr, te, pe, max_diff)
