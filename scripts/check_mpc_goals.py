"""The MPC's goals (issue 11), measured on every bundled command scenario at both limit sets.

Sections (``--sections``, comma-separated; default all):

* ``default``: the default pipeline (no preview, Ruckig smoothing on): violations of rate,
  acceleration and jerk limits, slip RMS, fallback, the share of steps where Ruckig moved the
  MPC's setpoint by more than 1e-9, max step time; and the tracking ratio smoothing on / off.
* ``greedy``: without smoothing, the MPC without its jerk rows (``jerk=False``; the limits'
  jerk lines do not bind either side) against ``greedy``, without and with preview; next to
  them :func:`icmplan.bounds.tracking_lower_bound`, the least tracking error any controller
  whose wheels never slip can reach from rest within the steering limits, future known or
  not. Where it exceeds greedy's error, "no worse than greedy" is out of reach for every
  coordinated controller (greedy gets there by letting its wheels slip).
* ``step90``: problems/step90.toml without preview: settling time against the time-optimal
  rest-to-rest steering move of pi/2 (with jerk: Ruckig's time-optimal 1-DoF profile).

Timing-dependent figures (fallback, step time) depend on the machine's load: ``--budget-ms
1e9`` gives the unlimited-budget figures. ``--control-rate HZ`` runs both limit sets at another
control rate (the budget is the period: 10 ms at 100 Hz).

    python scripts/check_mpc_goals.py [--sections default,greedy,step90] [--scenarios a,b]
        [--limits care-o-bot-3,steering/5] [--budget-ms B] [--control-rate HZ]
        [--mpc key=value ...]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from icmplan import Platform
from icmplan.bounds import tracking_lower_bound
from icmplan.controllers import make_controller
from icmplan.controllers.mpc import MPCSettings
from icmplan.errors import InputError
from icmplan.runfile import Run, summarize
from icmplan.scenario import Scenario, load_scenario
from icmplan.sim import simulate

ROOT = Path(__file__).resolve().parent.parent
CHANGE_TOL = 1e-9
RATIO_FLOOR = 1e-4
JERK_RTOL = 1e-6


def platforms(control_rate: float | None = None) -> dict[str, Platform]:
    """Care-O-bot 3 and the same with 5x slower steering, at the preset's control rate (50 Hz)
    or at ``control_rate``, Hz."""
    cob = Platform.care_o_bot_3()
    if control_rate is not None:
        cob = Platform(cob.name, cob.wheels, cob.limits, cob.d_max, control_rate)
    return {"care-o-bot-3": cob, "steering/5": cob.with_limits(cob.limits.scaled_steering(5.0))}


def scenarios() -> list[Scenario]:
    files = sorted((ROOT / "problems").glob("*.toml")) + sorted((ROOT / "problems").glob("*.csv"))
    return [s for s in map(load_scenario, files) if not s.is_pose_task]


def jerk_violations(run: Run, p: Platform) -> int:
    """Rows whose steering or drive jerk (backward differences of the recorded
    accelerations, from rest) exceeds its limit."""
    dt = p.dt
    z = np.zeros((1, p.n_wheels))
    js = np.abs(np.diff(np.vstack([z, run.steer_accel]), axis=0)) / dt
    jd = np.abs(np.diff(np.vstack([z, run.wheel_accel]), axis=0)) / dt
    bad = np.any(js > p.limits.steer_jerk * (1 + JERK_RTOL), axis=1) | np.any(
        jd > p.limits.drive_jerk * (1 + JERK_RTOL), axis=1
    )
    return int(np.count_nonzero(bad))


def changed_share(run: Run) -> float:
    """Share of steps where the smoother moved the controller's setpoint by > 1e-9."""
    if run.ctrl_steer is None or run.ctrl_speed is None:
        return math.nan
    d = np.maximum(
        np.max(np.abs(run.ctrl_steer - run.steer), axis=1),
        np.max(np.abs(run.ctrl_speed - run.wheel_speed), axis=1),
    )
    return float(np.mean(d > CHANGE_TOL))


def run_one(
    p: Platform,
    scen: Scenario,
    name: str,
    settings: dict[str, Any],
    *,
    smooth: bool,
    preview: bool,
) -> dict[str, Any]:
    _, cmd = scen.sample(p.dt)
    ctl = make_controller(name, p, **settings)
    smoother = None
    if smooth:
        from icmplan.smoothing import RuckigSmoother

        smoother = RuckigSmoother(p)
    run = simulate(
        p,
        cmd,
        ctl,
        initial_steer=scen.initial_steer,
        smoother=smoother,
        preview=True if preview else None,
    )
    s = summarize(run)
    return {
        "tracking": float(s["tracking_rms"]),
        "violations": int(s["violations"]),
        "jerk_violations": jerk_violations(run, p),
        "slip_rms": float(s["slip_rms"]),
        "fallback": float(s["fallback_fraction"]),
        "ms_p99": float(s["solve_ms_p99"]),
        "ms_max": float(s["solve_ms_max"]),
        "changed": changed_share(run),
        "_run": run,
    }


def jerk_bound(dist: float, vmax: float, amax: float, jmax: float) -> float:
    """Time-optimal rest-to-rest move over ``dist`` with |v|, |a|, |j| bounded: Ruckig's
    1-DoF profile (exact; without the jerk bound it is the double integrator's)."""
    import ruckig

    inp = ruckig.InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [dist]
    inp.current_velocity = inp.current_acceleration = [0.0]
    inp.target_velocity = inp.target_acceleration = [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [vmax], [amax], [jmax]
    traj = ruckig.Trajectory(1)
    ruckig.Ruckig(1).calculate(inp, traj)
    return float(traj.duration)


def settle_time(run: Run, cmd: np.ndarray, k0: int, tol: float) -> float:
    err = np.linalg.norm(run.twist[:, :2] - cmd[:, :2], axis=1)
    late = np.flatnonzero(err[k0:] > tol)
    return (late.max() + 1) * run.dt if len(late) else 0.0


def parse_kv(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items:
        k, v = it.split("=", 1)
        out[k] = json.loads(v)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default="default,greedy,step90")
    ap.add_argument("--scenarios", default="", help="names (default: all bundled)")
    ap.add_argument("--limits", default="care-o-bot-3,steering/5")
    ap.add_argument("--budget-ms", type=float, default=None)
    ap.add_argument("--control-rate", type=float, default=None, help="Hz (default: the preset's)")
    ap.add_argument("--mpc", nargs="*", default=[], help="extra MPC settings key=JSON")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    secs = set(args.sections.split(","))
    extra = parse_kv(args.mpc)
    if args.budget_ms is not None:
        extra["budget_ms"] = args.budget_ms
    try:
        every = platforms(args.control_rate)
    except InputError as exc:  # e.g. a non-positive --control-rate
        print(f"error: --control-rate: {exc}", file=sys.stderr)
        return 2
    plats = {k: v for k, v in every.items() if k in args.limits.split(",")}
    scens = scenarios()
    if args.scenarios:
        keep = set(args.scenarios.split(","))
        scens = [s for s in scens if s.name in keep]
    rate = next(iter(plats.values())).control_rate if plats else float("nan")
    print(f"load: {os.getloadavg()}; {rate:g} Hz; MPC settings over the defaults: {extra}")
    out: dict[str, Any] = {}
    for pname, p in plats.items():
        if "default" in secs:
            print(f"\n## {pname}: default pipeline (no preview, smoothing on) vs smoothing off")
            print(
                "scenario              track  trk/off viol jerk  slip_rms  fallback "
                "ruckig_moved p99_ms max_ms"
            )
            for sc in scens:
                a = run_one(p, sc, "mpc", extra, smooth=True, preview=False)
                b = run_one(p, sc, "mpc", extra, smooth=False, preview=False)
                ratio = a["tracking"] / max(b["tracking"], 1e-12)
                print(
                    f"{sc.name:20s} {a['tracking']:.4f} {ratio:7.2f} {a['violations']:4d} "
                    f"{a['jerk_violations']:4d} {a['slip_rms']:9.1e} {100 * a['fallback']:6.1f} % "
                    f"{100 * a['changed']:9.1f} % {a['ms_p99']:6.1f} {a['ms_max']:6.1f}"
                )
                out[f"{pname}/default/{sc.name}"] = {k: v for k, v in a.items() if k[0] != "_"}
                out[f"{pname}/nosmooth/{sc.name}"] = {k: v for k, v in b.items() if k[0] != "_"}
        if "greedy" in secs:
            print(f"\n## {pname}: no smoothing, MPC without jerk rows vs greedy")
            print(
                "scenario              greedy(viol) bound  ratio  mpc(viol)  ratio  "
                "| preview(viol) ratio"
            )
            wins = [0, 0]
            worst = [0.0, 0.0]
            out_of_reach = []
            for sc in scens:
                g = run_one(p, sc, "greedy", {}, smooth=False, preview=False)
                _, cmd = sc.sample(p.dt)
                bound, _ = tracking_lower_bound(p, cmd, sc.initial_steer)
                rb = (bound + RATIO_FLOOR) / (g["tracking"] + RATIO_FLOOR)
                if rb > 1.0:
                    out_of_reach.append(f"{sc.name} {rb:.2f}x")
                m = run_one(p, sc, "mpc", {**extra, "jerk": False}, smooth=False, preview=False)
                mp = run_one(
                    p,
                    sc,
                    "mpc",
                    {**extra, "jerk": False, "preview": True},
                    smooth=False,
                    preview=True,
                )
                # ratios over a floor of 0.1 mm/s (greedy tracks a feasible command exactly)
                r0 = (m["tracking"] + RATIO_FLOOR) / (g["tracking"] + RATIO_FLOOR)
                r1 = (mp["tracking"] + RATIO_FLOOR) / (g["tracking"] + RATIO_FLOOR)
                wins[0] += r0 <= 1.0
                wins[1] += r1 <= 1.0
                worst = [max(worst[0], r0), max(worst[1], r1)]
                print(
                    f"{sc.name:20s} {g['tracking']:.4f}({g['violations']:3d}) "
                    f"{bound:.4f} {rb:5.2f}  {m['tracking']:.4f}({m['violations']:3d}) "
                    f"{r0:5.2f}  | {mp['tracking']:.4f}({mp['violations']:3d}) {r1:5.2f}"
                    f"  fb {100 * m['fallback']:.1f}/{100 * mp['fallback']:.1f} %"
                )
                out[f"{pname}/greedy/{sc.name}"] = {
                    "greedy": g["tracking"],
                    "bound": bound,
                    "mpc": m["tracking"],
                    "mpc_preview": mp["tracking"],
                }
            n = len(scens)
            print(
                f"no worse than greedy: {wins[0]}/{n} without preview (worst {worst[0]:.2f}x), "
                f"{wins[1]}/{n} with preview (worst {worst[1]:.2f}x)"
            )
            print(
                "out of reach of any coordinated controller (bound > greedy): "
                + (", ".join(out_of_reach) if out_of_reach else "none")
            )
        if "step90" in secs:
            sc = load_scenario(ROOT / "problems" / "step90.toml")
            _, cmd = sc.sample(p.dt)
            k0 = int(np.flatnonzero(np.any(np.diff(cmd, axis=0) != 0, axis=1))[-1]) + 1
            lim = p.limits
            dist = math.pi / 2
            b_acc = jerk_bound(dist, lim.steer_rate, lim.steer_accel, 1e12)
            b_jerk = jerk_bound(dist, lim.steer_rate, lim.steer_accel, lim.steer_jerk)
            v = float(np.linalg.norm(cmd[-1, :2]))
            print(f"\n## {pname}: 90-degree step without preview (settled = within 1 % of {v})")
            print(f"bound: rate+accel {b_acc:.3f} s, with jerk {b_jerk:.3f} s (Ruckig 1-DoF)")
            for label, settings, smooth in (
                ("default, smoothed", {}, True),
                ("default, unsmoothed", {}, False),
                ("no jerk rows, unsmoothed", {"jerk": False}, False),
            ):
                r = run_one(p, sc, "mpc", {**extra, **settings}, smooth=smooth, preview=False)
                t = settle_time(r["_run"], cmd, k0, 0.01 * v)
                jerk = bool({**extra, **settings}.get("jerk", MPCSettings().jerk))
                # smoothed runs are jerk-limited by Ruckig whatever the MPC plans
                bound = b_jerk if (jerk or smooth) else b_acc
                print(f"  {label:26s} settles in {t:.3f} s = {t / bound:.2f}x its bound")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1, default=float))
    print(f"\nload at the end: {os.getloadavg()}  ({time.strftime('%H:%M:%S')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
