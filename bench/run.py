"""Benchmarks: print the figures (not tests; nothing here asserts).

    .venv/bin/python bench/run.py [--only NAME ...] [--seconds S]

Sections: sim (simulator speed), physics (g1/g2 batch throughput), codec (msgpack encode/decode),
bus (one-way latency through a real router process on loopback at 50 Hz), groundtruth (UKF
accuracy on sim and on the Warthog CSV at $MFRPINP_WARTHOG or ../shared/datasets, and cost),
train (MFR-PINP training iterations/s at batch 2000), suite (`mfrpinp bench`: inference
compute of MFR-PINP/DKF/UKF, max rate, it/s, services over Zenoh; writes bench.json).
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time

import numpy as np


def _timeit(fn, min_s: float = 0.5) -> float:
    """Seconds per call of ``fn`` (repeats until ``min_s`` of total time)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= min_s:
            return dt / n


def bench_sim(_: argparse.Namespace) -> None:
    from mfrpinp.config import Config
    from mfrpinp.core.sim import simulate

    cfg = Config()
    t = _timeit(lambda: simulate(cfg, 120.0, 0), 1.0)
    print(f"sim: 120 s of robot in {t:.3f} s  ({120.0 / t:.0f}x real time)")


def bench_physics(_: argparse.Namespace) -> None:
    import torch

    from mfrpinp.config import RobotParams
    from mfrpinp.core.physics import g1, g2

    p = RobotParams()
    rng = np.random.default_rng(0)
    x, u, dt = rng.normal(size=(2000, 6)), rng.normal(size=(2000, 2)), np.full(2000, 0.02)
    xt, ut, dtt = (torch.tensor(a, dtype=torch.float32) for a in (x, u, dt))
    for name, fn in (("g1", g1), ("g2", g2)):
        tn = _timeit(lambda fn=fn: fn(x, u, dt, p))
        tt = _timeit(lambda fn=fn: fn(xt, ut, dtt, p))
        print(f"physics: {name} batch 2000  numpy {tn * 1e6:7.1f} us   torch {tt * 1e6:7.1f} us")
    x1, u1 = x[0], u[0]
    print(f"physics: g2 single step numpy {_timeit(lambda: g2(x1, u1, 0.02, p)) * 1e6:.1f} us")


def bench_codec(_: argparse.Namespace) -> None:
    from mfrpinp.schemas import Estimate, FusedState, Imu, Wheels, decode, encode

    msgs = {
        "Wheels": Wheels(stamp_ns=1, seq=1, omega=(1.0, 2.0)),
        "Imu": Imu(stamp_ns=1, seq=1, gyro=(0.1, 0.2, 0.3), accel=(0, 0, 9.8), mag=(1, 0, 0)),
        "FusedState": FusedState(stamp_ns=1, seq=1, mean=np.zeros(6), cov=np.eye(6)),
        "Estimate": Estimate(
            stamp_ns=1,
            seq=1,
            target_stamp_ns=2,
            mean=np.zeros(6),
            std_raw=np.ones(6),
            std=np.ones(6) * 1.5,
            q_hat=1.5,
            mode="learned",
        ),
    }
    for name, m in msgs.items():
        data = encode(m)
        te = _timeit(lambda m=m: encode(m), 0.3)
        cls = type(m)
        td = _timeit(lambda data=data, cls=cls: decode(data, cls), 0.3)
        print(
            f"codec: {name:10s} {len(data):4d} B  "
            f"encode {te * 1e6:6.1f} us  decode {td * 1e6:6.1f} us"
        )


def bench_bus(args: argparse.Namespace) -> None:
    from mfrpinp.apps.launcher import wait_port
    from mfrpinp.bus.bus import Bus
    from mfrpinp.config import load_config
    from mfrpinp.schemas import Wheels

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [sys.executable, "-m", "mfrpinp", "router", "--listen", ep, "--log-level", "error"]
    )
    try:
        wait_port("127.0.0.1", port, 15.0, router)
        zc = load_config(overrides=[f'zenoh.connect=["{ep}"]'], env={}).zenoh
        lat: list[float] = []
        got = threading.Event()
        n = int(args.seconds * 50)

        def on_msg(msg: Wheels, _key: str) -> None:
            lat.append((time.time_ns() - msg.stamp_ns) * 1e-6)
            if len(lat) >= n:
                got.set()

        with Bus(zc, "bench-sub") as sub, Bus(zc, "bench-pub") as pub:
            sub.subscribe("bench/wheels", Wheels, on_msg)
            p = pub.publisher("bench/wheels")
            time.sleep(0.5)  # let the subscription reach the publisher before timing
            t0 = time.monotonic()
            for i in range(n):
                due = t0 + i / 50.0
                time.sleep(max(0.0, due - time.monotonic()))
                p.put(Wheels(stamp_ns=time.time_ns(), seq=i, omega=(1.0, 2.0)))
            got.wait(5.0)
        a = np.asarray(lat)
        print(
            f"bus: 50 Hz Wheels via router, client->router->client, {len(a)}/{n} received: "
            f"one-way p50 {np.percentile(a, 50):.2f} ms  p99 {np.percentile(a, 99):.2f} ms  "
            f"max {a.max():.2f} ms"
        )
    finally:
        router.terminate()
        router.wait(5)


def bench_groundtruth(_: argparse.Namespace) -> None:
    from mfrpinp.config import load_config
    from mfrpinp.core.geometry import wrap_angle
    from mfrpinp.core.groundtruth import GroundTruthFuser, fuse_log
    from mfrpinp.core.sim import simulate
    from mfrpinp.io.logs import open_log

    cfg = load_config(env={})
    lf_cfg = load_config(overrides=["groundtruth.sources=[wheels, imu]"], env={})

    def err(fused, ref_t, ref_xy):
        idx = np.searchsorted(ref_t, fused.stamp_ns).clip(0, len(ref_t) - 1)
        return np.hypot(*(fused.state[:, :2] - ref_xy[idx]).T)

    log = simulate(cfg, 120.0, 0)
    t0 = time.perf_counter()
    full = fuse_log(log, cfg)
    dt = time.perf_counter() - t0
    n_meas = sum(log.counts()[k] for k in ("wheels", "imu", "icp", "vo"))
    lf = fuse_log(log, lf_cfg)
    tr = log.truth
    e_full, e_lf = err(full, tr.stamp_ns, tr.state[:, :2]), err(lf, tr.stamp_ns, tr.state[:, :2])
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    idx = np.searchsorted(tr.stamp_ns, full.stamp_ns).clip(0, len(tr.stamp_ns) - 1)
    yaw = float(np.sqrt(np.mean(wrap_angle(full.state[:, 2] - tr.state[idx, 2]) ** 2)))
    print(
        f"groundtruth: sim 120 s seed 0: position RMSE ICP+VO {rms(e_full):.3f} m, "
        f"LF-only {rms(e_lf):.3f} m (ratio {rms(e_full) / rms(e_lf):.3f}); yaw RMSE {yaw:.4f} rad"
    )
    print(
        f"groundtruth: offline fusion {n_meas} measurements + {len(full.stamp_ns)} outputs in "
        f"{dt:.2f} s = {dt / n_meas * 1e6:.0f} us per measurement (predict+update, incl. outputs)"
    )
    s = log.start_ns()
    gap = (s + int(50e9), s + int(70e9))
    g = fuse_log(log.withheld("icp", *gap), cfg)
    e = err(g, tr.stamp_ns, tr.state[:, :2])
    tg = g.stamp_ns
    at_end = float(e[(tg >= gap[1] - int(1e9)) & (tg < gap[1])].mean())
    after = float(e[(tg >= gap[1] + int(2e9)) & (tg < gap[1] + int(10e9))].max())
    print(
        f"groundtruth: sim ICP withheld 20 s: error at end of gap {at_end:.3f} m, "
        f"max 2-10 s after return {after:.3f} m"
    )

    # Per-step cost of one predict+update, measured on the filter itself.
    fuser = GroundTruthFuser(cfg)
    fuser.feed_wheels(0, [1.0, 1.2])
    k = [1]

    def step() -> None:
        k[0] += 1
        fuser.feed_wheels(k[0] * 20_000_000, [1.0, 1.2])

    print(f"groundtruth: one wheel predict(20 ms)+update {_timeit(step) * 1e6:.0f} us")

    wcfg = load_config("config/warthog.yaml", env={})
    path = args_warthog()
    if path is None:
        print("groundtruth: Warthog CSV not found (set MFRPINP_WARTHOG=path); skipped")
        return
    wlog = open_log(path, wcfg)
    icp = wlog.icp
    w_full = fuse_log(wlog, wcfg)
    e = err(w_full, icp.stamp_ns, icp.pose[:, :2])
    print(f"groundtruth: Warthog {path.name}: fused vs ICP position RMS {rms(e):.3f} m")
    # ICP withheld on a 30 s moving segment: drift vs the withheld ICP poses.
    moving = np.hypot(*np.diff(icp.pose[:, :2], axis=0).T) > 0.01
    start = int(icp.stamp_ns[np.argmax(moving)]) + int(20e9)
    seg = (start, start + int(30e9))
    w_gap = fuse_log(wlog.withheld("icp", *seg), wcfg)
    inside = (icp.stamp_ns >= seg[0]) & (icp.stamp_ns < seg[1])
    idx = np.searchsorted(w_gap.stamp_ns, icp.stamp_ns[inside]).clip(0, len(w_gap.stamp_ns) - 1)
    drift = np.hypot(*(w_gap.state[idx, :2] - icp.pose[inside, :2]).T)
    path_m = float(np.sum(np.hypot(*np.diff(icp.pose[inside, :2], axis=0).T)))
    print(
        f"groundtruth: Warthog ICP withheld 30 s ({path_m:.1f} m driven): drift at end "
        f"{drift[-1]:.2f} m, max {drift.max():.2f} m"
    )


def args_warthog():
    import os
    from pathlib import Path

    for cand in (os.environ.get("MFRPINP_WARTHOG"), "../shared/datasets/warthog-grass-a.csv"):
        if cand and Path(cand).is_file():
            return Path(cand)
    return None


def bench_train(_: argparse.Namespace) -> None:
    """MFR-PINP training iterations/s at batch 2000 (Adam step incl. frozen-decoder bookkeeping)."""
    import torch

    from mfrpinp.config import Config, TrainConfig
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.features import samples_from_hf
    from mfrpinp.core.model import Trainer
    from mfrpinp.core.sim import simulate

    cfg = Config()
    log = simulate(cfg, 120.0, seed=0)
    w, tr = log.wheels, log.truth
    print(f"train (torch {torch.__version__}, {torch.get_num_threads()} threads, batch 2000)")
    for hidden, heads in ((64, 4), (128, 4)):
        mc = cfg.model.model_copy(update={"hidden": hidden, "heads": heads})
        s = samples_from_hf(
            w.stamp_ns, w.omega, tr.stamp_ns, tr.state, cfg.robot, mc.context_len, mc.hf_max_age_s
        )
        t = Trainer(mc, TrainConfig(batch_size=2000), FeatureStats.fit(s))
        t.add(s)
        per_it = _timeit(t.step, 5.0)
        n = sum(p.numel() for p in t.model.trainable())
        print(
            f"  hidden {hidden:4d} heads {heads} context {mc.context_len}: {1 / per_it:6.2f} it/s"
            f"  ({n} parameters)"
        )


def bench_inference(_: argparse.Namespace) -> None:
    """Per-step cost of the online estimator (feature window + MFR-PINP forward), no bus."""
    import torch

    from mfrpinp.config import Config
    from mfrpinp.core.estimator import OnlineEstimator
    from mfrpinp.core.feature_stats import FeatureStats
    from mfrpinp.core.features import samples_from_hf
    from mfrpinp.core.model import Trainer
    from mfrpinp.core.sim import simulate

    torch.set_num_threads(1)
    cfg = Config()
    log = simulate(cfg, 60.0, seed=0)
    w, tr = log.wheels, log.truth
    mc = cfg.model
    s = samples_from_hf(
        w.stamp_ns, w.omega, tr.stamp_ns, tr.state, cfg.robot, mc.context_len, mc.hf_max_age_s
    )
    model = Trainer(mc, cfg.train, FeatureStats.fit(s)).model
    est = OnlineEstimator(cfg)
    est.set_model(model, 1)
    est.on_hf(int(tr.stamp_ns[0]), tr.state[0])
    lat = []
    for i in range(len(w.stamp_ns)):
        t0 = time.perf_counter()
        est.on_wheels(int(w.stamp_ns[i]), w.omega[i])
        lat.append(time.perf_counter() - t0)
    a = np.asarray(lat[mc.context_len + 5 :]) * 1e3
    print(
        f"inference: one step (hidden {mc.hidden}, context {mc.context_len}, 1 thread): "
        f"p50 {np.percentile(a, 50):.2f} ms  p99 {np.percentile(a, 99):.2f} ms "
        f"({est.counters['learned']} learned, {est.counters.get('model_rejected', 0)} refused)"
    )


def bench_suite(args: argparse.Namespace) -> None:
    """The issue-#6 figures (`mfrpinp bench --out`): one source, mfrpinp/apps/benchmark/."""
    from mfrpinp.apps.benchmark.report import run_bench

    run_bench("bench.json", (), max(args.seconds, 10.0))
    print("suite: wrote bench.json")


SECTIONS = {
    "suite": bench_suite,
    "inference": bench_inference,
    "sim": bench_sim,
    "physics": bench_physics,
    "codec": bench_codec,
    "bus": bench_bus,
    "groundtruth": bench_groundtruth,
    "train": bench_train,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--only", nargs="*", choices=sorted(SECTIONS), help="sections to run")
    ap.add_argument("--seconds", type=float, default=10.0, help="duration of the bus benchmark")
    args = ap.parse_args()
    for name in args.only or SECTIONS:
        SECTIONS[name](args)


if __name__ == "__main__":
    main()
