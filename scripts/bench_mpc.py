"""Per-step solve time of the MPC's OCP, per solver option and horizon, against do-mpc.

Runs the OCP of :mod:`icmplan.ocp` in a receding-horizon loop on bundled command profiles
(the setpoints executed exactly, as the wheel modules do with feasible setpoints; warm-started
from the shifted previous solution) and prints per-step solve time (median, p95, p99, max, ms),
iterations, failures, and the ratio of each median and p99 to do-mpc's on the same OCP written
with do-mpc's discrete-time model (same variables, constraints, cost, and the MPC's IPOPT
options) in the same run. do-mpc is a benchmark-only dependency (``pip install -e '.[bench]'``);
without it the do-mpc rows are skipped.

    python scripts/bench_mpc.py [--horizons 10 20 40] [--steps 300] [--quick]
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from icmplan import Platform
from icmplan.controllers.mpc import MPCSettings
from icmplan.ocp import IPOPT_DEFAULTS, OCP, OCPSpec, ipopt_receding
from icmplan.scenario import load_scenario
from icmplan.state import WheelState

ROOT = Path(__file__).resolve().parent.parent
#: Command stream: (file, first step, last step) pieces, back to back: steady slalom driving,
#: the 90-degree step entering the preview and being turned (step 150), and fig10's rotation
#: from rest (step 50) and translation added during it (step 125) -- the hard steps.
SCENARIOS = (("slalom.toml", 0, 100), ("step90.toml", 100, 200), ("fig10.toml", 20, 170))

#: The MPC's cost weights (``MPCSettings``), used by every option and by do-mpc; the
#: real-time iteration's (node 0 not weighted up, ``RTI_WEIGHTS``) by the ``rti`` options.
MPC_WEIGHTS = MPCSettings().cost_weights
RTI_WEIGHTS = MPCSettings(solver="rti").cost_weights
#: Solver options measured: label -> OCPSpec keywords. ``ipopt`` is the MPC's default (the
#: barrier parameter held at 1e-3, ``MPCSettings.barrier``, and the jerk rows);
#: ``ipopt-exact`` drives the barrier to zero; the others plan without jerk rows.
OPTIONS: dict[str, dict[str, Any]] = {
    # The MPC's default: jerk rows at the full limits (MPCSettings.jerk, jerk_margin).
    "ipopt": {
        "solver": "ipopt",
        "options": ipopt_receding(),
        "jerk": True,
        "jerk_scale": MPCSettings().jerk_margin,
    },
    # The previous default barrier (1e-4), for the before/after ratio in the same run.
    "ipopt-b1e-4": {
        "solver": "ipopt",
        "options": ipopt_receding(1e-4),
        "jerk": True,
        "jerk_scale": MPCSettings().jerk_margin,
    },
    "ipopt-nojerk": {"solver": "ipopt", "options": ipopt_receding()},
    "ipopt+jit": {"solver": "ipopt", "options": ipopt_receding(), "jit": True},
    "ipopt-exact": {"solver": "ipopt"},
    "fatrop": {"solver": "fatrop"},
    "fatrop+jit": {"solver": "fatrop", "jit": True},
    "sqp": {"solver": "sqpmethod"},
    "sqp+jit": {"solver": "sqpmethod", "jit": True},
    "rti": {"solver": "sqpmethod", "rti": True},
    "rti+jit": {"solver": "sqpmethod", "rti": True, "jit": True},
    "rti2+jit": {"solver": "sqpmethod", "rti": True, "rti_steps": 2, "jit": True},
}


def commands(platform: Platform, steps: int) -> np.ndarray:
    rows = []
    for name, a, b in SCENARIOS:
        sc = load_scenario(ROOT / "problems" / name)
        _, c = sc.sample(platform.dt)
        rows.append(c[a:b])
    c = np.vstack(rows)
    return c[:steps]


def window(c: np.ndarray, k: int, n: int) -> np.ndarray:
    w = c[k : k + n]
    if len(w) < n:
        w = np.vstack([w, np.repeat(w[-1:], n - len(w), axis=0)])
    return w


def run_icmplan(platform: Platform, cmds: np.ndarray, n: int, kw: dict[str, Any]) -> dict[str, Any]:
    weights = RTI_WEIGHTS if kw.get("rti") else MPC_WEIGHTS
    ocp = OCP(OCPSpec(platform, horizon=n, weights=weights, **kw))
    state = WheelState.at_rest(platform)
    guess = None
    acc = np.zeros(platform.n_wheels)
    ms, its, fails = [], [], 0
    for k in range(len(cmds)):
        res = ocp.solve(state, window(cmds, k, n), guess, steer_accel=acc)
        ms.append(res.solve_ms)
        its.append(res.iterations)
        if not res.success:
            fails += 1
        state = WheelState(res.steer[0], res.steer_rate[0], res.speed[0], res.speed_rate[0])
        acc = res.steer_accel[0]
        guess = ocp.shift(res.guess)
    return {"ms": np.array(ms), "its": np.array(its), "fails": fails, "build_s": ocp.build_s}


def run_dompc(platform: Platform, cmds: np.ndarray, n: int) -> dict[str, Any] | None:
    """The same OCP in do-mpc (discrete model; equalities as two-sided nonlinear bounds)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc
    except ImportError:
        return None
    import casadi as ca

    from icmplan.kinematics import axis_velocities, unscaled_twist

    p = platform
    lim = p.limits
    w, dt, dm = p.n_wheels, p.dt, p.d_max
    wts = MPC_WEIGHTS
    spec = OCPSpec(p, horizon=n)
    model = do_mpc.model.Model("discrete", "SX")
    s = model.set_variable("_x", "s", (w, 1))
    r = model.set_variable("_x", "r", (w, 1))
    v = model.set_variable("_x", "v", (w, 1))
    al = model.set_variable("_u", "alpha", (w, 1))
    be = model.set_variable("_u", "beta", (w, 1))
    rho = model.set_variable("_u", "rho")
    u = model.set_variable("_u", "dir", (3, 1))
    cmd = model.set_variable("_tvp", "cmd", (3, 1))
    nrm = model.set_variable("_tvp", "nrm")
    r_k = r + dt * lim.steer_accel * al
    s_k = s + dt * r_k
    v_k = v + dt * lim.drive_accel * be
    model.set_rhs("s", s_k)
    model.set_rhs("r", r_k)
    model.set_rhs("v", v_k)
    tw = unscaled_twist(u, dm)
    ax, ay = axis_velocities(p, tw)
    par = ax * ca.sin(s_k) - ay * ca.cos(s_k)
    spd = v_k - rho * (ax * ca.cos(s_k) + ay * ca.sin(s_k) + tw[2] * ca.DM(p.offsets))
    stage = (
        wts.track * ca.sumsqr(rho * u - cmd) * nrm
        + wts.steer_accel * ca.sumsqr(al)
        + wts.drive_accel * ca.sumsqr(be)
        + wts.lateral * ca.sumsqr(v_k * r_k) / lim.drive_accel**2
        + wts.steer_rate * ca.sumsqr(r_k) / lim.steer_rate**2
    )
    rr = ca.DM(p.radii * p.comp_factors)
    model.set_expression("stage", stage)
    model.set_expression("par", par)
    model.set_expression("spd", spd)
    model.set_expression("norm", ca.sumsqr(u) - 1.0)
    model.set_expression("motor", v_k + rr * r_k)
    model.set_expression("trans", rho * rho * (u[0] ** 2 + u[1] ** 2))
    model.set_expression("rot", rho * u[2])
    model.setup()
    aux = model.aux
    mpc = do_mpc.controller.MPC(model)
    # The IPOPT options of the default row (the MPC's), so the ratio is the implementation's.
    ipopt = {f"ipopt.{k}": v_ for k, v_ in {**IPOPT_DEFAULTS, **ipopt_receding()}.items()}
    mpc.settings.n_horizon = n
    mpc.settings.t_step = dt
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {**ipopt, "print_time": False}
    mpc.set_objective(lterm=model.aux["stage"], mterm=ca.DM(0))
    mpc.bounds["lower", "_u", "alpha"] = -1.0
    mpc.bounds["upper", "_u", "alpha"] = 1.0
    mpc.bounds["lower", "_u", "beta"] = -1.0
    mpc.bounds["upper", "_u", "beta"] = 1.0
    mpc.bounds["lower", "_x", "r"] = -lim.steer_rate
    mpc.bounds["upper", "_x", "r"] = lim.steer_rate
    mpc.bounds["lower", "_x", "v"] = -lim.drive_speed
    mpc.bounds["upper", "_x", "v"] = lim.drive_speed
    mpc.set_nl_cons("par_hi", aux["par"], ub=0.0)
    mpc.set_nl_cons("par_lo", -aux["par"], ub=0.0)
    mpc.set_nl_cons("spd_hi", aux["spd"], ub=0.0)
    mpc.set_nl_cons("spd_lo", -aux["spd"], ub=0.0)
    mpc.set_nl_cons("norm_hi", aux["norm"], ub=0.0)
    mpc.set_nl_cons("norm_lo", -aux["norm"], ub=0.0)
    mpc.set_nl_cons("motor_hi", aux["motor"], ub=lim.drive_speed)
    mpc.set_nl_cons("motor_lo", -aux["motor"], ub=lim.drive_speed)
    if lim.max_translation is not None:
        mpc.set_nl_cons("trans", aux["trans"], ub=lim.max_translation**2)
    if lim.max_rotation is not None:
        mpc.set_nl_cons("rot_hi", aux["rot"], ub=lim.max_rotation * dm)
        mpc.set_nl_cons("rot_lo", -aux["rot"], ub=lim.max_rotation * dm)
    tvp = mpc.get_tvp_template()
    clock = {"k": 0}
    floor = spec.track_floor * lim.drive_speed

    def tvp_fun(_t: float) -> Any:
        win = window(cmds, clock["k"], n + 1) * np.array([1.0, 1.0, dm])
        for j in range(n + 1):
            tvp["_tvp", j, "cmd"] = win[j]
            tvp["_tvp", j, "nrm"] = 1.0 / (float(win[j] @ win[j]) + floor * floor)
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mpc.setup()
    x0 = np.zeros((3 * w, 1))
    mpc.x0 = x0
    # Seed the unit direction along +x (the wheels' direction at rest), as icmplan does.
    mpc.u0["dir"] = np.array([[1.0], [0.0], [0.0]])
    mpc.set_initial_guess()
    ms, fails = [], 0
    for k in range(len(cmds)):
        clock["k"] = k
        t0 = time.perf_counter()
        u0 = mpc.make_step(x0)
        ms.append((time.perf_counter() - t0) * 1e3)
        if not mpc.solver_stats.get("success", False):
            fails += 1
        s0, r0, v0 = x0[:w], x0[w : 2 * w], x0[2 * w :]
        al0, be0 = u0[:w], u0[w : 2 * w]
        r1 = r0 + dt * lim.steer_accel * al0
        x0 = np.vstack([s0 + dt * r1, r1, v0 + dt * lim.drive_accel * be0])
    return {"ms": np.array(ms), "its": np.array([-1]), "fails": fails, "build_s": 0.0}


def stats(ms: np.ndarray) -> tuple[float, float, float, float]:
    return (
        float(np.median(ms)),
        float(np.percentile(ms, 95)),
        float(np.percentile(ms, 99)),
        float(np.max(ms)),
    )


def closed_loop(solvers: list[str]) -> None:
    """Step time of the MPC controller (default settings, 20 ms budget, no smoothing) in
    closed loop on every bundled command scenario at both limit sets: p99 and max over the
    steps (the deadline: every step within budget + 2 ms), and the fallback share."""
    from icmplan.controllers import make_controller
    from icmplan.runfile import summarize
    from icmplan.sim import simulate

    cob = Platform.care_o_bot_3()
    plats = {"care-o-bot-3": cob, "steering/5": cob.with_limits(cob.limits.scaled_steering(5))}
    files = sorted((ROOT / "problems").glob("*.toml")) + sorted((ROOT / "problems").glob("*.csv"))
    scens = [s for s in map(load_scenario, files) if not s.is_pose_task]
    print(f"\nclosed loop, budget {cob.dt * 1e3:g} ms: step time p99 / max (ms), fallback %")
    worst: dict[str, float] = {}
    for pname, p in plats.items():
        for sc in scens:
            _, cmd = sc.sample(p.dt)
            cells = []
            for solver in solvers:
                ctl = make_controller("mpc", p, solver=solver)
                run = simulate(p, cmd, ctl, initial_steer=sc.initial_steer)
                s = summarize(run)
                worst[solver] = max(worst.get(solver, 0.0), float(s["solve_ms_max"]))
                cells.append(
                    f"{solver} {s['solve_ms_p99']:6.1f} / {s['solve_ms_max']:6.1f}"
                    f" {100 * s['fallback_fraction']:5.1f} %"
                )
            print(f"  {pname:13s} {sc.name:20s} " + "   ".join(cells), flush=True)
    for solver, mx in worst.items():
        print(f"max step time over every scenario and both limit sets, {solver}: {mx:.1f} ms")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 40])
    ap.add_argument("--steps", type=int, default=350, help="control steps per run")
    ap.add_argument("--options", default=",".join(OPTIONS), help="comma-separated labels")
    ap.add_argument("--no-dompc", action="store_true", help="skip the do-mpc reference")
    ap.add_argument("--quick", action="store_true", help="horizon 5, 20 steps, ipopt only")
    ap.add_argument(
        "--acados-python",
        help="python of a venv with comma-deps-acados: add acados' rows (scripts/bench_acados.py)",
    )
    ap.add_argument(
        "--closed-loop",
        default="",
        help="also the MPC controller in closed loop on every bundled scenario at both limit "
        "sets, for these solvers (e.g. ipopt,rti): p99 and max step time",
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.horizons, args.steps, args.options = [5], 20, "ipopt"
    p = Platform.care_o_bot_3()
    cmds = commands(p, args.steps)
    labels = [s for s in args.options.split(",") if s]
    pieces = ", ".join(f"{n}[{a}:{b}]" for n, a, b in SCENARIOS)
    print(f"platform {p.name}, {len(cmds)} steps of {pieces}; times in ms")
    header = (
        f"{'N':>3} {'option':12s} {'p50':>7} {'p95':>7} {'p99':>7} {'max':>7} "
        f"{'it50':>5} {'fail':>5} {'do-mpc/p50':>10} {'do-mpc/p99':>10}"
    )
    print(header)
    for n in args.horizons:
        ref = None if args.no_dompc or args.quick else run_dompc(p, cmds, n)
        rows = []
        for label in labels:
            rows.append((label, run_icmplan(p, cmds, n, OPTIONS[label])))
        if ref is not None:
            rows.append(("do-mpc", ref))
        if args.acados_python or not args.quick:  # acados' rows, same stream (bench_acados.py)
            import bench_acados

            rows += bench_acados.compare(args.acados_python, p, cmds, n)
        for label, r in rows:
            p50, p95, p99, mx = stats(r["ms"])
            if ref is not None:
                r50, _, r99, _ = stats(ref["ms"])
                ratio = f"{r50 / p50:10.1f} {r99 / p99:10.1f}"
            else:
                ratio = f"{'-':>10} {'-':>10}"
            it = f"{np.median(r['its']):5.0f}" if r["its"][0] >= 0 else f"{'-':>5}"
            print(
                f"{n:3d} {label:12s} {p50:7.2f} {p95:7.2f} {p99:7.2f} {mx:7.2f} "
                f"{it} {r['fails']:5d} {ratio}",
                flush=True,
            )
    if args.closed_loop:
        closed_loop([s for s in args.closed_loop.split(",") if s])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
