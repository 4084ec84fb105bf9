"""Closed-loop solve-time benchmark of the MPC (``icmplan bench``).

Runs the MPC in the simulator on a scenario for each solver and horizon and reports the per-step
controller time (median, p95, p99, max) and the fallback fraction, with the ratio of each
median to IPOPT's at the same horizon. Numbers from a shared machine are noisy: compare the
variants of one run with each other. ``scripts/bench_mpc.py`` adds the do-mpc reference.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from icmplan.platform import Platform
from icmplan.scenario import Scenario

__all__ = ["BenchRow", "bench_mpc", "format_bench"]


@dataclass(frozen=True)
class BenchRow:
    """Per-step controller time of one (solver, horizon) variant, ms."""

    solver: str
    horizon: int
    jit: bool
    steps: int
    median: float
    p95: float
    p99: float
    max: float
    fallback_fraction: float


def bench_mpc(
    platform: Platform,
    scenario: Scenario,
    *,
    horizons: Sequence[int] = (10, 20, 40),
    solvers: Sequence[str] = ("ipopt",),
    steps: int | None = None,
    jit: bool = False,
    progress: Callable[[str], Any] | None = None,
) -> list[BenchRow]:
    """Run the MPC closed loop for every (solver, horizon); ``steps`` caps the scenario length."""
    from icmplan.controllers import make_controller
    from icmplan.sim import simulate

    _, commands = scenario.sample(platform.dt)
    if steps is not None:
        commands = commands[:steps]
    rows = []
    for solver in solvers:
        for horizon in horizons:
            ctl = make_controller("mpc", platform, horizon=int(horizon), solver=solver, jit=jit)
            cb = progress(f"{solver} N={horizon}") if progress is not None else None
            run = simulate(
                platform,
                commands,
                ctl,
                initial_steer=scenario.initial_steer,
                scenario=scenario.name,
                progress=cb,
            )
            if cb is not None and hasattr(cb, "close"):
                cb.close()
            ms = np.asarray(run.solve_ms)
            rows.append(
                BenchRow(
                    solver=solver,
                    horizon=int(horizon),
                    jit=jit,
                    steps=len(ms),
                    median=float(np.median(ms)),
                    p95=float(np.percentile(ms, 95)),
                    p99=float(np.percentile(ms, 99)),
                    max=float(np.max(ms)),
                    fallback_fraction=float(np.mean(np.asarray(run.mode) == 1)),
                )
            )
    return rows


def format_bench(rows: Sequence[BenchRow], budget_ms: float) -> str:
    """A text table; ``vs ipopt`` is the median's ratio to IPOPT's at the same horizon."""
    ref = {r.horizon: r.median for r in rows if r.solver == "ipopt"}
    head = (
        f"{'solver':10s} {'N':>4s} {'steps':>6s} {'median':>8s} {'p95':>8s} {'p99':>8s} "
        f"{'max':>8s} {'fallback':>9s} {'vs ipopt':>9s}"
    )
    lines = [f"per-step MPC time, ms (budget {budget_ms:g} ms)", head, "-" * len(head)]
    for r in rows:
        ratio = f"{r.median / ref[r.horizon]:.2f}" if r.horizon in ref else "-"
        name = r.solver + (" jit" if r.jit else "")
        lines.append(
            f"{name:10s} {r.horizon:4d} {r.steps:6d} {r.median:8.2f} {r.p95:8.2f} {r.p99:8.2f} "
            f"{r.max:8.2f} {100 * r.fallback_fraction:8.1f}% {ratio:>9s}"
        )
    return "\n".join(lines)
