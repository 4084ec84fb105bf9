"""The README's comparison table: every controller on every bundled command scenario.

Runs each controller through the same saturating wheel modules (no smoothing, so each
controller's own setpoints are judged) at Care-O-bot 3's limits and at a platform whose steering
limits are 5x tighter, and prints a Markdown table of tracking error, limit violations, slip and
fallback fraction, plus the two issue checks (90-degree step time, shuttle steering travel).

    python scripts/results_table.py [--controllers mpc,pid,greedy,cob] [--quick] [--json F]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from icmplan import Platform
from icmplan.controllers import make_controller
from icmplan.controllers.base import Controller
from icmplan.runfile import summarize
from icmplan.scenario import load_scenario
from icmplan.sim import simulate

ROOT = Path(__file__).resolve().parent.parent


def platforms() -> dict[str, Platform]:
    cob = Platform.care_o_bot_3()
    slow = cob.with_limits(cob.limits.scaled_steering(5.0))
    return {"care-o-bot-3": cob, "steering/5": slow}


#: Column label -> (controller, settings). ``mpc`` is the default (IPOPT with its barrier
#: parameter held at 1e-4, 20 ms budget); ``mpc-inf`` is the reference: IPOPT to the exact
#: optimum (barrier driven to zero) with no time budget.
VARIANTS: dict[str, tuple[str, dict[str, object]]] = {
    "mpc-rti": ("mpc", {"solver": "rti"}),
    "mpc-inf": ("mpc", {"budget_ms": 1e9, "barrier": None}),
}


def _make(label: str, p: Platform, budget_ms: float | None = None) -> Controller:
    name, settings = VARIANTS.get(label, (label, {}))
    settings = dict(settings)
    if name == "mpc" and budget_ms is not None and "budget_ms" not in settings:
        settings["budget_ms"] = budget_ms
    return make_controller(name, p, **settings)


def step90_time(
    p: Platform, controller: str, budget_ms: float | None = None
) -> tuple[float, float]:
    """Time to reach a 90-degree translation step within 1 %, and the limits' lower bound.

    Bound: the translation direction, and with it every wheel's steering angle, must turn by
    pi/2, starting and ending at zero steering rate; the time-optimal profile of a double
    integrator under the rate limit r and acceleration limit a takes ``2·sqrt(θ/a)`` when
    ``θ ≤ r²/a``, else ``θ/r + r/a``. The speed can stay constant meanwhile (a pure translation
    whose direction sweeps keeps every wheel parallel), so the drive limits add nothing.
    """
    v = 0.4
    t_step = 1.0
    n = round(5.0 / p.dt)
    k0 = round(t_step / p.dt)
    cmd = np.zeros((n, 3))
    cmd[:k0, 0] = v
    cmd[k0:, 1] = v
    run = simulate(p, cmd, _make(controller, p, budget_ms))
    err = np.linalg.norm(run.twist[:, :2] - cmd[:, :2], axis=1)
    reached = np.nonzero(err[k0:] > 0.01 * v)[0]
    t_reach = (reached[-1] + 1) * p.dt if len(reached) else 0.0
    a, r = p.limits.steer_accel, p.limits.steer_rate
    dist = math.pi / 2
    if dist <= r * r / a:
        t_turn = 2 * math.sqrt(dist / a)
    else:
        t_turn = dist / r + r / a
    return t_reach, t_turn


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--controllers",
        default="mpc,mpc-rti,mpc-inf,pid,greedy,cob",
        help="columns: controller names, or mpc-rti (solver rti) and mpc-inf (no budget)",
    )
    ap.add_argument("--quick", action="store_true", help="two scenarios, Care-O-bot 3 only")
    ap.add_argument("--json", type=Path, help="write all summaries to this file")
    ap.add_argument(
        "--mpc-budget-ms",
        type=float,
        default=None,
        help="MPC time budget per step, ms (default: the control period; 1e9 = unlimited)",
    )
    args = ap.parse_args(argv)
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    files = sorted((ROOT / "problems").glob("*.toml")) + sorted((ROOT / "problems").glob("*.csv"))
    scenarios = [s for s in map(load_scenario, files) if not s.is_pose_task]
    plats = platforms()
    if args.quick:
        scenarios = scenarios[:2]
        plats = {"care-o-bot-3": plats["care-o-bot-3"]}
    results: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for pname, p in plats.items():
        results[pname] = {}
        for scen in scenarios:
            _, cmd = scen.sample(p.dt)
            row = {}
            for c in names:
                t0 = time.perf_counter()
                ctl = _make(c, p, args.mpc_budget_ms)
                run = simulate(p, cmd, ctl, initial_steer=scen.initial_steer)
                s = summarize(run)
                row[c] = {
                    k: float(s[k])
                    for k in (
                        "tracking_rms",
                        "violations",
                        "slip_rms",
                        "slip_max",
                        "fallback_fraction",
                        "steer_travel",
                        "solve_ms_p50",
                        "solve_ms_p99",
                    )
                }
                print(
                    f"{pname:13s} {scen.name:20s} {c:7s} {time.perf_counter() - t0:6.1f} s",
                    file=sys.stderr,
                )
            results[pname][scen.name] = row

    for pname, table in results.items():
        print(
            f"\n**{pname}** (tracking RMS of ‖t* − t*_cmd‖ in m/s / limit violations / RMS slip m/s"
            + (" / MPC fallback" if "mpc" in names else "")
            + ")\n"
        )
        print("| scenario | " + " | ".join(names) + " |")
        print("|---|" + "---|" * len(names))
        for scen_name, row in table.items():
            cells = []
            for c in names:
                m = row[c]
                cell = f"{m['tracking_rms']:.3f} / {int(m['violations'])} / {m['slip_rms']:.0e}"
                if c.startswith("mpc"):
                    cell += f" / {100 * m['fallback_fraction']:.1f} %"
                cells.append(cell)
            print(f"| {scen_name} | " + " | ".join(cells) + " |")

    print("\n90-degree step (0.4 m/s along x, then along y):")
    for pname, p in plats.items():
        for c in names:
            t_reach, bound = step90_time(p, c, args.mpc_budget_ms)
            print(
                f"  {pname:13s} {c:7s} reached in {t_reach:.2f} s; turn bound {bound:.2f} s "
                f"(ratio {t_reach / bound:.2f})"
            )
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
