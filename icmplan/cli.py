"""The ``icmplan`` command line (SPEC §6).

Exit status 0 on success, 2 on bad input with a one-line message naming the file, line or key.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from icmplan.errors import InputError, handle_interrupts, pending_interrupt

__all__ = ["main"]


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


def _check_paths(inputs: dict[str, Any], outputs: dict[str, Any]) -> None:
    """InputError when an output path is an input or another output (SPEC §8): writing it
    would destroy the input, or the one written first."""
    seen: dict[str, str] = {}

    def key(p: Any) -> str:
        return os.path.normcase(os.path.realpath(os.fspath(p)))

    for flag, p in inputs.items():
        if p is not None and Path(p).exists():
            seen[key(p)] = flag
    for flag, p in outputs.items():
        if p is None:
            continue
        k = key(p)
        if k in seen:
            raise InputError(f"{flag} {p}: is also {seen[k]}; choose another path")
        seen[k] = flag


def _add_platform(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--platform",
        default="care-o-bot-3",
        help="preset name (care-o-bot-3, care-o-bot-4), a platform TOML file or a robot "
        "description (.urdf, .xacro) (default: %(default)s)",
    )
    p.add_argument(
        "--base-link",
        default=None,
        help="base frame of a .urdf/.xacro platform (default: base_footprint, base_link or root)",
    )


def _add_bag(p: argparse.ArgumentParser) -> None:
    """ROS 2 bag scenarios (icmplan.bag); None = the defaults, and an error for other files."""
    p.add_argument(
        "--topic", default=None, help="twist topic of a bag scenario (default: /cmd_vel)"
    )
    p.add_argument(
        "--cmd-timeout",
        type=float,
        default=None,
        help="a bag's command drops to zero this long after its last message, s (default: 0.5)",
    )


def _stamp(text: str) -> float:
    if text == "now":
        return time.time()
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a time in seconds: {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be 'now' or seconds since the epoch: {text!r}")
    return value


def _add_stamp(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--stamp",
        type=_stamp,
        default=0.0,
        help="start time of an .mcap output, s since the epoch, or 'now' (default: 0)",
    )


def _platform(args: argparse.Namespace) -> Any:
    from icmplan.platform import load_platform

    return load_platform(args.platform, base_link=args.base_link)


def _scenario(args: argparse.Namespace) -> Any:
    from icmplan.scenario import load_scenario

    return load_scenario(args.scenario, topic=args.topic, cmd_timeout=args.cmd_timeout)


#: What ``sim`` and ``plan`` write, by the name's suffix.
_RUN_SUFFIXES = (".npz", ".mcap")


def _check_out(path: Path | None) -> None:
    """A run file's name says its format, and an .mcap output needs the ros extra: say what
    is wrong before a long run, not after it."""
    if path is None:
        return
    if path.suffix.lower() not in _RUN_SUFFIXES:
        raise InputError(f"--out: {path}: a run file is .npz, or .mcap for a ROS 2 bag")
    if path.suffix.lower() == ".mcap":
        from icmplan.bag import require_ros

        require_ros("MCAP output")


def _run_writer(run: Any, path: Path, platform: Any, stamp: float) -> Any:
    """The writer of a run file (for ``write_atomically``): NPZ, or a ROS 2 bag for .mcap."""
    if path.suffix.lower() == ".mcap":
        from icmplan.bag import run_mcap_writer

        return run_mcap_writer(run, path, platform=platform, stamp=stamp)
    return run.writer()


def _at_rest(scenario: Any, platform: Any) -> Any:
    """Start where the robot rests (``Wheel.steer_neutral``) unless the scenario says."""
    import dataclasses

    if scenario.initial_steer is None and platform.rest_steer is not None:
        return dataclasses.replace(scenario, initial_steer=platform.rest_steer)
    return scenario


def _add_mpc_solver(p: argparse.ArgumentParser) -> None:
    from icmplan.controllers.mpc import SOLVERS

    p.add_argument(
        "--mpc-solver",
        choices=SOLVERS,
        default="ipopt",
        help="the MPC's solver (default: ipopt; rti = one SQP step per period, the fastest)",
    )


def _add_preview(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--preview",
        action="store_true",
        help="let the MPC see the command's future (a recorded or planned profile; "
        "default: off, as on a robot)",
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="icmplan",
        description="Wheel coordination on the spherical ICM: simulate, plan, compare, benchmark.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    commands = (
        ("sim", "closed-loop simulation of one controller on a scenario", _add_sim_args),
        (
            "compare",
            "run several controllers on one scenario: runs, table, figures",
            _add_compare_args,
        ),
        (
            "plan",
            "offline plan: a whole command profile, or minimum time pose to pose",
            _add_plan_args,
        ),
        (
            "sweep",
            "many simulations from one sweep file, on local processes or a Dask cluster",
            _add_sweep_args,
        ),
        ("bench", "closed-loop per-step solve time of the MPC", _add_bench_args),
        ("export", "write a run file as a ROS 2 bag (.mcap) for Foxglove", _add_export_args),
    )
    for name, help_, add_args in commands:
        add_args(sub.add_parser(name, help=help_))
    return parser


def _add_sim_args(p: argparse.ArgumentParser) -> None:
    from icmplan.controllers import CONTROLLER_NAMES

    p.add_argument(
        "scenario", help="problems/*.toml, a CSV file with header t,vx,vy,omega, or a ROS 2 bag"
    )
    p.add_argument("--controller", choices=CONTROLLER_NAMES, default="mpc")
    _add_platform(p)
    p.add_argument(
        "--smooth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Ruckig jerk-limited smoothing of the wheel setpoints (default: on)",
    )
    p.add_argument(
        "--out", type=Path, help="run file to write (.npz, or .mcap: a ROS 2 bag for Foxglove)"
    )
    _add_stamp(p)
    _add_bag(p)
    p.add_argument("--json", type=Path, help="summary to write (.json)")
    p.add_argument(
        "--reference", type=Path, help="a plan (.npz from 'icmplan plan') for the MPC to follow"
    )
    _add_mpc_solver(p)
    _add_preview(p)
    p.set_defaults(func=_cmd_sim)


def _add_compare_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario", help="problems/*.toml, a CSV file with header t,vx,vy,omega, or a ROS 2 bag"
    )
    _add_bag(p)
    p.add_argument(
        "--controllers",
        default="raw,cartesian,spherical,pid,mpc",
        help="comma-separated controller names (default: %(default)s; also cob, greedy)",
    )
    _add_platform(p)
    _add_mpc_solver(p)
    _add_preview(p)
    p.add_argument(
        "--smooth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="Ruckig jerk-limited smoothing of the wheel setpoints (default: on)",
    )
    p.add_argument(
        "--out", type=Path, default=None, help="output directory (default: out/<scenario name>)"
    )
    p.set_defaults(func=_cmd_compare)


def _add_plan_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario", help="problems/*.toml ([commands] or [poses]), a CSV file or a ROS 2 bag"
    )
    _add_bag(p)
    _add_platform(p)
    p.add_argument("--out", type=Path, help="plan run file to write (.npz, or .mcap: a ROS 2 bag)")
    _add_stamp(p)
    p.add_argument("--json", type=Path, help="summary to write (.json)")
    p.add_argument("--figures", type=Path, help="directory for the figures (path, steering, drive)")
    p.add_argument(
        "--cache",
        type=Path,
        nargs="?",
        const=_DEFAULT_CACHE,
        default=None,
        metavar="DIR",
        help="keep built solvers (pose tasks and command tracking) in DIR for the next run "
        "(without DIR: ~/.cache/icmplan; entries are tens of MB)",
    )
    p.add_argument(
        "--no-jerk",
        dest="jerk",
        action="store_false",
        help="rate and acceleration limits only, not the jerk limits (pose tasks: shorter "
        "plans, found faster; the default MPC and the smoother keep the jerk and lag them)",
    )
    p.set_defaults(func=_cmd_plan)


def _add_sweep_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweep", type=Path, help="sweep file (problems/sweeps/*.toml)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="worker processes (default: the CPU count; 0 = in this process, for debugging)",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--dask",
        choices=("local",),
        default=None,
        help="run on a Dask LocalCluster of --jobs workers (needs the 'dask' extra)",
    )
    where.add_argument(
        "--scheduler", default=None, help="run on the Dask cluster at tcp://HOST:PORT"
    )
    p.add_argument(
        "--force", action="store_true", help="redo every cell (default: reuse finished ones)"
    )
    p.add_argument(
        "--cell-timeout", type=float, default=None, help="wall-time limit of one cell, s"
    )
    p.add_argument(
        "--figures",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write the heatmaps and the tracking-vs-slip scatter (default: on)",
    )
    p.set_defaults(func=_cmd_sweep)


def _add_bench_args(p: argparse.ArgumentParser) -> None:
    from icmplan.controllers.mpc import SOLVERS

    p.add_argument(
        "--horizon", type=int, nargs="+", default=[10, 20, 40], help="horizons (default: 10 20 40)"
    )
    p.add_argument(
        "--solver",
        nargs="+",
        default=["ipopt"],
        choices=SOLVERS,
        help="NLP solvers (default: ipopt; rti = one SQP step per period, the fastest)",
    )
    p.add_argument("--jit", action="store_true", help="compile the NLP functions (needs gcc)")
    p.add_argument("--scenario", default=None, help="scenario file (default: the bundled slalom)")
    p.add_argument("--steps", type=int, default=250, help="control steps per variant")
    _add_platform(p)
    p.set_defaults(func=_cmd_bench)


def _add_export_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="run file (.npz from sim or plan, or .mcap)")
    p.add_argument("--out", type=Path, required=True, help="bag file to write (.mcap)")
    _add_stamp(p)
    p.add_argument(
        "--platform",
        default=None,
        help="platform for joint names (default: the one in the run's meta)",
    )
    p.add_argument("--base-link", default=None, help="base frame of a .urdf/.xacro platform")
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from icmplan.bag import require_ros, write_run_mcap
    from icmplan.runfile import load_run

    if args.out.suffix.lower() != ".mcap":
        raise InputError(f"--out: {args.out}: export writes a ROS 2 bag, give an .mcap file")
    if args.out.resolve() == args.run.resolve():
        raise InputError(f"--out: {args.out} is the input run file")
    require_ros("MCAP output")
    run = load_run(args.run)
    platform = _platform(args) if args.platform is not None else None
    write_run_mcap(run, args.out, platform=platform, stamp=args.stamp)
    print(f"written {args.out} ({run.n} steps, {run.n_wheels} wheels)")
    return 0


_DEFAULT_CACHE = Path("~/.cache/icmplan (default)")


def _cache_dir(path: Path) -> Path:
    """--cache DIR, or the default cache directory for a bare --cache."""
    from icmplan.planner import default_cache_dir

    return default_cache_dir() if path == _DEFAULT_CACHE else path


def _cmd_plan(args: argparse.Namespace) -> int:
    from icmplan.planner import plan
    from icmplan.runfile import check_writable, format_summary, summary_writer, write_atomically

    platform = _platform(args)
    scenario = _scenario(args)
    _check_out(args.out)
    _check_paths(
        {"the scenario": args.scenario, "--platform": args.platform},
        {"--out": args.out, "--json": args.json},
    )
    if scenario.initial_steer is not None:
        from icmplan.sim import initial_angles

        initial_angles(platform, scenario.initial_steer, scenario.source or str(args.scenario))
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
    cache = None if args.cache is None else _cache_dir(args.cache)
    if cache is not None:  # asked for: a cache that cannot be written would only be slow
        try:
            cache.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--cache: cannot create {cache} ({exc.strerror})") from None
        if not os.access(cache, os.W_OK):
            raise InputError(f"--cache: {cache} is not writable")
    progress = Progress(f"plan {scenario.name}", delay=0.0)
    try:
        result = plan(platform, scenario, progress=progress, cache=cache, jerk=args.jerk)
    finally:
        progress.close()
    summary = result.summary()
    outputs: list[tuple[Any, Any]] = []
    if args.json is not None:
        outputs.append((args.json, summary_writer(summary)))
    if result.run is not None and args.out is not None:
        outputs.append((args.out, _run_writer(result.run, args.out, platform, args.stamp)))
    if outputs:
        write_atomically(outputs)
    if result.run is None:
        print(f"icmplan: no plan: {result.message}", file=sys.stderr)
        return 1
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
    from icmplan.scenario import load_scenario

    platform = _platform(args)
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
    from icmplan.report import run_compare
    from icmplan.scenario import safe_name

    platform = _platform(args)
    scenario = _at_rest(_scenario(args), platform)
    # The scenario's name comes from a file: it never chooses a path outside out/ (SPEC §8).
    out = args.out if args.out is not None else Path("out") / safe_name(scenario.name)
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
        settings={"mpc": {"solver": args.mpc_solver, "preview": args.preview}},
        preview=args.preview,
    )
    print(result.table)
    print(f"written to {out}/")
    if result.failures:
        print(f"icmplan: {result.message}", file=sys.stderr)
        return 1
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    """``icmplan sim``: one scenario (or bag) through one controller into a run file.

    Long because it is one straight sequence -- validate every input and output path before
    anything runs, build, simulate, write the outputs as a set -- whose order is the contract
    (bad input fails before any file is touched); pieces of it would only be called here.
    """
    import numpy as np

    from icmplan.controllers import make_controller
    from icmplan.kinematics import wrap_angle
    from icmplan.runfile import (
        check_writable,
        format_summary,
        summarize,
        summary_writer,
        write_atomically,
    )
    from icmplan.sim import initial_angles, simulate

    platform = _platform(args)
    scenario = _at_rest(_scenario(args), platform)
    _check_out(args.out)
    plan = None
    ref = None
    if args.reference is not None:
        from icmplan.planner import reference
        from icmplan.runfile import load_run

        if args.controller != "mpc":
            raise InputError("--reference: only the mpc controller follows a plan")
        plan = load_run(args.reference)
        ref = reference(plan)  # the plan's start pose: the run is placed in its frame
    elif scenario.is_pose_task:
        raise InputError(
            f"{args.scenario}: a [poses] task has no commands to simulate; "
            "plan it with 'icmplan plan' and run the plan with 'icmplan sim --reference'"
        )
    _check_paths(
        {"the scenario": args.scenario, "--platform": args.platform, "--reference": args.reference},
        {"--out": args.out, "--json": args.json},
    )
    for path in (args.out, args.json):
        if path is not None:
            check_writable(path)
    initial_steer = scenario.initial_steer
    preview = None
    if plan is not None:  # the plan's twist is the command, previewed; start where it starts
        src = args.reference
        if abs(plan.dt - platform.dt) > 1e-9 * platform.dt:
            raise InputError(
                f"--reference {src}: recorded at {1 / plan.dt:g} Hz, but the platform runs at "
                f"{platform.control_rate:g} Hz (it would play at the wrong speed)"
            )
        if plan.n_wheels != platform.n_wheels:
            raise InputError(
                f"--reference {src}: a plan for {plan.n_wheels} wheels, the platform has "
                f"{platform.n_wheels}"
            )
        commands = np.asarray(plan.twist)
        if not np.all(np.isfinite(commands)) or not np.all(np.isfinite(plan.initial_steer)):
            row = int(np.argmax(~np.all(np.isfinite(commands), axis=1)))
            raise InputError(f"--reference {src}: NaN or infinite twist (row {row})")
        preview = commands
        initial_steer = tuple(float(a) for a in plan.initial_steer)
        initial_angles(platform, initial_steer, f"--reference {src}")
    else:
        initial_angles(platform, initial_steer, scenario.source or str(args.scenario))
        _, commands = scenario.sample(platform.dt)
        if args.preview:
            preview = commands
    if ref is None:
        kw: dict[str, Any] = {}
        if args.controller == "mpc":
            kw = {"solver": args.mpc_solver, "preview": preview is not None}
        controller = make_controller(args.controller, platform, **kw)
    else:  # the MPC with the plan's twist previewed and its angles given
        controller = ref.controller(platform, solver=args.mpc_solver)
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
    if ref is not None:  # simulated from the origin: into the plan's world frame
        run = ref.place(run)
    summary = summarize(run)
    # Both outputs complete before either replaces an earlier file (a full disk on the second
    # must not have replaced the first).
    outputs: list[tuple[Any, Any]] = []
    if args.out is not None:
        outputs.append((args.out, _run_writer(run, args.out, platform, args.stamp)))
    if args.json is not None:
        outputs.append((args.json, summary_writer(summary)))
    if outputs:
        write_atomically(outputs)
    print(format_summary([(args.controller, summary)]))
    if plan is not None:
        gap = np.asarray(run.pose[-1]) - np.asarray(plan.pose[-1])
        dh = float(wrap_angle(gap[2]))
        print(
            f"final pose vs plan: {1e3 * float(np.hypot(gap[0], gap[1])):.2f} mm, "
            f"{1e3 * abs(dh):.2f} mrad"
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
    # SIGINT and SIGTERM: one line, exit 130/143, whatever was running (SPEC §8). Inside a
    # CasADi solve the interrupt comes back as another exception; the recorded signal decides.
    with handle_interrupts():
        try:
            return func(args)
        except BaseException as exc:
            signum = pending_interrupt()
            if signum is None and isinstance(exc, KeyboardInterrupt):
                signum = getattr(exc, "signum", int(signal.SIGINT))
            if signum is not None:
                print("icmplan: interrupted", file=sys.stderr)
                return 128 + int(signum)
            if isinstance(exc, InputError):
                print(f"icmplan: error: {exc}", file=sys.stderr)
                return 2
            raise


if __name__ == "__main__":
    sys.exit(main())
