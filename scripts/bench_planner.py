"""Benchmark of the offline planner (icmplan.planner): prints numbers, asserts nothing.

1. Pose to pose, every bundled ``[poses]`` task: the free-time method with an empty solver
   cache and then warm (median of ``--repeats``), the same without jerk rows (``jerk=False``,
   the plans of earlier versions), without IPOPT's scaling (``PLAN_IPOPT_NO_SCALING``: tried,
   not the default) and bisection on the number of steps, all in the same run; the straight
   move against the analytic minimum time (Ruckig's jerk-limited one; the bang-bang time
   without jerk rows); and each default and jerk-free plan executed as ``icmplan sim TASK
   --reference PLAN`` does (the default MPC with preview, Ruckig on, the 20 ms budget): how far
   from the plan's end it stops.
2. Command tracking: the plan (jerk-limited, the default, and without jerk rows) against the
   closed-loop MPC (no smoothing on either) on ``problems/slalom.toml`` and
   ``problems/fig10.toml``: tracking RMS, violations and peak jerks; and each plan executed as
   ``icmplan sim SCENARIO --reference PLAN`` does.
3. Solve times of command tracking for scenarios of 10 s, 60 s and 300 s at 50 Hz (a slalom-like
   command of constant forward speed, oscillating rotation and sideways drift, with stops):
   each method of ``--methods`` (the default splice method, and the windows method of earlier
   versions: not at 300 s unless ``--full``) with each solver of ``--solvers`` (IPOPT, the
   default, and fatrop), with an empty solver cache, then warm (median of ``--repeats``), all
   in the same run; the splice method with IPOPT also without jerk rows (``jerk=False``). Each
   row prints wall and CPU seconds (the CPU time of this process: less
   sensitive to the other jobs of a shared machine) and the load average before and after.

Usage::

    python scripts/bench_planner.py            # everything (minutes: the MPC runs are slow)
    python scripts/bench_planner.py --quick    # a smoke run: short cases only
    python scripts/bench_planner.py --full     # also windows at 300 s, and 60 s as one solve
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from icmplan.controllers import make_controller
from icmplan.planner import PlanResult, bang_bang_time, plan_commands, plan_poses
from icmplan.planner.pose_nlp import PLAN_IPOPT_NO_SCALING
from icmplan.planner.tracking import TRACK_METHOD, TRACK_SOLVER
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


def load() -> str:
    """The 1-minute load average (2 cores, shared)."""
    return f"{os.getloadavg()[0]:.1f}"


def pose_section(p: Platform, quick: bool, repeats: int) -> None:
    """Every bundled pose task: today's free-time method (cold cache, then warm-cache runs:
    median), without jerk rows and without scaling, against bisection; the straight move
    against the analytic minimum time; the plans executed by the default MPC."""
    print("== pose to pose (minimum time): free time vs bisection")
    lim = p.limits
    cases: list[tuple[str, PoseTask, Any]] = []
    if quick:
        cases = [("translate 0.3 m", PoseTask((0.0, 0.0, 0.0), (0.3, 0.0, 0.0)), 0.0)]
    else:
        for path in sorted((ROOT / "problems").glob("*.toml")):
            sc = load_scenario(path)
            if sc.poses is not None:
                cases.append((path.stem, sc.poses, sc.initial_steer))
    with tempfile.TemporaryDirectory(prefix="icmplan_bench_cache_") as tmp:
        for label, task, steer in cases:
            plans = {}
            for setting, opts, jerk in (
                ("default", None, True),
                ("no jerk rows", None, False),
                ("no scaling", PLAN_IPOPT_NO_SCALING, True),
            ):
                runs = []
                for i in range(1 + repeats):  # the first with an empty cache
                    t0, c0 = time.perf_counter(), time.process_time()
                    res = plan_poses(
                        p, task, initial_steer=steer, cache=tmp, options=opts, jerk=jerk
                    )
                    runs.append((time.perf_counter() - t0, time.process_time() - c0, res))
                    if i == 0:
                        _pose_line(f"{label} free time ({setting}), cold cache", res, *runs[0][:2])
                plans[setting] = runs[-1][2]
                if repeats:
                    res = runs[-1][2]
                    _pose_line(
                        f"{label} free time ({setting}), warm cache (median of {repeats})",
                        res,
                        float(np.median([r[0] for r in runs[1:]])),
                        float(np.median([r[1] for r in runs[1:]])),
                    )
            res = plans["default"]
            t0, c0 = time.perf_counter(), time.process_time()
            bis = plan_poses(p, task, initial_steer=steer, free_time=False)
            _pose_line(
                f"{label} bisection", bis, time.perf_counter() - t0, time.process_time() - c0
            )
            d = float(np.hypot(task.goal[0] - task.start[0], task.goal[1] - task.start[1]))
            if task.goal[2] == task.start[2] and not task.obstacles and not task.via:
                t_j = jerk_time(d, lim.drive_speed, lim.drive_accel, lim.drive_jerk)
                t_bb = bang_bang_time(d, lim.drive_speed, lim.drive_accel)
                for what, t_ref, r in (
                    ("jerk-limited (Ruckig)", t_j, res),
                    ("bang-bang, against the plan without jerk rows", t_bb, plans["no jerk rows"]),
                ):
                    ft = [e for e in r.info.get("log", []) if e.get("free_time")]
                    est = ft[-1]["duration"] if ft else float("nan")
                    print(
                        f"    analytic {what} {t_ref:.4f} s: plan {r.duration:.4f} s "
                        f"({100 * (r.duration - t_ref) / t_ref:+.2f} %, on the 20 ms grid), "
                        f"free-time optimum {est:.4f} s ({100 * (est - t_ref) / t_ref:+.3f} %)"
                    )
            for setting in ("default", "no jerk rows"):
                _executed(p, f"{label} plan ({setting})", plans[setting])
    print(f"  peak RSS {peak_rss_mb():.0f} MB")


def jerk_time(d: float, speed: float, accel: float, jerk: float) -> float:
    """Ruckig's time-optimal rest-to-rest time over ``d`` within speed, accel and jerk."""
    from ruckig import InputParameter, Ruckig, Trajectory

    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [d]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [speed], [accel], [jerk]
    traj = Trajectory(1)
    Ruckig(1).calculate(inp, traj)
    return float(traj.duration)


def _executed(p: Platform, label: str, res: PlanResult) -> None:
    """The plan run as ``icmplan sim TASK --reference PLAN`` runs it (the default MPC with the
    plan's twist previewed and its angles given, Ruckig on, the default budget): how far from
    the plan's end it stops."""
    from icmplan.planner import reference
    from icmplan.smoothing import RuckigSmoother

    if res.run is None:
        return
    ref = reference(res.run)
    run = simulate(
        p,
        ref.commands,
        ref.controller(p),
        initial_steer=ref.initial_steer,
        smoother=RuckigSmoother(p),
        preview=ref.commands,
    )
    run = ref.place(run)
    s = summarize(run)
    gap = float(np.hypot(*(run.pose[-1, :2] - res.run.pose[-1, :2])))
    dh = abs(float(run.pose[-1, 2] - res.run.pose[-1, 2]))
    print(
        f"    {label} executed by the default MPC: ends {gap * 1e3:.2f} mm / {dh * 1e3:.2f} mrad "
        f"from the plan's end, tracking {s['tracking_rms']:.3g} m/s, violations "
        f"{s['violations']}, fallback {100 * s['fallback_fraction']:.1f} %"
    )


def _pose_line(label: str, res: PlanResult, wall: float, cpu: float) -> None:
    s = res.summary()
    print(
        f"  {label}: duration {res.duration:.3f} s (baseline {res.baseline_duration:.3f} s), "
        f"{res.info.get('method')}, violations {s.get('violations')}, goal error "
        f"{s.get('goal_error_m', 0) * 1e3:.2g} mm / {s.get('goal_error_rad', 0) * 1e3:.2g} mrad;"
        f" {res.solves} solves, {res.iterations} iterations, build {res.build_time:.1f} s, "
        f"solve {res.solve_time:.1f} s, wall {wall:.1f} s, CPU {cpu:.1f} s, load {load()}"
    )


def tracking_section(p: Platform, quick: bool) -> None:
    print("== command tracking: plan (future known) vs closed-loop MPC, no smoothing")
    names = ["slalom", "fig10"]
    for name in names:
        sc = load_scenario(ROOT / f"problems/{name}.toml")
        _, cmd = sc.sample(p.dt)
        if quick:
            cmd = cmd[:100]
        for jerk in (True, False):
            label = "plan" if jerk else "plan without jerk rows"
            t0 = time.perf_counter()
            res = plan_commands(p, cmd, initial_steer=sc.initial_steer, scenario=name, jerk=jerk)
            wall = time.perf_counter() - t0
            sp = res.summary()
            print(
                f"  {name} ({len(cmd)} steps), {label}: tracking_rms "
                f"{sp.get('tracking_rms', np.nan):.5f} m/s, violations {sp.get('violations')}, "
                f"peak jerks {sp.get('peak_steer_jerk_ratio', np.nan):.2f} / "
                f"{sp.get('peak_wheel_jerk_ratio', np.nan):.2f} of the limits, "
                f"{sp.get('windows', 0)} windows, solve {res.solve_time:.1f} s (wall {wall:.1f} s)"
            )
            _executed(p, label, res)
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
            f"  {name}: closed-loop MPC tracking_rms {sm['tracking_rms']:.5f} m/s, violations "
            f"{sm['violations']}, fallback {sm['fallback_fraction']:.3f} (wall {wall_mpc:.1f} s)"
        )


def timing_section(
    p: Platform,
    quick: bool,
    full: bool,
    window: int | None,
    lookahead: int | None,
    repeats: int,
    methods: list[str],
    solvers: list[str],
) -> None:
    print(
        f"== solve times of command tracking at 50 Hz (methods {', '.join(methods)}, default "
        f"{TRACK_METHOD}; solvers {', '.join(solvers)}, default {TRACK_SOLVER}; window "
        f"{window or 'default'}, lookahead {lookahead or 'default'})"
    )
    durations = [2.0, 4.0] if quick else [10.0, 60.0, 300.0]
    for dur in durations:
        sc = long_command(dur)
        _, cmd = sc.sample(p.dt)
        for method in methods:
            # The windows method (the earlier default) takes minutes at 300 s: only with --full.
            if method == "windows" and dur >= 300.0 and not full:
                continue
            variants = [(solver, True) for solver in solvers]
            if method == "splice" and "ipopt" in solvers:
                variants.append(("ipopt", False))
            for solver, jerk in variants:
                with tempfile.TemporaryDirectory() as cache:  # empty for each first row
                    labels = ["cold cache"] + ["warm cache"] * max(repeats, 1)
                    warm: list[tuple[float, float]] = []
                    for label in labels:
                        l0 = load()
                        t0, c0 = time.perf_counter(), time.process_time()
                        res = plan_commands(
                            p,
                            cmd,
                            scenario=sc.name,
                            method=method,  # type: ignore[arg-type]
                            window=window,
                            lookahead=lookahead,
                            cache=cache,
                            solver=solver,  # type: ignore[arg-type]
                            jerk=jerk,
                        )
                        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                        s = res.summary()
                        if label == "warm cache":
                            warm.append((wall, cpu))
                        st = res.run.meta["controller"]["settings"] if res.run else {}
                        print(
                            f"  {dur:g} s ({len(cmd)} steps), {method} "
                            f"{st.get('window')}/{st.get('lookahead')}, {solver}"
                            f"{'' if jerk else ', no jerk rows'}, {label}: "
                            f"{res.status}, {s.get('windows', 0)} windows, exact "
                            f"{res.info.get('exact_steps', 0)} steps, {res.iterations} "
                            f"iterations, build {res.build_time:.2f} s, solve "
                            f"{res.solve_time:.2f} s, wall {wall:.2f} s, CPU {cpu:.2f} s, "
                            f"tracking_rms {s.get('tracking_rms', np.nan):.6f} m/s, violations "
                            f"{s.get('violations')}, peak RSS {peak_rss_mb():.0f} MB, "
                            f"load {l0}->{load()}"
                        )
                if warm:
                    print(
                        f"  {dur:g} s, {method}, {solver}{'' if jerk else ', no jerk rows'}: "
                        f"warm-cache median wall "
                        f"{statistics.median(w for w, _ in warm):.2f} s, CPU "
                        f"{statistics.median(c for _, c in warm):.2f} s"
                    )
    if full and not quick:
        sc = long_command(60.0)
        _, cmd = sc.sample(p.dt)
        t0 = time.perf_counter()
        res = plan_commands(p, cmd, scenario=sc.name, method="windows", window=len(cmd))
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
    ap.add_argument("--repeats", type=int, default=3, help="warm-cache runs per pose task (median)")
    ap.add_argument("--window", type=int, default=None, help="tracking window, steps")
    ap.add_argument("--lookahead", type=int, default=None, help="lookahead of a window, steps")
    ap.add_argument(
        "--methods",
        default="splice,windows",
        help="tracking methods to compare in the same run (comma-separated)",
    )
    ap.add_argument(
        "--solvers",
        default="ipopt,fatrop",
        help="tracking solvers to compare in the same run (comma-separated)",
    )
    args = ap.parse_args()
    p = Platform.care_o_bot_3()
    if args.only in (None, "pose"):
        pose_section(p, args.quick, args.repeats)
    if args.only in (None, "track"):
        tracking_section(p, args.quick)
    if args.only in (None, "time"):
        methods = [m for m in args.methods.split(",") if m]
        solvers = [s for s in args.solvers.split(",") if s]
        timing_section(
            p, args.quick, args.full, args.window, args.lookahead, args.repeats, methods, solvers
        )


if __name__ == "__main__":
    main()
