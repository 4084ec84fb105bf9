"""Every setpoint within every limit: random closed-loop steps per controller (issue 15.1).

For each controller, with and without Ruckig smoothing, runs random piecewise-constant commands
(jumps, reversals, pure rotations) on random platforms (2-5 wheels, offsets up to 5 m,
couplings ±1, limits over two decades, 20/50/100 Hz) until ``--steps`` closed-loop steps are
done, and counts

* setpoint samples outside a limit (the run summary's ``violations``: steering rate and
  acceleration, drive speed and acceleration, relative slack 1e-6) and outside the drive
  motor's bound with its compensation (``|v + R·(d/R − kappa)·rate| ≤ drive_speed``);
* samples where the wheel modules executed beyond one of the four limits.

The MPC (optimiser and PID fallback) and the smoother pass every setpoint through
``icmplan.limits.clip_setpoints``; the baselines without smoothing are by design unlimited
(their violations are what the README's tables compare), so only their modules are checked.

    MPLBACKEND=Agg python scripts/limits_check.py [--steps 10000] [--mpc-steps 2000] [--quick]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from icmplan import Limits, Platform, Wheel
from icmplan.controllers import make_controller
from icmplan.runfile import VIOLATION_RTOL, summarize
from icmplan.sim import simulate
from icmplan.smoothing import RuckigSmoother

CONTROLLERS = ("raw", "cartesian", "spherical", "pid", "cob", "greedy", "mpc")


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def odd_platform(rng: np.random.Generator) -> Platform:
    n = int(rng.integers(2, 6))
    while True:
        xy = rng.uniform(-1.0, 1.0, (n, 2))
        diff = xy[:, None] - xy[None]
        if np.min(np.hypot(diff[..., 0], diff[..., 1]) + 9 * np.eye(n)) > 0.1:
            break
    wheels = tuple(
        Wheel(
            f"w{i}",
            float(xy[i, 0]),
            float(xy[i, 1]),
            radius=float(rng.uniform(0.02, 0.3)),
            offset=float(rng.choice([0.0, rng.uniform(-5.0, 5.0)])),
            coupling=float(rng.uniform(-1.0, 1.0)),
        )
        for i in range(n)
    )
    limits = Limits(
        steer_rate=_log_uniform(rng, 1.0, 100.0),
        steer_accel=_log_uniform(rng, 4.0, 400.0),
        drive_speed=_log_uniform(rng, 0.1, 10.0),
        drive_accel=_log_uniform(rng, 0.2, 20.0),
        steer_jerk=_log_uniform(rng, 40.0, 4000.0),
        drive_jerk=_log_uniform(rng, 2.0, 200.0),
    )
    return Platform("odd", wheels, limits, control_rate=float(rng.choice([20.0, 50.0, 100.0])))


def random_commands(rng: np.random.Generator, n: int) -> np.ndarray:
    cmd = np.zeros((n, 3))
    k = 0
    while k < n:
        m = int(rng.integers(1, 12))
        kind = rng.integers(0, 4)
        v = rng.normal(0.0, 0.6, 3) * np.array([1.0, 1.0, 2.0])
        if kind == 0:
            v[:2] = 0.0
        elif kind == 1:
            v[2] = 0.0
        elif kind == 2:
            v[:] = 0.0
        cmd[k : k + m] = v
        k += m
    return cmd


def check(name: str, smooth: bool, steps: int, seed: int, run_len: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    done = viol = motor = module = runs = 0
    t0 = time.perf_counter()
    while done < steps:
        p = odd_platform(rng)
        n = min(run_len, steps - done)
        ctrl = make_controller(name, p)
        run = simulate(
            p, random_commands(rng, n), ctrl, smoother=RuckigSmoother(p) if smooth else None
        )
        lim, dt = p.limits, p.dt
        viol += summarize(run)["violations"]
        rr = p.radii * p.comp_factors
        m = np.abs(run.wheel_speed + rr * run.steer_rate) > lim.drive_speed * (1 + VIOLATION_RTOL)
        motor += int(np.count_nonzero(np.any(m, axis=1)))
        s = np.vstack([run.steer_init[None], run.steer_actual])
        rate = np.diff(s, axis=0) / dt
        acc = np.diff(np.vstack([np.zeros((1, p.n_wheels)), rate]), axis=0) / dt
        v = np.vstack([np.zeros((1, p.n_wheels)), run.speed_actual])
        bad = (
            (np.abs(rate) > lim.steer_rate * (1 + 1e-9))
            | (np.abs(acc) > lim.steer_accel * (1 + 1e-9))
            | (np.abs(run.speed_actual) > lim.drive_speed * (1 + 1e-9))
            | (np.abs(np.diff(v, axis=0) / dt) > lim.drive_accel * (1 + 1e-9))
        )
        module += int(np.count_nonzero(np.any(bad, axis=1)))
        done += n
        runs += 1
    return {
        "steps": done,
        "runs": runs,
        "violations": viol,
        "motor": motor,
        "module": module,
        "s": time.perf_counter() - t0,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000, help="per controller and smoothing")
    ap.add_argument("--mpc-steps", type=int, default=None, help="for the MPC (default --steps)")
    ap.add_argument("--run-length", type=int, default=200, help="steps per random run")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="300 steps each, MPC 60")
    args = ap.parse_args()
    steps = 300 if args.quick else args.steps
    mpc_steps = 60 if args.quick else (args.mpc_steps or steps)
    print(
        f"{'controller':10s} {'smoothing':9s} {'steps':>7s} {'runs':>5s} {'violations':>10s} "
        f"{'motor':>6s} {'modules':>7s} {'time s':>7s}"
    )
    fail = False
    for name in args.controllers.split(","):
        for smooth in (False, True):
            n = mpc_steps if name == "mpc" else steps
            r = check(name, smooth, n, args.seed, args.run_length)
            limited = smooth or name == "mpc"
            flag = ""
            if r["module"] or (limited and (r["violations"] or r["motor"])):
                flag, fail = "  <- FAIL", True
            print(
                f"{name:10s} {'ruckig' if smooth else 'off':9s} {r['steps']:7d} {r['runs']:5d} "
                f"{r['violations']:10d} {r['motor']:6d} {r['module']:7d} {r['s']:7.1f}{flag}",
                flush=True,
            )
    print(
        "violations, motor: setpoint samples beyond a limit (baselines without smoothing are "
        "unlimited by design);\nmodules: samples the wheel modules executed beyond a limit."
    )
    return 1 if fail else 0


if __name__ == "__main__":
    sys.exit(main())
