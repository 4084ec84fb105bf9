"""Benchmark: import a 10-minute bag of 100 Hz twists as a scenario (goal: under 2 s).

Writes one bag per storage (sqlite3 and MCAP, with rosbags' writer, irregular timing) into a
temporary folder and times :func:`icmplan.scenario.load_scenario` on it; prints the median of
the repeats. ``--export`` also times writing a simulated run of that length as MCAP.

    python scripts/bench_bag.py [--minutes 10] [--rate 100] [--repeats 5] [--export]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def write_bag(path: Path, storage: str, minutes: float, rate: float, stamped: bool) -> int:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    v3 = ts.types["geometry_msgs/msg/Vector3"]
    twist = ts.types["geometry_msgs/msg/Twist"]
    rng = np.random.default_rng(0)
    n = round(minutes * 60 * rate)
    # 100 Hz with jitter, and a few dropouts longer than the watchdog.
    dt = np.full(n, 1e9 / rate) + rng.normal(0, 0.1e9 / rate, n)
    dt[rng.integers(0, n, 20)] += 0.8e9
    t_ns = 1_700_000_000_000_000_000 + np.cumsum(np.maximum(dt, 1e5)).astype(np.int64)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    mt = "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist"
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c = w.add_connection("/cmd_vel", mt, typestore=ts)
        for k in range(n):
            msg = twist(linear=v3(x=0.4 * np.sin(k / 500), y=0.1, z=0.0), angular=v3(0.0, 0.0, 0.3))
            if stamped:
                sec, nsec = divmod(int(t_ns[k]), 1_000_000_000)
                hdr = ts.types["std_msgs/msg/Header"](
                    stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                    frame_id="base_link",
                )
                msg = ts.types["geometry_msgs/msg/TwistStamped"](header=hdr, twist=msg)
            w.write(c, int(t_ns[k]), ts.serialize_cdr(msg, mt))
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--export", action="store_true", help="also time writing a run as MCAP")
    args = ap.parse_args()

    from icmplan.scenario import load_scenario

    with tempfile.TemporaryDirectory() as tmp:
        for storage in ("sqlite3", "mcap"):
            for stamped in (False, True):
                bag = Path(tmp) / f"bag_{storage}_{int(stamped)}"
                n = write_bag(bag, storage, args.minutes, args.rate, stamped)
                times, cpu = [], []
                for _ in range(args.repeats):
                    t0, c0 = time.perf_counter(), time.process_time()
                    sc = load_scenario(bag)
                    times.append(time.perf_counter() - t0)
                    cpu.append(time.process_time() - c0)
                kind = "TwistStamped" if stamped else "Twist"
                print(
                    f"import {storage:7s} {kind:12s} {n} messages ({sc.duration:.0f} s): "
                    f"median {statistics.median(times):.3f} s over {args.repeats} "
                    f"(min {min(times):.3f} s, CPU median {statistics.median(cpu):.3f} s; "
                    "goal < 2 s)"
                )
        if args.export:
            from icmplan.bag import write_run_mcap
            from icmplan.controllers import make_controller
            from icmplan.platform import Platform
            from icmplan.sim import simulate

            p = Platform.care_o_bot_3()
            _, cmd = sc.sample(p.dt)
            run = simulate(p, cmd, make_controller("raw", p), scenario="bench")
            t0 = time.perf_counter()
            write_run_mcap(run, Path(tmp) / "run.mcap")
            print(f"export {run.n} steps as MCAP: {time.perf_counter() - t0:.2f} s (one run)")


if __name__ == "__main__":
    main()
