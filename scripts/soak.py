"""Soak test: memory stays flat over long closed-loop runs (issue 15.4).

Runs controller -> Ruckig smoother -> wheel modules for many control periods without recording
the run (``simulate`` would store every row), cycling through a bundled scenario's commands:
by default 10^6 steps of the PID and 10^5 of the MPC, each with Ruckig smoothing. Prints the
resident set size (RSS, from /proc/self/statm) at every 10 % and exits with status 1 when it
grew by more than ``--max-growth`` MB from the 10 % mark to the end (the first 10 % take the
allocations a run makes once: solver workspaces, caches).

    MPLBACKEND=Agg python scripts/soak.py [--quick] [--pid-steps N] [--mpc-steps N]
                                          [--scenario problems/slalom.toml] [--max-growth MB]

``--quick`` runs 20 000 PID steps and 300 MPC steps (a smoke test, about a minute). Before the
fix the smoother alone grew by 33 bytes a step: 33 MB per 10^6 steps.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from icmplan import Platform
from icmplan.controllers import make_controller
from icmplan.kinematics import clamp_command
from icmplan.scenario import load_scenario
from icmplan.sim import WheelModules
from icmplan.smoothing import RuckigSmoother

ROOT = Path(__file__).resolve().parents[1]


def rss_mb() -> float:
    """Resident set size of this process, MB."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def soak(name: str, platform: Platform, commands: np.ndarray, steps: int) -> tuple[float, float]:
    """Run ``steps`` periods; returns (RSS at 10 %, RSS at the end), MB."""
    ctrl = make_controller(name, platform)
    smoother = RuckigSmoother(platform)
    modules = WheelModules.at_rest(platform)
    state = modules.state()
    ctrl.reset(state)
    smoother.reset(state)
    n = len(commands)
    marks = {max(1, round(steps * k / 10)): k for k in range(1, 11)}
    at10 = 0.0
    t0 = time.perf_counter()
    print(f"{name} + Ruckig, {steps} steps (RSS per 10 %):", flush=True)
    for k in range(1, steps + 1):
        sp = ctrl.step(k * platform.dt, commands[k % n].copy(), state, None)
        sp = smoother.step(sp, state)
        modules.step(sp.steer, sp.speed)
        state = modules.state()
        if k in marks:
            mb = rss_mb()
            if marks[k] == 1:
                at10 = mb
            print(
                f"  {10 * marks[k]:3d} %  step {k:8d}  RSS {mb:8.2f} MB  "
                f"{time.perf_counter() - t0:7.1f} s",
                flush=True,
            )
    end = rss_mb()
    st = smoother.stats
    print(
        f"  growth from 10 %: {end - at10:+.2f} MB; smoother kept {st.step_ms.size} step "
        f"times (mean {st.step_ms_mean:.3f} ms, max {st.step_ms_max:.2f} ms)",
        flush=True,
    )
    return at10, end


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 000 PID and 300 MPC steps")
    ap.add_argument("--pid-steps", type=int, default=None)
    ap.add_argument("--mpc-steps", type=int, default=None)
    ap.add_argument("--scenario", type=Path, default=ROOT / "problems" / "slalom.toml")
    ap.add_argument("--max-growth", type=float, default=4.0, help="MB (default: %(default)s)")
    args = ap.parse_args()
    pid_steps = args.pid_steps if args.pid_steps is not None else (20_000 if args.quick else 10**6)
    mpc_steps = args.mpc_steps if args.mpc_steps is not None else (300 if args.quick else 10**5)
    platform = Platform.care_o_bot_3()
    _, commands = load_scenario(args.scenario).sample(platform.dt)
    commands, _ = clamp_command(platform, commands)
    failed = []
    for name, steps in (("pid", pid_steps), ("mpc", mpc_steps)):
        if steps <= 0:
            continue
        at10, end = soak(name, platform, commands, steps)
        if end - at10 > args.max_growth:
            failed.append(f"{name}: RSS grew by {end - at10:.2f} MB > {args.max_growth:g} MB")
    for msg in failed:
        print(f"FAIL {msg}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
