"""The README's comparison table: a thin wrapper over ``icmplan sweep problems/sweeps/readme.toml``.

Runs every controller of the sweep file (``mpc``, ``mpc-rti``, ``mpc-inf``, ``pid``, ``greedy``,
``cob``) on every bundled command scenario at Care-O-bot 3's limits and at 5x tighter steering,
each controller's own setpoints (no smoothing) through the saturating wheel modules, on local
processes, and prints the Markdown tables of tracking error, limit violations, slip and fallback
share, plus the 90-degree step check (time to reach the step against the limits' bound).

    python scripts/results_table.py [--controllers mpc,pid,greedy,cob] [--quick] [--json F]
                                    [--jobs N] [--out DIR] [--mpc-budget-ms MS]

Equivalent, without the step check: ``icmplan sweep problems/sweeps/readme.toml --out DIR``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from icmplan import Platform
from icmplan.controllers import make_controller
from icmplan.errors import InputError
from icmplan.sim import simulate
from icmplan.sweep import Sweep, run_sweep, sweep_from_dict
from icmplan.sweep.tables import markdown

ROOT = Path(__file__).resolve().parent.parent
SWEEP = ROOT / "problems" / "sweeps" / "readme.toml"


def _label(entry: Any) -> str:
    return entry if isinstance(entry, str) else str(entry.get("label", entry.get("name")))


def build_sweep(labels: list[str] | None, quick: bool, budget_ms: float | None) -> Sweep:
    """readme.toml with its controllers cut to ``labels`` (in that order), and for ``quick``
    its first two scenarios at Care-O-bot 3's limits only."""
    data = tomllib.loads(SWEEP.read_text(encoding="utf-8"))
    by_label = {_label(c): c for c in data["controllers"]}
    if labels is not None:
        unknown = [c for c in labels if c not in by_label]
        if unknown:
            raise InputError(
                f"--controllers: unknown '{unknown[0]}' (known: {', '.join(by_label)})"
            )
        data["controllers"] = [by_label[c] for c in labels]
    if budget_ms is not None:
        entries = []
        for c in data["controllers"]:
            entry = {"name": c} if isinstance(c, str) else dict(c)
            if entry["name"] == "mpc":
                entry.setdefault("budget_ms", budget_ms)
            entries.append(entry)
        data["controllers"] = entries
    sweep = sweep_from_dict(data, base=SWEEP.parent, where=str(SWEEP), default_name="readme")
    if quick:
        names = list(dict.fromkeys(c.scenario.name for c in sweep.cells))[:2]
        cells = tuple(
            c for c in sweep.cells if c.scenario.name in names and c.platform.name == "care-o-bot-3"
        )
        sweep = replace(sweep, cells=cells)
    return sweep


def step90_time(p: Platform, name: str, settings: dict[str, Any]) -> tuple[float, float]:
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
    run = simulate(p, cmd, make_controller(name, p, **settings))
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
        default=None,
        help="columns: labels of problems/sweeps/readme.toml (default: all of them)",
    )
    ap.add_argument("--quick", action="store_true", help="two scenarios, Care-O-bot 3 only")
    ap.add_argument("--json", type=Path, help="write all summaries to this file")
    ap.add_argument(
        "--mpc-budget-ms",
        type=float,
        default=None,
        help="MPC time budget per step, ms (default: the control period; 1e9 = unlimited)",
    )
    ap.add_argument("--jobs", type=int, default=None, help="worker processes (default: CPUs)")
    ap.add_argument("--out", type=Path, default=None, help="keep the sweep's results here")
    args = ap.parse_args(argv)
    labels = None
    if args.controllers is not None:
        labels = [c.strip() for c in args.controllers.split(",") if c.strip()]
    try:
        sweep = build_sweep(labels, args.quick, args.mpc_budget_ms)
    except InputError as exc:
        print(f"results_table: error: {exc}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="results_table.") as tmp:
        out = args.out if args.out is not None else Path(tmp)
        result = run_sweep(sweep, out, jobs=args.jobs, figures=args.out is not None)
    print(result.message, file=sys.stderr)
    print(markdown(result.rows))

    print("90-degree step (0.4 m/s along x, then along y):")
    seen: set[tuple[str, str]] = set()
    for cell in sweep.cells:
        key = (cell.platform.name, cell.controller)
        if key in seen:
            continue
        seen.add(key)
        t_reach, bound = step90_time(cell.platform, cell.controller_name, cell.settings)
        print(
            f"  {key[0]:13s} {key[1]:7s} reached in {t_reach:.2f} s; turn bound {bound:.2f} s "
            f"(ratio {t_reach / bound:.2f})"
        )
    if args.json is not None:
        doc: dict[str, dict[str, dict[str, Any]]] = {}
        for row in result.rows:
            doc.setdefault(row["platform"], {}).setdefault(row["scenario"], {})[
                row["controller"]
            ] = row
        args.json.write_text(json.dumps(doc, indent=1, default=str))
    return 0 if result.success else 1


if __name__ == "__main__":
    sys.exit(main())
