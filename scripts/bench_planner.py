"""Benchmark of the offline planner (icmplan.planner): prints numbers, asserts nothing.

1. Pose to pose: ``problems/p2p_translate.toml`` against the analytic bang-bang time of the
   drive limits, ``problems/p2p_park.toml`` against the simple baseline.
2. Command tracking: the plan against the closed-loop MPC (no smoothing on either) on
   ``problems/slalom.toml`` and ``problems/fig10.toml``: tracking RMS and violations.
3. Solve times of command tracking for scenarios of 10 s, 60 s and 300 s at 50 Hz (a slalom-like
   command of constant forward speed, oscillating rotation and sideways drift, with stops).

Usage::

    python scripts/bench_planner.py            # everything (minutes: the MPC runs are slow)
    python scripts/bench_planner.py --quick    # a smoke run: short cases only
    python scripts/bench_planner.py --full     # also the 60 s case as one solve (no windows)
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np

from icmplan.controllers import make_controller
from icmplan.planner import bang_bang_time, plan, plan_commands
from icmplan.platform import Platform
from icmplan.runfile import summarize
from icmplan.scenario import PoseTask, Scenario, Sine, load_scenario
from icmplan.sim import simulate

ROOT = Path(__file__).resolve().parents[1]


def long_command(duration: float) -> Scenario:
    """Forward 0.4 m/s with rotation ±0.6 rad/s (period 6 s) and sideways ±0.15 m/s (period
    11 s), ramped up over the first and down over the last second, with a 1 s stop every 30 s."""
    times = [0.0, 1.0]
    values = [[0.0, 0.0, 0.0], [0.4, 0.0, 0.0]]
    t = 30.0
    while t + 2.0 < duration - 1.0:
        times += [t - 0.5, t, t + 1.0, t + 1.5]
        values += [[0.4, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.4, 0.0, 0.0]]
        t += 30.0
    times += [duration - 1.0, duration]
    values += [[0.4, 0.0, 0.0], [0.0, 0.0, 0.0]]
    stop = duration - 1.0
    return Scenario(
        name=f"long{duration:g}",
        duration=duration,
        times=np.array(times),
        values=np.array(values),
        interp="linear",
        sines=(
            Sine(channel=2, amplitude=0.6, period=6.0, start=1.0, stop=stop),
            Sine(channel=1, amplitude=0.15, period=11.0, start=1.0, stop=stop),
        ),
    )


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def pose_section(p: Platform, quick: bool) -> None:
    print("== pose to pose (minimum time)")
    lim = p.limits
    cases = [("p2p_translate", load_scenario(ROOT / "problems/p2p_translate.toml"))]
    if quick:
        cases = [
            (
                "translate 0.3 m",
                Scenario(name="t03", poses=PoseTask((0.0, 0.0, 0.0), (0.3, 0.0, 0.0))),
            )
        ]
    else:
        cases.append(("p2p_park", load_scenario(ROOT / "problems/p2p_park.toml")))
    for label, sc in cases:
        t0 = time.perf_counter()
        res = plan(p, sc)
        wall = time.perf_counter() - t0
        s = res.summary()
        print(f"  {label}: {res.message}")
        print(
            f"    duration {res.duration:.3f} s, baseline {res.baseline_duration:.3f} s, "
            f"violations {s.get('violations')}, goal error {s.get('goal_error_m', 0) * 1e3:.2g} mm"
            f" / {s.get('goal_error_rad', 0) * 1e3:.2g} mrad; {res.solves} solves, "
            f"{res.iterations} iterations, build {res.build_time:.1f} s, solve "
            f"{res.solve_time:.1f} s, wall {wall:.1f} s"
        )
        assert sc.poses is not None
        d = float(np.hypot(sc.poses.goal[0] - sc.poses.start[0], sc.poses.goal[1]))
        if sc.poses.goal[2] == sc.poses.start[2] and not sc.poses.obstacles:
            t_bb = bang_bang_time(d, lim.drive_speed, lim.drive_accel)
            print(
                f"    analytic bang-bang {t_bb:.4f} s: plan {res.duration:.4f} s, "
                f"{100 * (res.duration - t_bb) / t_bb:+.2f} %"
            )


def tracking_section(p: Platform, quick: bool) -> None:
    print("== command tracking: plan (future known) vs closed-loop MPC, no smoothing")
    names = ["slalom", "fig10"]
    for name in names:
        sc = load_scenario(ROOT / f"problems/{name}.toml")
        _, cmd = sc.sample(p.dt)
        if quick:
            cmd = cmd[:100]
        t0 = time.perf_counter()
        res = plan_commands(p, cmd, initial_steer=sc.initial_steer, scenario=name)
        wall = time.perf_counter() - t0
        sp = res.summary()
        t0 = time.perf_counter()
        run = simulate(
            p,
            cmd,
            make_controller("mpc", p, budget_ms=1e6),
            initial_steer=sc.initial_steer,
            scenario=name,
        )
        wall_mpc = time.perf_counter() - t0
        sm = summarize(run)
        print(
            f"  {name} ({len(cmd)} steps): plan tracking_rms {sp.get('tracking_rms', np.nan):.5f}"
            f" m/s, violations {sp.get('violations')}, solve {res.solve_time:.1f} s (wall "
            f"{wall:.1f} s); MPC tracking_rms {sm['tracking_rms']:.5f} m/s, violations "
            f"{sm['violations']}, fallback {sm['fallback_fraction']:.3f} (wall {wall_mpc:.1f} s)"
        )


def timing_section(p: Platform, quick: bool, full: bool, window: int, lookahead: int) -> None:
    print(
        f"== solve times of command tracking at 50 Hz (window {window} steps, "
        f"lookahead {lookahead})"
    )
    durations = [2.0, 4.0] if quick else [10.0, 60.0, 300.0]
    for dur in durations:
        sc = long_command(dur)
        _, cmd = sc.sample(p.dt)
        t0 = time.perf_counter()
        res = plan_commands(p, cmd, scenario=sc.name, window=window, lookahead=lookahead)
        wall = time.perf_counter() - t0
        s = res.summary()
        print(
            f"  {dur:g} s ({len(cmd)} steps): {res.status}, {s.get('windows', 0)} windows, "
            f"{res.iterations} iterations, build {res.build_time:.1f} s, solve "
            f"{res.solve_time:.1f} s, wall {wall:.1f} s, tracking_rms "
            f"{s.get('tracking_rms', np.nan):.5f} m/s, violations {s.get('violations')}, "
            f"peak RSS {peak_rss_mb():.0f} MB"
        )
    if full and not quick:
        sc = long_command(60.0)
        _, cmd = sc.sample(p.dt)
        t0 = time.perf_counter()
        res = plan_commands(p, cmd, scenario=sc.name, window=len(cmd))
        wall = time.perf_counter() - t0
        print(
            f"  60 s as one solve: {res.status}, {res.iterations} iterations, build "
            f"{res.build_time:.1f} s, solve {res.solve_time:.1f} s, wall {wall:.1f} s, "
            f"peak RSS {peak_rss_mb():.0f} MB"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smoke run: short cases only")
    ap.add_argument("--full", action="store_true", help="also 60 s as one solve")
    ap.add_argument(
        "--only", choices=["pose", "track", "time"], help="run one section only", default=None
    )
    ap.add_argument("--window", type=int, default=600, help="window of long scenarios, steps")
    ap.add_argument("--lookahead", type=int, default=250, help="lookahead of a window, steps")
    args = ap.parse_args()
    p = Platform.care_o_bot_3()
    if args.only in (None, "pose"):
        pose_section(p, args.quick)
    if args.only in (None, "track"):
        tracking_section(p, args.quick)
    if args.only in (None, "time"):
        timing_section(p, args.quick, args.full, args.window, args.lookahead)


if __name__ == "__main__":
    main()
