"""The live view: real router, real `mfrpinp foxglove` process, real schema messages published
over Zenoh, and a plain WebSocket client (the `websockets` package) speaking the Foxglove
WebSocket protocol: it reads serverInfo and advertise, subscribes, and decodes the binary
messageData frames with the schemas the server advertised (protobuf descriptors, ros2msg
text through rosbags, JSON)."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_client import FoxgloveClient, yaw

from conftest import free_port, mfrpinp_cmd, stop_process, wait_for
from mfrpinp.apps.launcher import wait_port
from mfrpinp.bus.bus import Bus
from mfrpinp.core.conformal import sidak_z
from mfrpinp.core.signing import Signer
from mfrpinp.io.keys import load_private_key
from mfrpinp.schemas import Estimate, FusedState, Keys, Quantile, Wheels, encode

ROBOT = "sim0"
TOPICS = {
    "estimate_pose": f"/{ROBOT}/estimate/pose",
    "groundtruth_pose": f"/{ROBOT}/groundtruth/pose",
    "truth_pose": f"/{ROBOT}/truth/pose",
    "scene": f"/{ROBOT}/scene",
    "estimate_stats": f"/{ROBOT}/estimate/stats",
    "calibration": f"/{ROBOT}/calibration",
    "view_stats": f"/{ROBOT}/foxglove/stats",
}
ALPHA = 0.1  # calibrator.alpha's default: the band's drift term uses its Šidák z


# -- fixtures --------------------------------------------------------------------------------


@pytest.fixture
def view(router, spawn, model_keys):
    """A running `mfrpinp foxglove` on a free port, joined to the router; (proc, url)."""
    port = free_port()
    url = f"ws://127.0.0.1:{port}"
    proc = spawn("foxglove", "--url", url, *router.overrides(), *model_keys)
    assert wait_port("127.0.0.1", port, 20.0, proc), proc.stderr.read().decode()[-2000:]
    yield proc, url
    if proc.poll() is None:
        stop_process(proc, signal.SIGTERM, 10)


@pytest.fixture
def client(view):
    with FoxgloveClient(view[1]) as c:
        c.wait_advertised(list(TOPICS.values()))
        c.subscribe(list(TOPICS.values()))
        yield c


def _signer(model_keys: list[str]) -> Signer:
    priv = next(s for s in model_keys if s.startswith("security.signing_key="))
    return Signer(load_private_key(priv.partition("=")[2]))


def _estimate(k: int, **over: Any) -> Estimate:
    """A learned estimate with a correlated x–y covariance and HF drift; step k moves 0.1 m."""
    t = 1_000_000_000 + k * 20_000_000
    q = 1.7
    cov = np.diag([0.04, 0.09, 0.01, 0.02, 0.02, 0.005])
    cov[0, 1] = cov[1, 0] = 0.03  # ρ = 0.5
    std_raw = np.sqrt(np.diag(cov))
    fields: dict[str, Any] = dict(
        stamp_ns=t - 20_000_000,
        seq=k,
        target_stamp_ns=t,
        mean=(0.1 * k, -0.05 * k, 0.3, 0.5, -0.2, 0.1),
        std_raw=tuple(std_raw),
        std=tuple(q * std_raw),
        q_hat=q,
        model_version=7,
        quantile_version=3,
        mode="learned",
        latency_us=850.0,
        cov_raw=cov,
        hf_age_s=0.04,
        drift_std=(0.05, 0.02, 0.01),
    )
    fields.update(over)
    return Estimate(**fields)


def _fused(k: int, source: str = "ukf") -> FusedState:
    t = 1_000_000_000 + k * 20_000_000
    cov = np.diag([0.01, 0.02, 0.003, 0.1, 0.1, 0.05])
    cov[0, 1] = cov[1, 0] = -0.005
    return FusedState(
        stamp_ns=t,
        seq=k,
        mean=(0.1 * k + 0.01, -0.05 * k, 0.31, 0.5, -0.2, 0.1),
        cov=cov,
        source=source,
    )


def _publish_until(
    client: FoxgloveClient, publish: Callable[[int], None], done: Callable[[], bool], what: str
) -> int:
    """Publish step k = 0, 1, ... every 50 ms until ``done()`` (the server's Zenoh subscriber
    may need a moment after start); returns the number of steps published."""
    k = 0

    def step() -> bool:
        nonlocal k
        publish(k)
        k += 1
        client.pump(0.05)
        return done()

    wait_for(step, 20.0, what)
    return k


# -- tests -----------------------------------------------------------------------------------


def test_serves_estimate_truth_scene_and_calibration_as_published(router, client, model_keys):
    keys = Keys("mfrpinp", ROBOT)
    signer = _signer(model_keys)
    est: dict[int, Estimate] = {}
    gt: dict[int, FusedState] = {}
    quantile = signer.sign(
        Quantile(
            stamp_ns=time.time_ns(),
            seq=1,
            version=3,
            alpha=ALPHA,
            q_hat=1.7,
            n=500,
            coverage_joint=0.912,
            mode="split",
        )
    )
    with Bus(router.zenoh(), "test-publisher") as bus:
        pubs = {k: bus.publisher(k) for k in (keys.estimate, keys.groundtruth, keys.sim_truth)}
        qpub = bus.publisher(keys.quantile)

        def publish(k: int) -> None:
            est[k], gt[k] = _estimate(k), _fused(k)
            pubs[keys.estimate].put(est[k])
            pubs[keys.groundtruth].put(gt[k])
            pubs[keys.sim_truth].put(_fused(k, "sim"))
            if k % 5 == 0:
                qpub.put(quantile)

        def all_kinds_and_a_scene() -> bool:
            scenes = client.messages(TOPICS["scene"])
            return all(client.messages(t) for t in TOPICS.values()) and any(
                len(s.entities) == 4 and all(len(e.lines[0].points) > 5 for e in s.entities)
                for s in scenes
            )

        _publish_until(client, publish, all_kinds_and_a_scene, "every topic and a full scene")

    # What was advertised: the schemas a Foxglove panel needs.
    assert client.server_info["name"] == f"mfrpinp {ROBOT}"
    ch = client.channels
    assert (
        ch[TOPICS["estimate_pose"]]["schemaName"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    )
    assert "float64[36] covariance" in ch[TOPICS["estimate_pose"]]["schema"]
    assert ch[TOPICS["truth_pose"]]["schemaName"] == "foxglove.PoseInFrame"
    assert ch[TOPICS["scene"]]["schemaName"] == "foxglove.SceneUpdate"
    assert ch[TOPICS["estimate_stats"]]["schemaName"] == "mfrpinp.EstimateStats"

    # The estimate pose: position, heading and the calibrated covariance (q̂² cov_raw, drift).
    poses = client.messages(TOPICS["estimate_pose"])
    for p in poses:
        k = round((p.header.stamp.sec * 10**9 + p.header.stamp.nanosec - 10**9) / 20_000_000)
        e = est[k]
        assert p.header.frame_id == "odom"
        assert (p.pose.pose.position.x, p.pose.pose.position.y) == pytest.approx(e.mean[:2])
        o = p.pose.pose.orientation
        assert yaw(o.x, o.y, o.z, o.w) == pytest.approx(e.mean[2])
        c = np.asarray(p.pose.covariance).reshape(6, 6)
        cov = np.asarray(e.cov_raw) * e.q_hat**2
        assert c[0, 0] == pytest.approx(cov[0, 0] + 0.05**2)
        assert c[1, 1] == pytest.approx(cov[1, 1] + 0.02**2)
        assert c[0, 1] == pytest.approx(cov[0, 1]) and c[1, 0] == pytest.approx(cov[0, 1])
        assert c[5, 5] == pytest.approx(cov[2, 2] + 0.01**2)
        assert c[2, 2] == 0.0 and np.all(np.isfinite(c))

    # Ground truth with its own covariance; the simulator's truth as a foxglove.PoseInFrame.
    g = client.messages(TOPICS["groundtruth_pose"])[-1]
    kg = round((g.header.stamp.sec * 10**9 + g.header.stamp.nanosec - 10**9) / 20_000_000)
    assert g.pose.pose.position.x == pytest.approx(gt[kg].mean[0])
    gc = np.asarray(g.pose.covariance).reshape(6, 6)
    assert gc[0, 1] == pytest.approx(-0.005) and gc[5, 5] == pytest.approx(0.003)
    tr = client.messages(TOPICS["truth_pose"])[-1]
    assert tr.frame_id == "odom"
    kt = round((tr.timestamp.seconds * 10**9 + tr.timestamp.nanos - 10**9) / 20_000_000)
    assert tr.pose.position.x == pytest.approx(0.1 * kt + 0.01)
    o = tr.pose.orientation
    assert yaw(o.x, o.y, o.z, o.w) == pytest.approx(0.31)

    # Plot-able values: weights version, q̂, the band, the calibrator's coverage.
    z = sidak_z(ALPHA)
    s = client.messages(TOPICS["estimate_stats"])[-1]
    e = est[round((s["target_stamp_ns"] - 10**9) / 20_000_000)]
    assert s["weights_version"] == 7 and s["quantile_version"] == 3 and s["learned"] == 1
    assert s["q_hat"] == pytest.approx(1.7) and s["latency_ms"] == pytest.approx(0.85)
    assert s["band_x_m"] == pytest.approx(math.hypot(e.std[0], z * 0.05))
    assert s["band_y_m"] == pytest.approx(math.hypot(e.std[1], z * 0.02))
    cal = client.messages(TOPICS["calibration"])[-1]
    assert cal == {
        "version": 3,
        "q_hat": 1.7,
        "coverage": 0.912,
        "target_coverage": pytest.approx(0.9),
        "n": 500,
        "mode": "split",
    }

    # The scene: the three trajectories as published, and the ellipse whose box is the band.
    scene = next(
        s
        for s in reversed(client.messages(TOPICS["scene"]))
        if len(s.entities) == 4 and all(len(e.lines[0].points) > 5 for e in s.entities)
    )
    ents = {e.id: e for e in scene.entities}
    assert set(ents) == {
        "trajectory/estimate",
        "trajectory/groundtruth",
        "trajectory/truth",
        "ellipse",
    }
    line = ents["trajectory/estimate"].lines[0]
    assert ents["trajectory/estimate"].frame_id == "odom"
    xy = np.array([(p.x, p.y) for p in line.points])
    # Published positions step 0.11 m (> trajectory_step_m): every one is kept, in order (from
    # the first the server's subscriber saw).
    k0 = round(xy[0, 0] / 0.1)
    np.testing.assert_allclose(xy, [est[k0 + i].mean[:2] for i in range(len(xy))], atol=1e-9)
    ring = ents["ellipse"].lines[0]
    kinds = ring.DESCRIPTOR.fields_by_name["type"].enum_type.values_by_number
    assert kinds[ring.type].name == "LINE_LOOP" and kinds[line.type].name == "LINE_STRIP"
    pts = np.array([(p.x, p.y) for p in ring.points])
    assert len(pts) == 64
    # The ellipse is around the estimate the scene was built from (the latest at that time).
    center = pts.mean(axis=0)
    k_last = round(center[0] / 0.1)
    e = est[k_last]
    np.testing.assert_allclose(center, e.mean[:2], atol=1e-9)
    half = np.abs(pts - center).max(axis=0)
    band = [math.hypot(e.std[0], z * 0.05), math.hypot(e.std[1], z * 0.02)]
    np.testing.assert_allclose(half, band, rtol=2e-3)  # 64 vertices: within cos(π/64)
    # Tilted like the model's x–y correlation (ρ = 0.5 > 0): x and y grow together.
    assert np.corrcoef(pts[:, 0], pts[:, 1])[0, 1] > 0.3


def test_bad_input_is_counted_and_nothing_non_finite_is_sent(router, view, client, model_keys):
    from mfrpinp.bus.session import open_session

    proc, _ = view
    keys = Keys("mfrpinp", ROBOT)
    unsigned = Quantile(stamp_ns=1, seq=1, version=9, alpha=0.1, q_hat=3.0, n=10, mode="split")
    # Finite on the wire (std = q̂·std_raw ≈ 1e160), but q̂² · cov_raw overflows to inf.
    huge = np.diag([1e300, 1e300, 1.0, 1.0, 1.0, 1.0])
    overflow = _estimate(
        900,
        cov_raw=huge,
        std_raw=tuple(np.sqrt(np.diag(huge))),
        std=tuple(1e10 * np.sqrt(np.diag(huge))),
        q_hat=1e10,
    )
    session = open_session(router.zenoh())
    try:
        with Bus(router.zenoh(), "test-publisher") as bus:
            est_pub = bus.publisher(keys.estimate)

            def stats() -> dict:
                s = client.messages(TOPICS["view_stats"])
                return s[-1] if s else {}

            def publish_bad(k: int) -> None:
                session.put(keys.estimate, b"\xc1 not msgpack")
                session.put(keys.estimate, encode(Wheels(stamp_ns=5, seq=k, omega=(1.0, 2.0))))
                session.put(keys.quantile, encode(unsigned))
                est_pub.put(overflow)

            _publish_until(
                client,
                publish_bad,
                lambda: (
                    stats().get("rejected", 0) >= 2
                    and stats().get("quantiles_refused", 0) >= 1
                    and stats().get("nonfinite_dropped", 0) >= 1
                ),
                "the bad payloads counted on the view's stats",
            )
            # Still serving: a good estimate after the bad ones comes through.
            _publish_until(
                client,
                lambda k: est_pub.put(_estimate(k)),
                lambda: bool(client.messages(TOPICS["estimate_pose"])),
                "a valid estimate after the bad input",
            )
    finally:
        session.close()
    assert proc.poll() is None, "the server died on bad input"
    assert not client.messages(TOPICS["calibration"]), "an unsigned quantile was shown"
    for p in client.messages(TOPICS["estimate_pose"]):
        assert p.header.stamp.sec * 10**9 + p.header.stamp.nanosec != overflow.target_stamp_ns
        assert np.all(np.isfinite(p.pose.covariance))
    for s in client.messages(TOPICS["estimate_stats"]):
        assert s["target_stamp_ns"] != overflow.target_stamp_ns  # JSON: no NaN/Infinity parsed


def test_stops_cleanly_and_refuses_a_bad_url_or_a_taken_port(router, view, spawn, tmp_path):
    proc, url = view
    port = int(url.rsplit(":", 1)[1])
    # A second server on the same port says why and exits 2 (nothing half-started).
    second = spawn("foxglove", "--url", url, *router.overrides(), "--set",
                   "security.require_signatures=false")  # fmt: skip
    assert second.wait(30) == 2
    assert "cannot serve Foxglove on" in second.stdout.read().decode()
    bad = subprocess.run(
        mfrpinp_cmd("foxglove", "--url", "http://127.0.0.1:80"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "foxglove.url" in bad.stderr
    # The SDK speaks the protocol's current name only: a client offering just the old one is
    # refused at the handshake (what the README says about older viewers).
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with pytest.raises(InvalidStatus, match="400"):
        connect(url, subprotocols=["foxglove.websocket.v1"], open_timeout=10).__enter__()
    # `up --foxglove` refuses a taken view port up front (its supervisor would restart a view
    # that cannot bind for ever).
    up = subprocess.run(
        mfrpinp_cmd("up", "--foxglove", "--set", f"foxglove.url={url}", "--set",
                    f'zenoh.connect=["tcp/127.0.0.1:{free_port()}"]', "--run-dir", str(tmp_path)),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert up.returncode == 2 and f"already listens on {url}" in up.stdout, up.stdout
    assert wait_port("127.0.0.1", port, 1.0)  # the first one still serves
    stop_process(proc, signal.SIGTERM, 10)
    assert proc.returncode == 0, proc.stderr.read().decode()[-2000:]


@pytest.mark.slow
def test_up_with_foxglove_serves_the_running_system(tmp_path: Path):
    """`mfrpinp up --foxglove`: the simulated robot's estimates, truth and scene in Foxglove."""
    port, ws_port = free_port(), free_port()
    sets = ["--set", f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
            "--set", f"foxglove.url=ws://127.0.0.1:{ws_port}"]  # fmt: skip
    up = subprocess.Popen(
        mfrpinp_cmd("up", "--foxglove", *sets, "--duration", "60", "--run-dir", str(tmp_path)),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        assert wait_port("127.0.0.1", ws_port, 60.0, up), "the live view did not start"
        with FoxgloveClient(f"ws://127.0.0.1:{ws_port}") as c:
            topics = [TOPICS["estimate_pose"], TOPICS["truth_pose"], TOPICS["scene"]]
            c.wait_advertised(topics)
            c.subscribe([*topics, TOPICS["estimate_stats"]])
            wait_for(
                lambda: (c.pump(0.2), len(c.messages(TOPICS["estimate_pose"])) > 50)[1],
                60,
                "estimates from the running system",
            )
            n0, t0 = len(c.messages(TOPICS["estimate_pose"])), time.monotonic()
            c.pump(5.0)
            hz = (len(c.messages(TOPICS["estimate_pose"])) - n0) / (time.monotonic() - t0)
            print(f"foxglove: estimate poses at {hz:.1f} Hz over the WebSocket")
            assert hz > 40
            assert c.messages(TOPICS["truth_pose"])
            want = {"trajectory/estimate", "trajectory/truth", "trajectory/groundtruth", "ellipse"}

            def moved() -> bool:  # a trajectory shows once the robot moved its first step
                c.pump(0.2)
                return any(want <= {e.id for e in s.entities} for s in c.messages(TOPICS["scene"]))

            wait_for(moved, 30, "the three trajectories and the ellipse in the scene")
            for p in c.messages(TOPICS["estimate_pose"]):
                assert np.all(np.isfinite(p.pose.covariance))
    finally:
        up.send_signal(signal.SIGINT)
        code = up.wait(60)
    out = up.stdout.read().decode()
    assert code == 0, out[-2000:]
    assert "foxglove" in json.loads((tmp_path / "processes.json").read_text())


def test_the_shipped_layout_is_the_default_configs_and_names_real_fields():
    from mfrpinp.apps.liveview.topics import (
        CALIBRATION_SCHEMA,
        ESTIMATE_STATS_SCHEMA,
        layout_json,
        topic_names,
    )
    from mfrpinp.config import load_config

    cfg = load_config(env={})
    shipped = Path(__file__).resolve().parent.parent / "docs" / "foxglove-layout.json"
    assert shipped.read_text() == layout_json(cfg), "regenerate: mfrpinp foxglove --layout FILE"
    layout = json.loads(shipped.read_text())
    topics = topic_names(cfg.robot_id)
    assert set(topics.values()) == set(TOPICS.values())  # what the server advertises (above)
    fields = {
        topics["estimate_stats"]: ESTIMATE_STATS_SCHEMA["properties"],
        topics["calibration"]: CALIBRATION_SCHEMA["properties"],
    }

    def panels(node: dict):
        if node.get("type") == "panel":
            yield node
        for item in node.get("items", []):
            yield from panels(item["content"])

    found = {p["panelType"]: p for p in panels(layout["content"])}
    assert set(found) == {"ThreeDee", "Plot", "RawMessages"}
    three_d = found["ThreeDee"]["config"]
    assert set(three_d["topics"]) <= set(topics.values()) and three_d["followTf"] == "odom"
    assert three_d["topics"][topics["estimate_pose"]]["showCovariance"] is True
    plotted = [s["value"] for p in panels(layout["content"]) if p["panelType"] == "Plot"
               for s in p["config"]["paths"]]  # fmt: skip
    assert len(plotted) >= 6
    for path in plotted:
        topic, _, field = path.rpartition(".")
        assert field in fields[topic], path


@pytest.mark.parametrize(
    "url",
    ["http://127.0.0.1:8765", "ws://127.0.0.1", "ws://127.0.0.1:0", "ws://127.0.0.1:70000",
     "ws://127.0.0.1:8765/path", "ws:// 127.0.0.1:8765"],
)  # fmt: skip
def test_the_url_is_validated(url):
    from mfrpinp.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="foxglove.url"):
        load_config(overrides=[f"foxglove.url={url}"], env={})


def test_the_url_gives_host_and_port():
    from mfrpinp.config import load_config

    assert load_config(env={}).foxglove.host_port() == ("127.0.0.1", 8765)
    cfg = load_config(overrides=["foxglove.url=ws://[::1]:9000"], env={})
    assert cfg.foxglove.host_port() == ("::1", 9000)
