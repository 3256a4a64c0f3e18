"""Log files: sim .npz round trip, Warthog CSV de-duplication, clear errors on bad files."""

import csv
import json

import numpy as np
import pytest

from conftest import WARTHOG_HEAD
from mfrpinp.config import Config
from mfrpinp.core.geometry import quaternion_to_yaw
from mfrpinp.core.sim import simulate
from mfrpinp.io.logs import open_log
from mfrpinp.io.simlog import load_log, save_log
from mfrpinp.io.warthog import LogFormatError, read_warthog_csv


def test_sim_log_round_trip(tmp_path):
    log = simulate(Config(), 10.0, seed=3)
    path = save_log(log, tmp_path / "run.npz")
    back = open_log(path)
    for name in ("wheels", "imu", "icp", "vo", "truth"):
        a, b = getattr(log, name), getattr(back, name)
        np.testing.assert_array_equal(a.stamp_ns, b.stamp_ns)
    np.testing.assert_array_equal(log.truth.state, back.truth.state)
    np.testing.assert_array_equal(log.vo.twist_cov, back.vo.twist_cov)
    assert back.icp.source == "icp" and back.vo.source == "vo"
    assert back.meta["seed"] == 3
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves nothing behind


def test_object_arrays_are_refused_not_unpickled(tmp_path):
    p = tmp_path / "evil.npz"
    np.savez(p, **{"format.version": np.array([1]), "wheels.stamp_ns": np.array([object()])})
    with pytest.raises(LogFormatError):
        load_log(p)


def test_non_finite_and_garbage_logs_are_refused(tmp_path):
    log = simulate(Config(), 5.0, seed=1)
    p = save_log(log, tmp_path / "a.npz")
    with np.load(p) as z:
        data = {k: z[k] for k in z.files}
    data["imu.gyro"] = data["imu.gyro"].copy()
    data["imu.gyro"][3, 2] = np.nan
    np.savez(tmp_path / "nan.npz", **data)
    with pytest.raises(LogFormatError, match="imu.gyro holds non-finite"):
        open_log(tmp_path / "nan.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(LogFormatError, match="not a readable"):
        open_log(tmp_path / "junk.npz")
    with pytest.raises(LogFormatError, match="no such file"):
        open_log(tmp_path / "missing.csv")


def test_warthog_dedup_matches_rows():
    log = read_warthog_csv(WARTHOG_HEAD)
    with open(WARTHOG_HEAD, newline="") as fh:
        rows = list(csv.DictReader(fh))
    # every wheel sample is a row where a value changed, stamped at that row
    stamps = {int(r["stamp_ns"]): r for r in rows}
    for t, (wl, wr) in zip(log.wheels.stamp_ns, log.wheels.omega, strict=True):
        r = stamps[int(t)]
        assert (float(r["wheel_left_rad_s"]), float(r["wheel_right_rad_s"])) == (wl, wr)
    assert np.all(np.any(np.diff(log.wheels.omega, axis=0) != 0, axis=1))
    # stamps are exact integers (float64 would round ROS ns stamps)
    assert int(log.imu.stamp_ns[0]) == int(rows[0]["stamp_ns"])
    # no ICP before the first real pose, then one per index change
    first_icp = next(r for r in rows if float(r["icp_index"]) != 0)
    assert int(log.icp.stamp_ns[0]) == int(first_icp["stamp_ns"])
    assert log.icp.pose[0, 2] == pytest.approx(
        quaternion_to_yaw(*(float(first_icp[f"icp_quat_{a}"]) for a in "xyzw"))
    )
    assert log.meta["format"] == "warthog-csv"


def _set_field(line: str, column: str, header: str, value: str) -> str:
    fields = line.split(",")
    fields[header.split(",").index(column)] = value
    return ",".join(fields)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda h, rows: [h.replace("gyro_z", "gyro_q"), *rows], "missing column"),
        (
            lambda h, rows: [h, _set_field(rows[0], "wheel_left_rad_s", h, "abc"), *rows[1:]],
            "column wheel_left_rad_s: 'abc' is not a number",
        ),
        (lambda h, rows: [h, _set_field(rows[0], "stamp_ns", h, "1.5e18"), *rows[1:]], "integer"),
        (lambda h, rows: [h, rows[1], rows[0], *rows[2:]], "strictly increasing"),
        (
            lambda h, rows: [h, *rows[:3], _set_field(rows[3], "gyro_z", h, "nan"), *rows[4:]],
            ":5: column gyro_z is not finite",
        ),
        (lambda h, rows: [h, rows[0] + ",1", *rows[1:]], "fields"),
    ],
)
def test_bad_warthog_csv_names_line_and_column(tmp_path, mutate, message):
    lines = WARTHOG_HEAD.read_text().splitlines()[:50]
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(mutate(lines[0], lines[1:])) + "\n")
    with pytest.raises(LogFormatError, match=message) as e:
        read_warthog_csv(p)
    assert str(p) in str(e.value)


def test_meta_is_json(tmp_path):
    log = simulate(Config(), 3.0, seed=2)
    p = save_log(log, tmp_path / "m.npz")
    with np.load(p) as z:
        meta = json.loads(bytes(z["meta.json"]).decode())
    assert meta["config_fingerprint"] == Config().fingerprint()


def test_npz_without_imu_and_with_yaw_and_wheel_twist(tmp_path):
    """The optional fields round-trip; a log with no IMU arrays loads as "no IMU"; a log with
    no wheels is refused."""
    from dataclasses import replace

    from mfrpinp.core.streams import ImuStream, WheelStream

    log = simulate(Config(), 5.0, seed=4)
    n, m = len(log.wheels.stamp_ns), len(log.imu.stamp_ns)
    w = WheelStream(log.wheels.stamp_ns, log.wheels.omega, np.ones((n, 3)),
                    np.broadcast_to(np.eye(3), (n, 3, 3)).copy())  # fmt: skip
    imu = replace(log.imu, yaw=np.linspace(-1, 1, m))
    back = open_log(save_log(replace(log, wheels=w, imu=imu), tmp_path / "full.npz"))
    np.testing.assert_array_equal(back.wheels.twist, w.twist)
    np.testing.assert_array_equal(back.imu.yaw, imu.yaw)
    no_imu = open_log(save_log(replace(log, imu=ImuStream.empty()), tmp_path / "noimu.npz"))
    assert not no_imu.has_imu and "imu" in no_imu.meta["absent"]
    assert no_imu.duration_s() == pytest.approx(log.duration_s(), abs=0.05)
    np.savez(tmp_path / "nowheels.npz", **{"format.version": np.array([1]),
             "imu.stamp_ns": log.imu.stamp_ns, "imu.gyro": log.imu.gyro,
             "imu.accel": log.imu.accel})  # fmt: skip
    with pytest.raises(LogFormatError, match="wheels"):
        open_log(tmp_path / "nowheels.npz")


def test_sensors_source_takes_a_ros1_bag(tmp_path):
    """`service sensors --source run.bag` loads through the same reader."""
    from rosbag_writer import T0_NS, BagData, write

    from mfrpinp.services.sensors.service import load_source

    log = simulate(Config(), 3.0, seed=2)
    n = len(log.wheels.stamp_ns)
    d = BagData(odom_ns=log.wheels.stamp_ns + T0_NS, odom_pose=np.zeros((n, 3)),
                odom_twist=np.zeros((n, 3)))  # fmt: skip
    got = load_source(Config(), str(write(tmp_path / "w", d, "ros1")), 0.0, None)
    assert got.meta["source"] == "rosbag1" and got.counts()["wheels"] == n
    assert not got.has_imu and got.wheels.twist is None  # zero covariance: no twist to fuse


def test_plot_draws_a_raw_log_stream_by_stream(tmp_path):
    """`mfrpinp plot LOG` on a sim .npz and on a rosbag2 bag written by rosbags: one line per
    stream (count, span, rate; absent ones named), PNGs next to the log; an unreadable file or
    a missing one exits 2 with one error line and writes nothing."""
    from rosbag_writer import T0_NS, BagData, write
    from typer.testing import CliRunner

    from mfrpinp.cli import app

    log = simulate(Config(), 20.0, seed=4)
    npz = save_log(log, tmp_path / "run.npz")
    r = CliRunner().invoke(app, ["plot", str(npz)])
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    assert lines[0] == "wheels: 1000 samples over 20.0 s at 50 Hz", lines
    assert "imu: 1000 samples" in lines[1] and lines[2].startswith("icp: 19")
    assert lines[3].startswith("vo: ") and "5 Hz" in lines[3] and lines[4].startswith("truth: ")
    out = tmp_path / "run-plots"
    for png in ("wheels", "imu", "path"):
        assert (out / f"{png}.png").stat().st_size > 5000
    assert str(out / "path.png") in lines[-1]

    # A bag with wheel odometry and ICP but no IMU: no imu.png, and the line says so.
    w = log.wheels
    n = len(w.stamp_ns)
    bag = write(tmp_path / "bag", BagData(
        odom_ns=w.stamp_ns + T0_NS, odom_pose=np.zeros((n, 3)), odom_twist=np.zeros((n, 3)),
        odom_twist_cov=np.broadcast_to(np.eye(3) * 0.01, (n, 3, 3)),
        icp_ns=log.icp.stamp_ns + T0_NS, icp_pose=log.icp.pose))  # fmt: skip
    out = tmp_path / "figs"
    r = CliRunner().invoke(app, ["plot", str(bag), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "wheels: 1000 samples over 20.0 s at 50 Hz (with odometry twist)" in r.stdout
    assert "imu: absent" in r.stdout and "vo: absent" in r.stdout
    assert f"icp: {len(log.icp.stamp_ns)} samples" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == ["path.png", "wheels.png"]

    bad = tmp_path / "bad.csv"
    bad.write_text("not,a,log\n1,2,3\n")
    for path, named in ((bad, "neither a sim .npz log"), (tmp_path / "gone.bag", "no such file")):
        r = CliRunner().invoke(app, ["plot", str(path)])
        assert r.exit_code == 2, r.output
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and named in err[0], err
        assert "Traceback" not in r.output
    assert not (tmp_path / "bad-plots").exists() and not (tmp_path / "gone-plots").exists()


def test_plot_tells_run_outputs_from_logs(tmp_path):
    """A run folder and our JSON MCAP recordings are runs; a rosbag2 folder and a ros2-profile
    MCAP (rosbag2's, or `record --ros2`'s) are logs."""
    from mcap.writer import Writer
    from rosbag_writer import T0_NS, BagData, write

    from mfrpinp.apps.plot import is_run

    run = tmp_path / "run"
    run.mkdir()
    (run / "estimates.csv").write_text("stamp_ns\n")
    rec = tmp_path / "rec.mcap"
    with rec.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="mfrpinp")
        w.finish()
    ns = np.arange(10, dtype=np.int64) * 20_000_000 + T0_NS
    bag = write(tmp_path / "bag", BagData(odom_ns=ns, odom_pose=np.zeros((10, 3)),
                                          odom_twist=np.zeros((10, 3))), "mcap")  # fmt: skip
    (inner,) = bag.glob("*.mcap")
    assert is_run(run) and is_run(rec)
    assert not is_run(bag) and not is_run(inner)
    assert open_log(inner).counts()["wheels"] == 10
