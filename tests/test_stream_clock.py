"""Stream time: the one classifier (new / stale / restart), the reorder buffer that lets a
restart through, and the ground-truth service's path (reorder buffer + fuser) recovering."""

from __future__ import annotations

import numpy as np
import pytest

from mfrpinp.config import load_config
from mfrpinp.core.groundtruth import GroundTruthFuser
from mfrpinp.core.reorder import ReorderBuffer
from mfrpinp.core.sim import simulate
from mfrpinp.core.stream_clock import StreamClock, Tick, classify, reset_ns
from mfrpinp.core.streams import merged_events
from mfrpinp.core.units import NS

CFG = load_config(env={})
MS = 1_000_000


def test_classify_new_stale_restart_at_the_configured_distance():
    back = reset_ns(CFG)
    assert back == int(CFG.rates.clock_reset_s * NS) and back > 0
    t = 100 * NS
    assert classify(5, None, back) is Tick.NEW  # nothing seen: whatever it is, it is new
    assert classify(t + 1, t, back) is Tick.NEW
    assert classify(t, t, back) is Tick.STALE  # a duplicate
    assert classify(t, t, back, equal_is_new=True) is Tick.NEW  # merged streams share stamps
    assert classify(t - 1, t, back) is Tick.STALE
    assert classify(t - back, t, back) is Tick.STALE  # exactly the distance: still late
    assert classify(t - back - 1, t, back) is Tick.RESTART
    assert classify(t - back - 1, t, back, equal_is_new=True) is Tick.RESTART


def test_stream_clock_moves_on_new_and_restart_and_counts():
    c = StreamClock.from_config(CFG)
    back = c.back_ns
    assert c.observe(10 * NS) is Tick.NEW and c.newest_ns == 10 * NS
    assert c.observe(10 * NS) is Tick.STALE and c.observe(9 * NS) is Tick.STALE
    assert c.newest_ns == 10 * NS and c.stale == 2  # stale stamps do not move the clock
    assert c.peek(10 * NS - back - 1) is Tick.RESTART and c.restarts == 0  # peek: no change
    assert c.observe(10 * NS - back - 1) is Tick.RESTART
    assert c.newest_ns == 10 * NS - back - 1 and c.restarts == 1  # the new time line starts
    assert c.observe(10 * NS - back) is Tick.NEW  # ... and goes on from there
    c.forget()
    assert c.newest_ns is None and c.observe(0) is Tick.NEW
    with pytest.raises(ValueError, match="> 0"):
        StreamClock(0)


def test_reorder_buffer_orders_drops_late_and_lets_a_restart_through():
    back = reset_ns(CFG)
    b = ReorderBuffer(30 * MS, back)
    released = []
    for t in (100, 120, 110, 130, 150, 140, 170):  # ms; 110 and 140 overtaken on the way
        released += b.push(t * MS, t)
    assert [t // MS for t, _ in released] == [100, 110, 120, 130, 140]
    assert [it for _, it in released] == [100, 110, 120, 130, 140]
    assert b.push(139 * MS, "late") == [] and b.too_late == 1  # older than a released one
    assert b.restarts == 0 and len(b) == 2  # 150 and 170 held
    # The source restarts its clock: what is held of the old time line comes out first, in
    # order, then the buffer starts afresh from the new stamp (not too_late, not stuck).
    t0 = 170 * MS - back - 1
    out = b.push(t0, "new")
    assert [it for _, it in out] == [150, 170] and b.restarts == 1 and b.too_late == 1
    out = b.push(t0 + 10 * MS, "new+10") + b.push(t0 + 40 * MS, "new+40")
    assert [it for _, it in out] == ["new", "new+10"]
    assert [it for _, it in b.flush()] == ["new+40"]


def _service_path(fuser: GroundTruthFuser, buf: ReorderBuffer, log, shift_ns: int = 0) -> list:
    """Every sample of ``log`` through the reorder buffer into the fuser, as the groundtruth
    service does; IMU samples held back one wheel period on the way (overtaken)."""
    outs = []
    events = [(ev.stamp_ns + shift_ns, ev) for ev in merged_events(log)]
    held = None
    for t, ev in events:
        if ev.stream == "imu" and held is None:
            held = (t, ev)
            continue
        arrivals = [(t, ev)] + ([held] if held is not None else [])
        held = None
        for ta, e in arrivals:
            for _, (tt, ee) in buf.push(ta, (ta, e)):
                outs += _feed(fuser, tt, ee, log)
    for _, (tt, ee) in buf.flush():
        outs += _feed(fuser, tt, ee, log)
    return outs


def _feed(fuser: GroundTruthFuser, t: int, ev, log) -> list:
    i = ev.index
    if ev.stream == "wheels":
        return fuser.feed_wheels(t, log.wheels.omega[i])
    if ev.stream == "imu":
        return fuser.feed_imu(t, log.imu.gyro[i], log.imu.accel[i])
    o = getattr(log, ev.stream)
    return fuser.feed_odom(ev.stream, t, o.pose[i], o.pose_cov[i])


def test_groundtruth_service_path_recovers_from_a_clock_restart():
    """Reorder buffer + fuser together (the groundtruth service's path): a log replayed from
    the start, after it ran 60 s later in its clock, gives the same fused states again — the
    buffer lets the restart through to the fuser, which starts a fresh filter."""
    log = simulate(CFG, 10.0, seed=3)
    buf = ReorderBuffer(int(CFG.groundtruth.reorder_s * NS), reset_ns(CFG))
    fuser = GroundTruthFuser(CFG)
    first = _service_path(fuser, buf, log, shift_ns=60 * NS)
    again = _service_path(fuser, buf, log)
    assert buf.restarts == 1 and buf.too_late == 0
    assert fuser.counters()["clock_resets"] == 1
    assert len(first) > 400 and len(again) == len(first)
    # The fresh filter is the same as a fresh service's: the old time line left no trace.
    fresh = _service_path(GroundTruthFuser(CFG), ReorderBuffer(buf.delay_ns, reset_ns(CFG)), log)
    np.testing.assert_array_equal([o.stamp_ns for o in again], [o.stamp_ns for o in fresh])
    np.testing.assert_allclose(np.stack([o.mean for o in again]),
                               np.stack([o.mean for o in fresh]), rtol=0, atol=1e-12)  # fmt: skip
    assert fuser.is_high_fidelity(again[-1].stamp_ns)


def test_after_a_restart_no_output_is_high_fidelity_before_a_new_pose():
    """The old time line's last pose lies in the new one's future: kept, it would make every
    output for as long as the jump look fused with LiDAR/VO."""
    log = simulate(CFG, 4.0, seed=3)
    fuser = GroundTruthFuser(CFG)
    buf = ReorderBuffer(int(CFG.groundtruth.reorder_s * NS), reset_ns(CFG))
    _service_path(fuser, buf, log, shift_ns=60 * NS)
    t0 = int(log.wheels.stamp_ns[0])
    assert fuser.is_high_fidelity(int(log.wheels.stamp_ns[-1]) + 60 * NS)
    fuser.feed_wheels(t0, log.wheels.omega[0])  # the replay's first sample: wheels only
    assert fuser.counters()["clock_resets"] == 1
    assert fuser.last_hf_ns is None and not fuser.is_high_fidelity(t0 + 10 * MS)
