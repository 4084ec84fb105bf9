"""Throughput of the twist -> spherical ICM -> wheel-setpoint path: numpy against CasADi.

Three ways to evaluate the same kinematics (icmplan.kinematics, Care-O-bot 3 preset):

* numpy, vectorised over the whole batch (``twist_to_icm`` then ``wheel_setpoints``);
* a ``casadi.Function`` built once from the same functions on SX symbols, evaluated over the
  batch with ``.map(N)`` (serial);
* the same Function called one sample at a time from Python (what a control loop does);
* with ``--jit``, the same two for that Function compiled to C by CasADi's JIT (needs a C
  compiler; compile time not counted).

Prints samples per second (median over repeats) and each rate as a ratio to numpy's, all from
the same run, and checks that the three agree. ``--quick`` runs a small batch in about a second.

    MPLBACKEND=Agg python scripts/bench_kinematics.py [--quick] [--jit] [--samples N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np

from icmplan import Platform
from icmplan.kinematics import twist_to_icm, wheel_setpoints


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after one warm-up call, s."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def build_function(platform: Platform, jit: bool = False) -> ca.Function:
    """``(twist[3], measured_steer[W]) -> (steer[W], speed[W])`` from the library's formulas."""
    twist = ca.SX.sym("twist", 3)
    meas = ca.SX.sym("measured_steer", platform.n_wheels)
    steer, speed = wheel_setpoints(platform, twist_to_icm(twist, platform.d_max), meas)
    opts: dict[str, Any] = (
        {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"]}} if jit else {}
    )
    return ca.Function(
        "setpoints_jit" if jit else "setpoints",
        [twist, meas],
        [steer, speed],
        ["twist", "measured"],
        ["steer", "speed"],
        opts,
    )


def largest_difference(
    f: ca.Function, f_map: ca.Function, args: tuple[ca.DM, ca.DM], ref: tuple[np.ndarray, ...]
) -> float:
    """Largest |difference| of the mapped call and of one single call against numpy."""
    mapped = [np.asarray(x).T for x in f_map(*args)]
    single = [np.asarray(x).ravel() for x in f(args[0][:, 0], args[1][:, 0])]
    return max(
        max(float(np.max(np.abs(m - r))) for m, r in zip(mapped, ref, strict=True)),
        max(float(np.max(np.abs(o - r[0]))) for o, r in zip(single, ref, strict=True)),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small batch, few repeats")
    parser.add_argument("--jit", action="store_true", help="also time a JIT-compiled Function")
    parser.add_argument("--samples", type=int, default=None, help="batch size (default 1e5)")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats (default 7)")
    args = parser.parse_args(argv)
    n = args.samples or (10_000 if args.quick else 100_000)
    repeats = args.repeats or (3 if args.quick else 7)
    n_single = min(n, 500 if args.quick else 5_000)

    platform = Platform.care_o_bot_3()
    rng = np.random.default_rng(0)
    twist = rng.uniform([-1.1, -1.1, -1.8], [1.1, 1.1, 1.8], size=(n, 3))
    meas = rng.uniform(-np.pi, np.pi, size=(n, platform.n_wheels))

    def run_numpy() -> tuple[np.ndarray, np.ndarray]:
        return wheel_setpoints(platform, twist_to_icm(twist, platform.d_max), meas)

    twist_dm, meas_dm = ca.DM(twist.T), ca.DM(meas.T)  # columns are samples
    rows = [(twist_dm[:, k], meas_dm[:, k]) for k in range(n_single)]
    ref = run_numpy()

    results = [("numpy, vectorised", n, n / median_seconds(run_numpy, repeats))]
    err = 0.0
    variants = [("SX", False)] + ([("SX, JIT-compiled C", True)] if args.jit else [])
    for label, jit in variants:
        try:
            f = build_function(platform, jit=jit)
        except RuntimeError as exc:  # no C compiler
            print(f"skipping {label}: {str(exc).splitlines()[0]}")
            continue
        f_map = f.map(n)
        # the paths agree before any of them is timed
        err = max(err, largest_difference(f, f_map, (twist_dm, meas_dm), ref))

        def run_map(f_map: ca.Function = f_map) -> object:
            return f_map(twist_dm, meas_dm)

        def run_single(f: ca.Function = f) -> None:
            for t_k, m_k in rows:
                f(t_k, m_k)

        results.append(
            (f"casadi.Function ({label}) .map(N)", n, n / median_seconds(run_map, repeats))
        )
        results.append(
            (
                f"casadi.Function ({label}), one per call",
                n_single,
                n_single / median_seconds(run_single, max(1, repeats // 2)),
            )
        )

    rate_np = results[0][2]
    print(
        f"twist -> ICM -> wheel setpoints, {platform.name} ({platform.n_wheels} wheels), "
        f"median of {repeats} repeats"
    )
    print(f"{'path':<52} {'samples':>8} {'samples/s':>12} {'vs numpy':>9}")
    for name, count, rate in results:
        print(f"{name:<52} {count:>8d} {rate:>12.4g} {rate / rate_np:>9.3g}")
    print(f"largest difference between the paths: {err:.2e}")
    return 0 if err < 1e-12 else 1


if __name__ == "__main__":
    raise SystemExit(main())
