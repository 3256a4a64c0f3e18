"""MCAP recording and replay of a short run, and `mfrpinp plot`, over real processes.

A recorder, groundtruth and inference listen while the simulated robot runs; the MCAP then
holds every topic with exactly the messages the bus carried (checked against an independent
subscriber and the simulator's own counts). Replayed into fresh groundtruth and inference
services, it gives the same estimates. Inference runs without re-anchoring here so that an
estimate is a function of the wheel stream alone (re-anchoring depends on when the UKF's states
arrive, i.e. on scheduling).
"""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest

from conftest import WARTHOG_HEAD, wait_for
from mfrpinp.apps.plot import coverage, load_run, plot_run
from mfrpinp.config import load_config
from mfrpinp.core.sim import simulate
from mfrpinp.io.logs import open_log
from mfrpinp.io.mcap_record import Recorder, RecordingError, to_json
from mfrpinp.io.mcap_replay import from_json, read_recording, recording_counts
from mfrpinp.schemas import Estimate, FusedState, Keys, Weights

KEYS = Keys("mfrpinp", "sim0")
WARTHOG_CFG = Path(__file__).resolve().parents[1] / "config" / "warthog.yaml"
DURATION_S, SPEED = 8.0, 4.0


def _health(got, service: str):
    msgs = got.msgs.get(KEYS.health(service))
    return msgs[-1] if msgs else None


def test_json_round_trip_of_every_kind_including_weights():
    w = Weights.from_arrays(3, "fp", {"a": np.arange(6.0).reshape(2, 3), "i": np.arange(3)})
    back = from_json("Weights", to_json(w))
    assert back == w and back.verify_hash()
    e = Estimate(
        stamp_ns=1, seq=2, target_stamp_ns=3, mean=(1, 2, 3, 4, 5, 6), std_raw=(1,) * 6,
        std=(2,) * 6, q_hat=2.0, mode="physics", prior_mean=(0,) * 6,
    )  # fmt: skip
    assert from_json("Estimate", to_json(e)) == e
    with pytest.raises(RecordingError, match="unknown message type"):
        from_json("Pickle", b"{}")
    with pytest.raises(RecordingError, match="invalid Estimate"):
        from_json("Estimate", b'{"stamp_ns": -1}')


def test_bad_recordings_are_refused(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\nnot really")
    with pytest.raises(RecordingError, match="not a readable MCAP"):
        list(read_recording(junk))
    with pytest.raises(RecordingError):
        list(read_recording(tmp_path / "missing.mcap"))


@pytest.mark.slow
def test_recorded_run_has_every_topic_and_replays_to_the_same_estimates(
    router, spawn, collector, tmp_path
):
    cfg = load_config(env={})
    sim = simulate(cfg, DURATION_S, None)  # what `sensors --source sim` will publish
    out = tmp_path / "run.mcap"
    ov = [*router.overrides(), "--set", "inference.reanchor=false"]
    got = collector([KEYS.all()])
    rec = spawn("record", str(out), *router.overrides())
    gt = spawn("service", "groundtruth", *ov)
    inf = spawn("service", "inference", *ov)
    wait_for(
        lambda: all(_health(got, s) for s in ("recorder", "groundtruth", "inference")),
        60,
        "recorder, groundtruth and inference up",
    )
    # Lossless: the simulator's samples must all reach the recorder (DROP is for live robots).
    sensors = spawn("service", "sensors", "--duration", f"{DURATION_S:g}", "--speed", f"{SPEED:g}",
                    "--lossless", *router.overrides())  # fmt: skip
    assert sensors.wait(60) == 0, sensors.stderr.read().decode()
    n_wheels = len(sim.wheels.stamp_ns)

    def tx(service: str, key: str, back: int = 1) -> int | None:
        msgs = got.msgs.get(KEYS.health(service), [])
        return msgs[-back].counters.get(f"tx:{key}", 0) if len(msgs) >= back else None

    # The oracle for "every message": what each publisher says it sent (its health counters).
    wait_for(lambda: tx("inference", KEYS.estimate) == n_wheels - 1, 30, "every estimate sent")
    wait_for(
        lambda: tx("groundtruth", KEYS.groundtruth, 2) == tx("groundtruth", KEYS.groundtruth) > 0,
        60,
        "the UKF's output to settle",
    )
    gt_tx = tx("groundtruth", KEYS.groundtruth)
    expected = {
        KEYS.wheels: n_wheels,
        KEYS.imu: len(sim.imu.stamp_ns),
        KEYS.odom("icp"): len(sim.icp.stamp_ns),
        KEYS.odom("vo"): len(sim.vo.stamp_ns),
        KEYS.sim_truth: len(sim.truth.stamp_ns),
        KEYS.estimate: n_wheels - 1,
        KEYS.groundtruth: gt_tx,
    }
    lossy = (KEYS.estimate, KEYS.groundtruth)  # DROP congestion control: see below
    least = sum(n if k not in lossy else 0.8 * n for k, n in expected.items())
    wait_for(
        lambda: _health(got, "recorder").counters.get(f"rx:{KEYS.all()}", 0) >= least,
        60,
        "the recorder to have the run",
    )
    for p in (gt, inf, rec):
        p.send_signal(signal.SIGTERM)
    for p in (gt, inf, rec):
        assert p.wait(30) == 0, p.stderr.read().decode()

    counts = recording_counts(out)
    for key, n in expected.items():
        if key in lossy:
            # Published with DROP congestion control (a late estimate is worthless), so on a
            # loaded machine samples are dropped on their way to a subscriber that falls behind
            # (seen: 16 % at load 12 on 2 cores). The lossless streams are exact, which is what
            # catches a recorder that loses or does not flush data.
            assert 0.8 * n <= counts.get(key, 0) <= n, (
                key, counts.get(key), n, got.count(key), _health(got, "recorder").counters
            )  # fmt: skip
        else:
            assert counts.get(key) == n, (key, counts.get(key), n)
    assert gt_tx > 0.8 * DURATION_S * 50
    for s in ("sensors", "groundtruth", "inference", "recorder"):
        assert counts.get(KEYS.health(s), 0) >= 1, s
    # The derived ROS channel: one nav_msgs/Odometry per estimate, for Foxglove's 3D panel.
    assert counts[cfg.ros.topics.estimate] == counts[KEYS.estimate]
    # Recorded messages are the ones on the bus (same stamps, values, order); an independent
    # subscriber in this (busy) test process may have missed some of the DROP streams.
    recorded = [(k, m) for _t, k, m in read_recording(out)]
    rec_est = {m.target_stamp_ns: m for k, m in recorded if k == KEYS.estimate}
    bus_est = got.msgs[KEYS.estimate]
    assert len(bus_est) > 0.5 * len(rec_est)
    assert all(rec_est[m.target_stamp_ns] == m for m in bus_est if m.target_stamp_ns in rec_est)
    assert len({m.target_stamp_ns for m in bus_est} & rec_est.keys()) > 0.5 * len(rec_est)
    assert [m for k, m in recorded if k == KEYS.imu] == got.msgs[KEYS.imu]  # lossless stream

    # Replay the robot's data into fresh services: the same estimates come out.
    again = collector([KEYS.estimate, KEYS.groundtruth, KEYS.health("groundtruth"),
                       KEYS.health("inference")])  # fmt: skip
    spawn("service", "groundtruth", *ov)
    spawn("service", "inference", *ov)
    wait_for(lambda: _health(again, "groundtruth") and _health(again, "inference"), 60, "up again")
    player = spawn("replay", str(out), "--speed", f"{SPEED:g}", *router.overrides())
    assert player.wait(60) == 0, player.stderr.read().decode()

    def tx2(service: str, key: str) -> int:
        msgs = again.msgs.get(KEYS.health(service), [])
        return msgs[-1].counters.get(f"tx:{key}", 0) if msgs else 0

    wait_for(lambda: tx2("inference", KEYS.estimate) == n_wheels - 1, 60, "replayed estimates")
    new_est = {m.target_stamp_ns: m for m in again.msgs[KEYS.estimate]}
    common_est = new_est.keys() & rec_est.keys()
    assert len(common_est) > 0.5 * len(rec_est)
    # The estimator is a filter that fuses every UKF state, and the UKF's output is not
    # bit-identical under replay (below): the estimates agree closely, not bit for bit.
    d_est = []
    for t in common_est:
        n, m = new_est[t], rec_est[t]
        assert (n.mode, n.stamp_ns) == (m.mode, m.stamp_ns), t
        d_est.append(np.hypot(n.mean[0] - m.mean[0], n.mean[1] - m.mean[1]))
    assert np.median(d_est) < 0.01 and np.percentile(d_est, 95) < 0.05, np.percentile(d_est, 95)
    # The UKF saw the same stream too: it tracks the same path (not bit-identical: its output
    # grid and late-sample handling follow arrival, i.e. scheduling).
    wait_for(lambda: tx2("groundtruth", KEYS.groundtruth) >= 0.9 * gt_tx, 60, "the UKF's output")
    old_gt = {m.stamp_ns: np.asarray(m.mean) for k, m in recorded if k == KEYS.groundtruth}
    new_gt = {m.stamp_ns: np.asarray(m.mean) for m in again.msgs[KEYS.groundtruth]}
    common = sorted(old_gt.keys() & new_gt.keys())
    assert len(common) > 0.3 * len(old_gt)
    d_pos = [np.hypot(*(new_gt[t][:2] - old_gt[t][:2])) for t in common]
    assert float(np.median(d_pos)) < 0.05, np.percentile(d_pos, [50, 90, 100])

    # `mfrpinp plot` on the recording: trajectory, per-state error and coverage figures.
    plot = spawn("plot", str(out), "--out", str(tmp_path / "plots"))
    assert plot.wait(60) == 0, plot.stderr.read().decode()
    for name in ("trajectory.png", "errors.png", "coverage.png"):
        f = tmp_path / "plots" / name
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 10_000, name
    d = load_run(out)
    assert d.ref_name == "simulator truth" and len(d.t_s) == counts[KEYS.estimate]
    assert 0.0 <= coverage(d) <= 1.0


def test_plot_of_a_run_folder_and_a_recording_without_truth(tmp_path, router):
    """`up`'s estimates.csv, and an MCAP holding only estimates + ground-truth UKF states."""
    names = ("x", "y", "theta", "xdot", "ydot", "thetadot")
    run = tmp_path / "run"
    run.mkdir()
    t = np.arange(300) * 0.02
    mean = np.stack(
        [np.cos(t), np.sin(t), t + np.pi / 2, -np.sin(t), np.cos(t), np.ones_like(t)], 1
    )
    rng = np.random.default_rng(0)
    truth = mean + rng.normal(0, 0.05, mean.shape)
    std = np.full_like(mean, 0.1)
    with (run / "estimates.csv").open("w") as fh:
        fh.write(",".join(["stamp_ns", "mode", "model_version", *names,
                           *(f"std_{n}" for n in names), *(f"g2_{n}" for n in names),
                           *(f"truth_{n}" for n in names)]) + "\n")  # fmt: skip
        for i in range(len(t)):
            vals = [*mean[i], *std[i], *mean[i], *truth[i]]
            fh.write(f"{int(t[i] * 1e9)},physics,0," + ",".join(f"{v:.9g}" for v in vals) + "\n")
    files = plot_run(run, run)
    assert [f.name for f in files] == ["trajectory.png", "errors.png", "coverage.png"]
    d = load_run(run)
    # 0.05 noise inside a ±0.1 box: ~95 % per state, ~0.95^6 ≈ 0.74 jointly.
    assert 0.6 < coverage(d) < 0.9

    # An MCAP recorded here (in-process Recorder), with the UKF as the only reference.
    cfg = load_config(env={}, overrides=[f'zenoh.connect=["{router.endpoint}"]'])
    from mfrpinp.bus.bus import Bus

    path = tmp_path / "gt.mcap"
    with Bus(cfg.zenoh, name="test-pub") as bus, Recorder(cfg, path) as rec:
        from mfrpinp.bus.qos import SENSOR_LOSSLESS

        pe = bus.publisher(KEYS.estimate, SENSOR_LOSSLESS)
        pg = bus.publisher(KEYS.groundtruth, SENSOR_LOSSLESS)

        def publish_all() -> None:
            for i in range(len(t)):
                s = int(1e9 + t[i] * 1e9)
                pe.put(
                    Estimate(
                        stamp_ns=s,
                        seq=i,
                        target_stamp_ns=s,
                        mean=mean[i],
                        std_raw=std[i],
                        std=std[i],
                        q_hat=1.0,
                        mode="physics",
                    )
                )
                pg.put(FusedState(stamp_ns=s + 5_000_000, seq=i, mean=truth[i],
                                  cov=np.eye(6) * 1e-4))  # fmt: skip

        # The recorder's subscription must be known to the router before we publish for real.
        wait_for(lambda: (pe.put(Estimate(stamp_ns=0, seq=0, target_stamp_ns=0, mean=(0,) * 6,
                                          std_raw=(0,) * 6, std=(0,) * 6, q_hat=1.0,
                                          mode="physics")) or rec.snapshot()),
                 10, "the recorder to receive")  # fmt: skip
        publish_all()
        wait_for(lambda: rec.snapshot().get(KEYS.groundtruth, 0) == len(t), 10, "recorded")
    d2 = load_run(path)
    assert d2.ref_name == "ground-truth UKF"
    files = plot_run(path, tmp_path / "p2")
    assert len(files) == 3
    assert coverage(d2) > 0.5  # the UKF reference is matched by nearest stamp (5 ms off)


@pytest.mark.slow
def test_record_option_on_a_service_captures_its_whole_output(router, spawn, tmp_path):
    """`service sensors --record`: the recorder is ready before the first sample goes out, so
    the MCAP holds exactly the replayed log (lossless replay of a recorded CSV); it logs its
    summary once and declares no estimate channel that nothing fills."""
    cfg = load_config(WARTHOG_CFG, env={})
    want = open_log(WARTHOG_HEAD, cfg).counts()
    out = tmp_path / "sensors.mcap"
    p = spawn("service", "sensors", "--source", str(WARTHOG_HEAD), "--config", str(WARTHOG_CFG),
              "--speed", "20", "--record", str(out), *router.overrides())  # fmt: skip
    assert p.wait(60) == 0, p.stderr.read().decode()
    err = p.stderr.read().decode()
    assert err.count("recorded ") == 1, err  # the summary line once, not twice
    keys = Keys(cfg.key_prefix, cfg.robot_id)
    counts = recording_counts(out)
    from mcap.reader import make_reader

    with out.open("rb") as fh:
        channels = {c.topic for c in make_reader(fh).get_summary().channels.values()}
    # No inference ran: no empty nav_msgs/Odometry estimate channel is declared.
    assert cfg.ros.topics.estimate not in channels and keys.wheels in channels
    assert counts[keys.wheels] == want["wheels"]
    assert counts[keys.imu] == want["imu"]
    assert counts[keys.odom("icp")] == want["icp"]
    first = next(m for _t, k, m in read_recording(out) if k == keys.wheels)
    assert first.stamp_ns == int(open_log(WARTHOG_HEAD, cfg).wheels.stamp_ns[0])


@pytest.mark.slow
def test_ros2_profile_recording_opens_in_rosbags_and_replays(router, spawn, collector, tmp_path):
    """`service sensors --record-ros2` and `record --ros2`: ros2-profile MCAPs that rosbags (the
    rosbag2 tools' format) opens, with every sensor sample as its ROS type, the simulator's
    truth and the estimate as nav_msgs/Odometry; `--source` reads it back to the streams that
    were replayed."""
    from rosbags.highlevel import AnyReader

    from mfrpinp.io.simlog import save_log

    cfg = load_config(env={})
    sim = simulate(cfg, DURATION_S, 3)
    src = save_log(sim, tmp_path / "src.npz")
    sen_rec, inf_rec = tmp_path / "sensors.mcap", tmp_path / "inference.mcap"
    got = collector([KEYS.health("inference"), KEYS.health("recorder")])
    rec = spawn("record", "--ros2", str(inf_rec), *router.overrides())
    inf = spawn("service", "inference", *router.overrides())
    wait_for(lambda: _health(got, "inference") and _health(got, "recorder"), 60, "services up")
    sensors = spawn("service", "sensors", "--source", str(src), "--speed", "8",
                    "--record-ros2", str(sen_rec), *router.overrides())  # fmt: skip
    assert sensors.wait(60) == 0, sensors.stderr.read().decode()
    n_w = len(sim.wheels.stamp_ns)

    def sent() -> int:
        h = _health(got, "inference")
        return 0 if h is None else h.counters.get(f"tx:{KEYS.estimate}", 0)

    wait_for(lambda: sent() == n_w - 1, 30, "every estimate sent")
    for p in (inf, rec):
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0, p.stderr.read().decode()[-2000:]

    t = cfg.ros.topics
    with AnyReader([sen_rec]) as r:
        counts = {c.topic: (c.msgtype, c.msgcount) for c in r.connections}
        counts.pop(t.estimate, None)  # this recorder also hears the inference running beside it
        assert counts == {
            t.wheels: ("nav_msgs/msg/Odometry", n_w),
            t.imu: ("sensor_msgs/msg/Imu", len(sim.imu.stamp_ns)),
            t.icp: ("nav_msgs/msg/Odometry", len(sim.icp.stamp_ns)),
            t.vo: ("nav_msgs/msg/Odometry", len(sim.vo.stamp_ns)),
            t.sim_truth: ("nav_msgs/msg/Odometry", len(sim.truth.stamp_ns)),
        }
        imu_conn = [c for c in r.connections if c.topic == t.imu]
        first = next(iter(r.messages(connections=imu_conn)))
        m = r.deserialize(first[2], first[0].msgtype)  # rosbags' own deserialiser
        assert m.angular_velocity.z == sim.imu.gyro[0, 2]
    back = open_log(sen_rec, cfg)  # what `service sensors --source sensors.mcap` replays
    np.testing.assert_array_equal(back.imu.stamp_ns, sim.imu.stamp_ns)
    np.testing.assert_array_equal(back.imu.accel, sim.imu.accel)
    np.testing.assert_allclose(back.wheels.omega, sim.wheels.omega, atol=1e-9)
    np.testing.assert_allclose(back.icp.pose[:, :2], sim.icp.pose[:, :2])
    assert back.vo.twist is not None  # VO's body twist survives the round trip
    with AnyReader([inf_rec]) as r:
        est = [c for c in r.connections if c.topic == t.estimate]
        assert len(est) == 1 and est[0].msgtype == "nav_msgs/msg/Odometry"
        assert est[0].msgcount >= 0.8 * (n_w - 1)  # DROP congestion control on the way
        stamps = set(int(s) for s in sim.wheels.stamp_ns)
        for conn, _t, raw in r.messages(connections=est):
            o = r.deserialize(raw, conn.msgtype)
            cov = np.asarray(o.pose.covariance).reshape(6, 6)
            assert np.all(np.isfinite(cov)) and cov[0, 0] > 0
            assert o.header.stamp.sec * 1_000_000_000 + o.header.stamp.nanosec in stamps


def test_ros2_profile_file_has_ros_types_schemas_and_the_propagated_covariance(tmp_path, router):
    """An in-process ``Recorder(ros2=True)`` (what ``record --ros2`` runs): the file's profile is
    ``ros2``; every channel is CDR with a ``ros2msg`` schema that rosbags parses back to the
    type it names; the estimate is nav_msgs/Odometry carrying the propagated covariance
    (``cov_raw`` · q̂², pose block in the pose slots), deserialised by rosbags; a ground-truth
    state is nav_msgs/Odometry on ``ros.topics.groundtruth`` with its mean (yaw wrapped, as a
    z quaternion) and covariance, read back by rosbags' AnyReader; the simulator's truth the
    same on ``ros.topics.sim_truth``. Not written, and counted: a health message (no ROS form),
    a fused state whose covariance overflows to inf in the body-frame rotation, and a NaN
    payload (rejected before anything is written)."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_types_from_msg

    from mfrpinp.bus.bus import Bus
    from mfrpinp.bus.qos import SENSOR_LOSSLESS
    from mfrpinp.core.geometry import quaternion_to_yaw
    from mfrpinp.ros import cdr
    from mfrpinp.schemas import Health, Imu, Wheels, encode

    cfg = load_config(env={}, overrides=[f'zenoh.connect=["{router.endpoint}"]'])
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    cov_raw = a @ a.T * 1e-3  # full, correlated: the estimator's propagated covariance
    est = Estimate(stamp_ns=2_000_000_000, seq=1, target_stamp_ns=1_990_000_000,
                   mean=(1.0, 2.0, 0.3, 0.5, 0.1, 0.05), std_raw=tuple(np.sqrt(np.diag(cov_raw))),
                   std=tuple(1.5 * np.sqrt(np.diag(cov_raw))), q_hat=1.5, mode="physics",
                   cov_raw=cov_raw)  # fmt: skip
    b = rng.normal(size=(6, 6))
    gt_cov = b @ b.T * 1e-2
    gt = FusedState(stamp_ns=1_500_000_000, seq=4, mean=(3.0, -1.0, 3.5, 0.8, -0.6, 0.2),
                    cov=gt_cov, source="ukf", distance_m=12.0)  # fmt: skip
    big = np.eye(6)
    big[3:5, 3:5] = 1.7e308  # finite and symmetric; R(θ)ᵀ C R(θ) overflows at θ = π/4
    overflow = FusedState(stamp_ns=1_600_000_000, seq=5, mean=(0, 0, np.pi / 4, 0, 0, 0), cov=big)
    nan_gt = encode(FusedState.model_construct(
        stamp_ns=1_700_000_000, seq=6, v=gt.v, mean=(np.nan,) * 6, cov=gt.cov, source="ukf",
        distance_m=None))  # fmt: skip
    imu = Imu(stamp_ns=1_000_000_000, seq=0, gyro=(0.0, 0.0, 0.2), accel=(0.1, 0.0, 9.8))
    wheels = Wheels(stamp_ns=1_000_000_000, seq=0, omega=(3.0, 3.5))
    path = tmp_path / "ros2.mcap"
    t = cfg.ros.topics
    assert t.groundtruth == "/mfrpinp/groundtruth"  # not a sensor topic: --source skips it
    with Bus(cfg.zenoh, name="test-pub") as bus, Recorder(cfg, path, ros2=True) as rec:
        pubs = {k: bus.publisher(k, SENSOR_LOSSLESS)
                for k in (KEYS.imu, KEYS.wheels, KEYS.estimate, KEYS.groundtruth,
                          KEYS.sim_truth, KEYS.health("sensors"))}  # fmt: skip
        wait_for(lambda: pubs[KEYS.imu].put(imu) or rec.snapshot(), 10, "the recorder")
        pubs[KEYS.wheels].put(wheels)
        pubs[KEYS.estimate].put(est)
        truth = FusedState(stamp_ns=1_400_000_000, seq=7, mean=(-2.0, 0.5, -0.25, 0, 0, 0),
                           cov=np.zeros((6, 6)), source="sim")  # fmt: skip
        pubs[KEYS.sim_truth].put(truth)
        health = Health(stamp_ns=1, seq=0, service="sensors", status="ok", uptime_s=1.0)
        pubs[KEYS.health("sensors")].put(health)
        pubs[KEYS.groundtruth].put(overflow)
        bus.session.put(KEYS.groundtruth, nan_gt)
        pubs[KEYS.groundtruth].put(gt)
        wait_for(lambda: rec.snapshot().get(t.estimate, 0) == 1
                 and rec.snapshot().get(t.groundtruth, 0) == 1
                 and rec.snapshot().get(t.sim_truth, 0) == 1 and rec.not_ros >= 1
                 and rec.non_finite == 1 and rec.counters.get(f"rejected:{KEYS.all()}") == 1,
                 10, "the estimate, the ground truth and the refusals")  # fmt: skip
    assert rec.counters.get("record_non_finite") == 1
    assert rec.snapshot()[t.groundtruth] == 1  # neither the overflow nor the NaN state
    with path.open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        assert set(chans) == {t.imu, t.wheels, t.estimate, t.groundtruth, t.sim_truth}
        assert chans[t.groundtruth].metadata == {"derived_from": KEYS.groundtruth}
        assert chans[t.sim_truth].metadata == {"derived_from": KEYS.sim_truth}
        for c in chans.values():
            schema = summary.schemas[c.schema_id]
            assert (c.message_encoding, schema.encoding) == ("cdr", "ros2msg")
            # The schema text is a ROS 2 .msg definition of the type it names.
            main = schema.data.decode().split("\n====", 1)[0]
            assert schema.name in get_types_from_msg(main, schema.name)
        names = {summary.schemas[c.schema_id].name for c in chans.values()}
        assert names == {"sensor_msgs/msg/Imu", "nav_msgs/msg/Odometry"}
        msgs = {ch.topic: m for _s, ch, m in reader.iter_messages()}
    o = cdr.typestore().deserialize_cdr(msgs[t.estimate].data, "nav_msgs/msg/Odometry")
    assert o.header.stamp.sec * 1_000_000_000 + o.header.stamp.nanosec == est.target_stamp_ns
    assert msgs[t.estimate].log_time == est.target_stamp_ns
    pose = np.asarray(o.pose.covariance).reshape(6, 6)
    want = cov_raw[:3, :3] * 1.5**2
    ix = [0, 1, 5]  # x, y, rot z
    np.testing.assert_allclose(pose[np.ix_(ix, ix)], want, rtol=1e-12)
    assert (o.pose.pose.position.x, o.pose.pose.position.y) == (1.0, 2.0)
    i = cdr.typestore().deserialize_cdr(msgs[t.imu].data, "sensor_msgs/msg/Imu")
    assert i.angular_velocity.z == 0.2

    def read_back(topic: str):
        """The one message on ``topic``, through rosbags' own reader and deserialiser (the
        file's definitions)."""
        with AnyReader([path]) as r:
            conns = [c for c in r.connections if c.topic == topic]
            assert [(c.msgtype, c.msgcount) for c in conns] == [("nav_msgs/msg/Odometry", 1)]
            [(conn, _t, raw)] = list(r.messages(connections=conns))
            return r.deserialize(raw, conn.msgtype)

    # The fused state.
    assert msgs[t.groundtruth].log_time == gt.stamp_ns
    g = read_back(t.groundtruth)
    assert g.header.stamp.sec * 1_000_000_000 + g.header.stamp.nanosec == gt.stamp_ns
    assert (g.header.frame_id, g.child_frame_id) == (cfg.ros.frame_id, cfg.ros.child_frame_id)
    p, q = g.pose.pose.position, g.pose.pose.orientation
    assert (p.x, p.y, p.z) == (3.0, -1.0, 0.0)
    yaw = 3.5 - 2 * np.pi  # wrapped to (−π, π]
    np.testing.assert_allclose((q.x, q.y, q.z, q.w), (0, 0, np.sin(yaw / 2), np.cos(yaw / 2)),
                               atol=1e-15)  # fmt: skip
    assert q.w >= 0 and quaternion_to_yaw(q.x, q.y, q.z, q.w) == pytest.approx(yaw, abs=1e-12)
    c, sn = np.cos(3.5), np.sin(3.5)
    R = np.array([[c, -sn], [sn, c]])  # body -> world
    u, v = R.T @ np.array([0.8, -0.6])
    tw = g.twist.twist
    np.testing.assert_allclose((tw.linear.x, tw.linear.y, tw.angular.z), (u, v, 0.2), rtol=1e-12)
    assert (tw.linear.z, tw.angular.x, tw.angular.y) == (0.0, 0.0, 0.0)
    uv = cfg.ros.unknown_variance
    pc = np.asarray(g.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(pc[np.ix_(ix, ix)], gt_cov[:3, :3], rtol=1e-12)
    tc = np.asarray(g.twist.covariance).reshape(6, 6)
    np.testing.assert_allclose(tc[:2, :2], R.T @ gt_cov[3:5, 3:5] @ R, rtol=1e-12)
    assert tc[5, 5] == gt_cov[5, 5]
    for full in (pc, tc):
        assert [full[k, k] for k in (2, 3, 4)] == [uv, uv, uv]  # z, roll, pitch: unknown
        others = np.ones((6, 6), dtype=bool)
        others[np.ix_(ix, ix)] = False
        np.fill_diagonal(others, False)
        assert not full[others].any()
    assert tc[0, 5] == tc[1, 5] == 0.0  # as the estimate's: no (u, v)–θ̇ cross terms

    # The simulator's truth: the same mapping, on its own topic, its zero covariance kept.
    assert msgs[t.sim_truth].log_time == truth.stamp_ns
    st = read_back(t.sim_truth)
    assert (st.pose.pose.position.x, st.pose.pose.position.y) == (-2.0, 0.5)
    q = st.pose.pose.orientation
    assert quaternion_to_yaw(q.x, q.y, q.z, q.w) == pytest.approx(-0.25, abs=1e-12)
    sc = np.asarray(st.pose.covariance).reshape(6, 6)
    assert np.all(sc[np.ix_(ix, ix)] == 0.0) and sc[2, 2] == uv
