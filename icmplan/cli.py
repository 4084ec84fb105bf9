"""The ``icmplan`` command line (SPEC §6).

Exit status 0 on success, 2 on bad input with a one-line message naming the file, line or key.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from icmplan.errors import InputError

__all__ = ["main"]

#: SPEC §6 names first, then the further baselines (Care-O-bot 3's own, the FRC greedy generator).
CONTROLLERS = ("mpc", "pid", "cartesian", "spherical", "raw", "cob", "greedy")


class Progress:
    """A progress bar on stderr (tqdm: done, rate, ETA), drawn only on a terminal and only
    once the job has taken ``delay`` s. Call it with ``(k, n)``: k of n steps done."""

    def __init__(self, label: str, delay: float = 1.5, stream: Any = None) -> None:
        from tqdm import tqdm

        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.bar = tqdm(
            desc=label,
            total=None,
            file=self.stream,
            delay=delay,
            disable=not self.enabled,
            leave=True,
            dynamic_ncols=True,
            mininterval=0.1,
        )

    def __call__(self, k: int, n: int) -> None:
        if not self.enabled:
            return
        if self.bar.total != n:
            self.bar.total = n
        self.bar.update(k - self.bar.n)

    def close(self) -> None:
        self.bar.close()


def _add_platform(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--platform",
        default="care-o-bot-3",
        help="preset name (care-o-bot-3) or a platform TOML file (default: %(default)s)",
    )


def _add_mpc_solver(p: argparse.ArgumentParser) -> None:
    from icmplan.controllers.mpc import SOLVERS

    p.add_argument(
        "--mpc-solver",
        choices=SOLVERS,
        default="ipopt",
        help="the MPC's solver (default: ipopt; rti = one SQP step per period, the fastest)",
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="icmplan",
        description="Wheel coordination on the spherical ICM: simulate, plan, compare, benchmark.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="closed-loop simulation of one controller on a scenario")
    sim.add_argument("scenario", help="problems/*.toml or a CSV file with header t,vx,vy,omega")
    sim.add_argument("--controller", choices=CONTROLLERS, default="mpc")
    _add_platform(sim)
    sim.add_argument(
        "--smooth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Ruckig jerk-limited smoothing of the wheel setpoints (default: on)",
    )
    sim.add_argument("--out", type=Path, help="run file to write (.npz)")
    sim.add_argument("--json", type=Path, help="summary to write (.json)")
    sim.add_argument(
        "--reference", type=Path, help="a plan (.npz from 'icmplan plan') for the MPC to follow"
    )
    _add_mpc_solver(sim)
    sim.set_defaults(func=_cmd_sim)

    cmp_ = sub.add_parser(
        "compare", help="run several controllers on one scenario: runs, table, figures"
    )
    cmp_.add_argument("scenario", help="problems/*.toml or a CSV file with header t,vx,vy,omega")
    cmp_.add_argument(
        "--controllers",
        default="raw,cartesian,spherical,pid,mpc",
        help="comma-separated controller names (default: %(default)s; also cob, greedy)",
    )
    _add_platform(cmp_)
    _add_mpc_solver(cmp_)
    cmp_.add_argument(
        "--smooth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Ruckig jerk-limited smoothing of the wheel setpoints (default: on)",
    )
    cmp_.add_argument(
        "--out", type=Path, default=None, help="output directory (default: out/<scenario name>)"
    )
    cmp_.set_defaults(func=_cmd_compare)

    plan = sub.add_parser(
        "plan", help="offline plan: a whole command profile, or minimum time pose to pose"
    )
    plan.add_argument("scenario", help="problems/*.toml ([commands] or [poses]) or a CSV file")
    _add_platform(plan)
    plan.add_argument("--out", type=Path, help="plan run file to write (.npz)")
    plan.add_argument("--json", type=Path, help="summary to write (.json)")
    plan.add_argument(
        "--figures", type=Path, help="directory for the figures (path, steering, drive)"
    )
    plan.set_defaults(func=_cmd_plan)

    sweep = sub.add_parser(
        "sweep",
        help="many simulations from one sweep file, on local processes or a Dask cluster",
    )
    sweep.add_argument("sweep", type=Path, help="sweep file (problems/sweeps/*.toml)")
    sweep.add_argument("--out", type=Path, required=True, help="output directory")
    sweep.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="worker processes (default: the CPU count; 0 = in this process, for debugging)",
    )
    where = sweep.add_mutually_exclusive_group()
    where.add_argument(
        "--dask",
        choices=("local",),
        default=None,
        help="run on a Dask LocalCluster of --jobs workers (needs the 'dask' extra)",
    )
    where.add_argument(
        "--scheduler", default=None, help="run on the Dask cluster at tcp://HOST:PORT"
    )
    sweep.add_argument(
        "--force", action="store_true", help="redo every cell (default: reuse finished ones)"
    )
    sweep.add_argument(
        "--cell-timeout", type=float, default=None, help="wall-time limit of one cell, s"
    )
    sweep.add_argument(
        "--figures",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write the heatmaps and the tracking-vs-slip scatter (default: on)",
    )
    sweep.set_defaults(func=_cmd_sweep)

    bench = sub.add_parser("bench", help="closed-loop per-step solve time of the MPC")
    bench.add_argument(
        "--horizon", type=int, nargs="+", default=[10, 20, 40], help="horizons (default: 10 20 40)"
    )
    bench.add_argument(
        "--solver",
        nargs="+",
        default=["ipopt"],
        choices=("ipopt", "fatrop", "sqpmethod", "rti"),
        help="NLP solvers (default: ipopt; rti = one SQP step per period, the fastest)",
    )
    bench.add_argument("--jit", action="store_true", help="compile the NLP functions (needs gcc)")
    bench.add_argument(
        "--scenario", default=None, help="scenario file (default: the bundled slalom)"
    )
    bench.add_argument("--steps", type=int, default=250, help="control steps per variant")
    _add_platform(bench)
    bench.set_defaults(func=_cmd_bench)
    return parser


def _cmd_plan(args: argparse.Namespace) -> int:
    from icmplan.planner import plan
    from icmplan.platform import load_platform
    from icmplan.runfile import check_writable, format_summary, write_summary_json
    from icmplan.scenario import load_scenario

    platform = load_platform(args.platform)
    scenario = load_scenario(args.scenario)
    for path in (args.out, args.json):
        if path is not None:
            check_writable(path)
    figure_paths = []
    if args.figures is not None:
        try:
            args.figures.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--figures: cannot create {args.figures} ({exc.strerror})") from None
        figure_paths = [args.figures / f"plan_{n}.png" for n in ("path", "steering", "drive")]
        for path in figure_paths:
            check_writable(path)
    progress = Progress(f"plan {scenario.name} (solves)", delay=0.0)
    try:
        result = plan(platform, scenario, progress=progress)
    finally:
        progress.close()
    summary = result.summary()
    if args.json is not None:
        write_summary_json(summary, args.json)
    if result.run is None:
        print(f"icmplan: no plan: {result.message}", file=sys.stderr)
        return 1
    if args.out is not None:
        result.run.save(args.out)
    if figure_paths:
        from icmplan import plots

        figs = (
            plots.path_figure([result.run], ["plan"], title=f"{scenario.name}: plan"),
            plots.steering_figure([result.run], platform, ["plan"]),
            plots.drive_figure([result.run], platform, ["plan"]),
        )
        for fig, path in zip(figs, figure_paths, strict=True):
            plots.save(fig, path)
    print(format_summary([("plan", summary)]))
    extra = f", baseline {result.baseline_duration:.3f} s" if result.baseline_duration else ""
    print(
        f"plan: {result.status} ({result.message}); duration {result.duration:.3f} s{extra}; "
        f"{result.solves} solves, {result.iterations} iterations, {result.solve_time:.2f} s"
    )
    return 0 if result.success else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from icmplan.bench import bench_mpc, format_bench
    from icmplan.platform import load_platform
    from icmplan.scenario import load_scenario

    platform = load_platform(args.platform)
    path = args.scenario
    if path is None:  # the bundled slalom: in the working directory, else beside the package
        path = Path("problems") / "slalom.toml"
        if not path.is_file():
            path = Path(__file__).resolve().parent.parent / "problems" / "slalom.toml"
    scenario = load_scenario(path)
    if scenario.is_pose_task:
        raise InputError(f"{path}: bench needs a command scenario, not a [poses] task")
    if args.steps < 1 or any(h < 1 for h in args.horizon):
        raise InputError("--steps and --horizon must be positive")
    rows = bench_mpc(
        platform,
        scenario,
        horizons=args.horizon,
        solvers=args.solver,
        steps=args.steps,
        jit=args.jit,
        progress=lambda label: Progress(f"bench {label}"),
    )
    print(f"scenario: {scenario.name}, platform: {platform.name}")
    print(format_bench(rows, budget_ms=1000.0 * platform.dt))
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from icmplan.platform import load_platform
    from icmplan.report import run_compare
    from icmplan.scenario import load_scenario

    platform = load_platform(args.platform)
    scenario = load_scenario(args.scenario)
    out = args.out if args.out is not None else Path("out") / scenario.name
    bars: list[Progress] = []

    def progress(name: str) -> Progress:
        bar = Progress(f"compare {scenario.name} [{name}]")
        bars.append(bar)
        return bar

    result = run_compare(
        platform,
        scenario,
        args.controllers,
        out,
        smooth=args.smooth,
        progress=progress,
        settings={"mpc": {"solver": args.mpc_solver}},
    )
    print(result.table)
    print(f"written to {out}/")
    if result.failures:
        print(f"icmplan: {result.message}", file=sys.stderr)
        return 1
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    import numpy as np

    from icmplan.controllers import make_controller
    from icmplan.platform import load_platform
    from icmplan.runfile import check_writable, format_summary, summarize, write_summary_json
    from icmplan.scenario import load_scenario
    from icmplan.sim import simulate

    platform = load_platform(args.platform)
    scenario = load_scenario(args.scenario)
    plan = None
    if args.reference is not None:
        from icmplan.runfile import load_run

        if args.controller != "mpc":
            raise InputError("--reference: only the mpc controller follows a plan")
        plan = load_run(args.reference)
    elif scenario.is_pose_task:
        raise InputError(
            f"{args.scenario}: a [poses] task has no commands to simulate; "
            "plan it with 'icmplan plan' and run the plan with 'icmplan sim --reference'"
        )
    for path in (args.out, args.json):
        if path is not None:
            check_writable(path)
    initial_steer = scenario.initial_steer
    preview = None
    if plan is not None:  # the plan's twist is the command, previewed; start where it starts
        commands = np.asarray(plan.twist)
        preview = commands
        initial_steer = tuple(float(a) for a in plan.initial_steer)
    else:
        _, commands = scenario.sample(platform.dt)
    kw = {"solver": args.mpc_solver} if args.controller == "mpc" else {}
    controller = make_controller(args.controller, platform, **kw)
    smoother = None
    if args.smooth:
        from icmplan.smoothing import RuckigSmoother

        smoother = RuckigSmoother(platform)
    progress = Progress(f"sim {scenario.name} [{args.controller}]")
    try:
        run = simulate(
            platform,
            commands,
            controller,
            initial_steer=initial_steer,
            smoother=smoother,
            scenario=scenario.name,
            preview=preview,
            progress=progress,
        )
    finally:
        progress.close()
    summary = summarize(run)
    if args.out is not None:
        run.save(args.out)
    if args.json is not None:
        write_summary_json(summary, args.json)
    print(format_summary([(args.controller, summary)]))
    if plan is not None:
        gap = np.asarray(run.pose[-1]) - np.asarray(plan.pose[-1])
        print(
            f"final pose vs plan: {1e3 * float(np.hypot(gap[0], gap[1])):.2f} mm, "
            f"{1e3 * abs(float(gap[2])):.2f} mrad"
        )
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from icmplan.sweep import load_sweep, run_sweep
    from icmplan.sweep.tables import PARQUET_HINT

    sweep = load_sweep(args.sweep)
    if args.dask is not None or args.scheduler is not None:
        executor = "dask"
    else:
        executor = "inline" if args.jobs == 0 else "process"
    jobs = None if args.jobs == 0 else args.jobs
    bar = _SweepBar(f"sweep {sweep.name}", len(sweep.cells))
    try:
        result = run_sweep(
            sweep,
            args.out,
            executor=executor,  # type: ignore[arg-type]
            jobs=jobs,
            scheduler=args.scheduler or args.dask,
            force=args.force,
            cell_timeout=args.cell_timeout,
            on_cell=bar,
            figures=args.figures,
        )
    finally:
        bar.close()
    if (args.out / "results.md").is_file() and not result.interrupted:
        print((args.out / "results.md").read_text(encoding="utf-8"))
    if sweep.skipped:
        print(f"skipped {len(sweep.skipped)} [poses] tasks: {', '.join(sweep.skipped)}")
    if result.rows and "results.parquet" not in result.files:
        print(f"icmplan: results.parquet not written: {PARQUET_HINT}", file=sys.stderr)
    print(f"{result.message}; results in {args.out}/")
    if result.interrupted:
        print("icmplan: interrupted", file=sys.stderr)
        return 130
    if result.failed:
        print(f"icmplan: {result.failed} of {result.total} cells failed", file=sys.stderr)
        return 1
    return 0


class _SweepBar:
    """tqdm bar of a sweep: cells done, failed, ETA; on a terminal, after 1.5 s."""

    def __init__(self, label: str, total: int) -> None:
        from tqdm import tqdm

        self.failed = 0
        self.bar = tqdm(
            desc=label,
            total=total,
            unit="cell",
            delay=1.5,
            disable=not sys.stderr.isatty(),
            dynamic_ncols=True,
        )

    def __call__(self, row: dict[str, Any], reused: bool) -> None:
        if row.get("status") != "ok":
            self.failed += 1
            self.bar.set_postfix(failed=self.failed, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``icmplan`` command."""
    parser = _parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except InputError as exc:
        print(f"icmplan: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("icmplan: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
