"""Benchmarks: print the figures (not tests; nothing here asserts).

    .venv/bin/python bench/run.py [--only NAME ...] [--seconds S]

Sections: sim (simulator speed), physics (g1/g2 batch throughput), codec (msgpack encode/decode),
bus (one-way latency through a real router process on loopback at 50 Hz).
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
    from mfrpinp.bus.bus import Bus
    from mfrpinp.config import load_config
    from mfrpinp.launcher import wait_port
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


SECTIONS = {"sim": bench_sim, "physics": bench_physics, "codec": bench_codec, "bus": bench_bus}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--only", nargs="*", choices=sorted(SECTIONS), help="sections to run")
    ap.add_argument("--seconds", type=float, default=10.0, help="duration of the bus benchmark")
    args = ap.parse_args()
    for name in args.only or SECTIONS:
        SECTIONS[name](args)


if __name__ == "__main__":
    main()
