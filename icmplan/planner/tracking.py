"""Command tracking with the future known.

The scenario's command, sampled on the control grid and clamped to the command limits as the
simulator does, is the command profile of one :class:`~icmplan.ocp.OCP` over the whole scenario
(horizon = number of steps), solved once from rest at the scenario's initial steering angles.
The cost is the OCP's tracking term weighted so that it is the run's tracking error
(:data:`TRACK_WEIGHTS`: absolute, not relative to the command; the wheel-motion terms tiny), so
the plan minimises the metric it is judged by. The warm start is :meth:`OCP.guess_hold` (wheels
held, a small rho along their ICM: nearly feasible, which IPOPT handles far better over a long
horizon), then :meth:`OCP.guess_from_command` if that fails; a solution in which a wheel's
speed changes sign (a swing of the wheel through pi: usually a poor local optimum) is solved
again from the other seeds and the cheapest solution kept. Knowing the whole future, the plan
starts turning the wheels before a change of command.

Scenarios longer than ``window`` steps are solved in overlapping windows (receding horizon with
a long lookahead): each window of ``window`` nodes keeps its first ``window − lookahead`` nodes
and starts the next from the state there, warm-started from the shifted solution. One long
solve over thousands of nodes is slower and no better (the problem is not convex: one long
solve lands in poorer local optima more often; see ``notes/planner.md``). The kept part of a
window looks ``lookahead`` steps ahead; that is not the one full-horizon optimum.

Build once, solve many: every window has one structure (the last, short one is padded with its
last command), so a plan builds one solver (:func:`track_ocp`) and passes each window's data as
parameters (commands, the wheel state where the previous window's kept part ends) and initial
point (the previous solution shifted; IPOPT starts cold from it). With a
:class:`~icmplan.planner.cache.SolverCache` the solver and its bounds are stored on disk, and a
second run with the same structure builds nothing. The defaults, windows of 600 steps with 250
of lookahead, keep the tracking of earlier releases; 350/150 (``plan_commands(window=350,
lookahead=150)``) was about three times as fast on the bench's 300 s command, with a tracking
RMS 7 % higher (``notes/planner.md``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal

import numpy as np

from icmplan.errors import InputError
from icmplan.kinematics import clamp_command
from icmplan.ocp import FATROP_DEFAULTS, IPOPT_DEFAULTS, OCP, Guess, OCPResult, OCPSpec, Weights
from icmplan.planner.cache import SolverCache, as_cache
from icmplan.planner.check import check_plan
from icmplan.planner.result import PlanResult, PlanStatus, Progress, plan_run
from icmplan.platform import Platform
from icmplan.runfile import count_flips
from icmplan.state import WheelState

__all__ = [
    "LOOKAHEAD",
    "TRACK_FLOOR",
    "TRACK_SOLVER",
    "TRACK_WEIGHTS",
    "WINDOW",
    "TrackSolver",
    "plan_commands",
    "track_ocp",
]

#: Default window and lookahead of long scenarios, steps (see the module docstring). 350/150
#: solves a 300 s command 3.2x faster but tracks it 7 % worse (notes/planner.md), and the
#: default keeps the tracking: 600/250.
WINDOW = 600
LOOKAHEAD = 250

#: Cost of command tracking. The OCP weights node k's error by ``track/(|t*_cmd,k|² +
#: (floor·drive_speed)²)``; with floor 10 and track = floor² that is ``‖err‖²/drive_speed²``
#: within 0.3 %, the run's tracking RMS (squared) it is judged by, and the wheel-motion terms are
#: tiny regularisers. The MPC weights its error relative to the command and damps the steering
#: more: right for a controller that does not know what comes after its horizon.
TRACK_FLOOR = 10.0
TRACK_WEIGHTS = Weights(
    track=TRACK_FLOOR**2, steer_accel=1e-7, drive_accel=1e-7, steer_rate=1e-6, lateral=1e-6
)

#: IPOPT options of command tracking (offline: no time budget; cold starts from the shifted
#: primal point). Warm starts with the multipliers and ``mu_init`` 1e-4 halved the iterations
#: of the easy windows but made windows at the stops land in poorer local optima (300 s bench
#: command: RMS 0.0037 vs 0.0026 at 350/150; ``notes/planner.md``), so they are off.
_TRACK_IPOPT: Mapping[str, Any] = {"max_iter": 1000, "warm_start_init_point": "no"}
#: fatrop options of command tracking (over the OCP's ``FATROP_DEFAULTS``).
_TRACK_FATROP: Mapping[str, Any] = {"max_iter": 1000}

#: Solvers of the tracking NLP: IPOPT (with MUMPS; the reference) or fatrop (a Riccati
#: recursion on the OCP's stage structure: the same optima, fewer seconds per iteration).
TrackSolver = Literal["ipopt", "fatrop"]
#: The default solver of command tracking (see :func:`plan_commands`).
TRACK_SOLVER: TrackSolver = "ipopt"


#: Number of tracking solvers built (``nlpsol`` calls) in this process: one per plan and
#: structure, none on a cache hit (the tests count them).
BUILDS = 0


def track_ocp(
    platform: Platform,
    horizon: int,
    weights: Weights,
    options: Mapping[str, Any],
    cache: SolverCache | None = None,
    solver: TrackSolver = "ipopt",
) -> tuple[OCP, bool]:
    """The tracking OCP of ``horizon`` nodes, its solver loaded from ``cache`` when an entry
    of this structure is there (else built, and stored); and whether it was a hit.

    Every window of a plan has this one structure (the last, short window is padded to it),
    so a plan builds one solver; its data (commands, initial wheel state, warm start) are
    parameters and the initial point. On a hit neither the ``nlpsol`` nor the symbolic OCP is
    built: the layout comes from the stored bounds (:meth:`OCP.bounds`)."""
    global BUILDS
    if solver not in ("ipopt", "fatrop"):
        raise InputError(f"plan: unknown tracking solver {solver!r} (ipopt, fatrop)")
    spec = OCPSpec(
        platform,
        horizon=horizon,
        weights=weights,
        solver=solver,
        options={**(_TRACK_IPOPT if solver == "ipopt" else _TRACK_FATROP), **options},
        track_floor=TRACK_FLOOR,
    )
    key = ""
    if cache is not None:
        key = SolverCache.key(
            "track",
            {
                "platform": platform.to_dict(),
                "spec": spec.to_dict(),
                "solver": {
                    **(IPOPT_DEFAULTS if solver == "ipopt" else FATROP_DEFAULTS),
                    **spec.options,
                },
            },
        )
        t0 = time.perf_counter()
        hit = cache.load(key)
        if hit is not None:
            try:
                ocp = OCP(spec, solver=hit[0], bounds=hit[1])
            except (
                ValueError,
                KeyError,
                IndexError,
            ):  # an entry of another structure under this key: rebuild
                pass
            else:
                ocp.build_s = time.perf_counter() - t0
                return ocp, True
    ocp = OCP(spec)
    BUILDS += 1
    if cache is not None and ocp.solver is not None:
        cache.store(key, ocp.solver, ocp.bounds())
    return ocp, False


def _check_inputs(
    platform: Platform, commands: Any, initial_steer: Any, window: int, lookahead: int
) -> tuple[np.ndarray, np.ndarray]:
    """The raw commands (n, 3) and the start angles (W,), validated."""
    cmd_raw = np.asarray(commands, dtype=float)
    if cmd_raw.ndim != 2 or cmd_raw.shape[1] != 3 or cmd_raw.shape[0] < 1:
        raise InputError(f"plan: commands must have shape (n, 3), got {cmd_raw.shape}")
    if not np.all(np.isfinite(cmd_raw)):
        k = int(np.argmax(~np.all(np.isfinite(cmd_raw), axis=1)))
        raise InputError(f"plan: command row {k} (t = {k * platform.dt:g} s) is not finite")
    if window < 2 or not (0 <= lookahead < window):
        raise InputError(
            f"plan: need window ≥ 2 and 0 ≤ lookahead < window, got {window}, {lookahead}"
        )
    w = platform.n_wheels
    steer0 = (
        np.zeros(w)
        if initial_steer is None
        else np.broadcast_to(np.asarray(initial_steer, float), (w,)).copy()
    )
    if not np.all(np.isfinite(steer0)):
        raise InputError("plan: initial_steer must be finite")
    return cmd_raw, steer0


def _solve_window(
    ocp: OCP, state: WheelState, seg: np.ndarray, guess: Guess | None, keep: int
) -> tuple[OCPResult, int, float, int]:
    """The best solve of one window, the number of tries, their solve time (s) and their
    iterations.

    Warm start: the previous window shifted; else (and when that fails) the wheels held with a
    small rho along their ICM, nearly feasible, which IPOPT handles far better over a long
    horizon than the command-seeded guess; that one is the last resort. A wheel that reverses
    within the ``keep`` nodes kept is the mark of a poor local optimum (the wheels swing
    through pi): then the other seeds are tried too and the cheapest solution kept.
    """
    seeds = ["hold", "command"] if guess is None else ["shifted", "hold", "command"]
    best: OCPResult | None = None
    res: OCPResult | None = None
    tries, solve_s, iters = 0, 0.0, 0
    for seed in seeds:
        if seed == "hold":
            g = ocp.guess_hold(state, seg)
        elif seed == "command":
            g = ocp.guess_from_command(state, seg)
        else:
            assert guess is not None
            g = guess
        res = ocp.solve(state, seg, g)
        tries += 1
        solve_s += res.solve_ms / 1e3
        iters += max(res.iterations, 0)
        if res.success and (best is None or res.cost < best.cost):
            best = res
        if best is not None and not np.any(count_flips(best.speed[:keep])):
            break
    assert res is not None
    return (best if best is not None else res), tries, solve_s, iters


def plan_commands(
    platform: Platform,
    commands: Any,
    *,
    initial_steer: Any = None,
    scenario: str = "",
    progress: Progress | None = None,
    window: int = WINDOW,
    lookahead: int = LOOKAHEAD,
    weights: Weights | None = None,
    options: Mapping[str, Any] | None = None,
    cache: SolverCache | str | Path | None = None,
    solver: TrackSolver | None = None,
) -> PlanResult:
    """Track a whole command profile with the future known (see the module docstring). (Long
    by its documentation and the window loop, kept in one place so the state carried from one
    window to the next is visible.)

    Parameters
    ----------
    commands : array_like, shape (n, 3)
        Commanded twists ``(vx, vy, omega)`` at ``t = k·dt`` (robot frame), clamped to the
        command limits as the simulator does; must be finite.
    initial_steer : None, float or array_like (W,)
        Steering angles at the start, rad (None: 0, SPEC §7).
    window, lookahead : int
        Scenarios of more than ``window`` steps are solved in windows of ``window`` nodes that
        keep their first ``window − lookahead`` nodes.
    weights, options
        Cost weights (default :data:`TRACK_WEIGHTS`, with the OCP's ``track_floor`` =
        :data:`TRACK_FLOOR`) and IPOPT options of the :class:`~icmplan.ocp.OCPSpec`.
    cache : SolverCache, path or None
        Keep the built tracking solver on disk (keyed by its structure: platform, window
        size, weights, options) for the next run; None builds it.
    solver : "ipopt", "fatrop" or None
        The NLP solver of the windows (None: :data:`TRACK_SOLVER`); ``options`` are that
        solver's.

    Returns
    -------
    PlanResult
        ``mode="track"``.
    """
    cmd_raw, steer0 = _check_inputs(platform, commands, initial_steer, window, lookahead)
    n = cmd_raw.shape[0]
    cmd, _ = clamp_command(platform, cmd_raw)
    weights = weights or TRACK_WEIGHTS
    options = dict(options or {})
    horizon = min(n, window)
    keep = horizon if n <= window else window - lookahead
    n_windows = 1 if n <= window else math.ceil((n - window) / keep) + 1
    solver = solver or TRACK_SOLVER
    ocp, cached = track_ocp(platform, horizon, weights, options, as_cache(cache), solver)
    state = WheelState.at_rest(platform, steer0)
    chunks: list[tuple[OCPResult, int]] = []
    guess: Guess | None = None
    solve_s, iters, tries = 0.0, 0, 0
    log: list[dict[str, Any]] = []
    k0 = 0
    totals: dict[str, Any] = {"mode": "track", "build_time": ocp.build_s}
    while k0 < n:
        seg = cmd[k0 : k0 + horizon]
        if len(seg) < horizon:
            seg = np.vstack([seg, np.repeat(seg[-1:], horizon - len(seg), 0)])
        last = k0 + horizon >= n
        m = n - k0 if last else keep
        res, window_tries, el, it = _solve_window(ocp, state, seg, guess, m)
        solve_s += el
        iters += it
        tries += window_tries
        log.append(
            {
                "window": len(log),
                "t0": k0 * platform.dt,
                "status": res.status,
                "iterations": res.iterations,
                "solve_s": res.solve_ms / 1e3,
                "tries": window_tries,
            }
        )
        if progress is not None:
            progress(len(log), n_windows)
        if not res.success:
            return PlanResult(
                success=False,
                status=PlanStatus.SOLVER_FAILED,
                message=f"window {len(log)} of {n_windows} (t = {k0 * platform.dt:g} s): "
                f"solver status {res.status}",
                solve_time=solve_s,
                iterations=iters,
                solves=tries,
                duration=0.0,
                run=None,
                info={"log": log},
                **totals,
            )
        chunks.append((res, m))
        if last:
            break
        i = m - 1
        state = WheelState(
            res.steer[i].copy(),
            res.steer_rate[i].copy(),
            res.speed[i].copy(),
            res.speed_rate[i].copy(),
        )
        guess = ocp.shift(res.guess, m)
        k0 += m
    settings = {
        "mode": "track",
        "window": window,
        "lookahead": lookahead,
        "track_floor": TRACK_FLOOR,
        "weights": asdict(weights),
        "options": options,
        "solver": solver,
    }
    totals.update(solve_time=solve_s, iterations=iters, solves=tries)
    out = _track_result(platform, chunks, cmd, cmd_raw, steer0, scenario, settings, log, totals)
    out.info["cached"] = cached
    return out


def _track_result(
    platform: Platform,
    chunks: list[tuple[OCPResult, int]],
    cmd: np.ndarray,
    cmd_raw: np.ndarray,
    steer0: np.ndarray,
    scenario: str,
    settings: dict[str, Any],
    log: list[dict[str, Any]],
    totals: dict[str, Any],
) -> PlanResult:
    """The run of the kept parts of the windows, checked, as a :class:`PlanResult`."""
    n = cmd.shape[0]
    steer = np.vstack([c.steer[:m] for c, m in chunks])
    speed = np.vstack([c.speed[:m] for c, m in chunks])
    icm = np.vstack([c.icm[:m] for c, m in chunks])
    run, err = plan_run(
        platform,
        steer,
        speed,
        icm,
        steer0,
        cmd=cmd,
        cmd_raw=cmd_raw,
        pose0=np.zeros(3),
        scenario=scenario,
        settings=settings,
        extra_meta={"plan": {"mode": "track", "windows": len(chunks), "solves": log}},
    )
    probs, vals = check_plan(platform, run, execution_error=err)
    info = {**vals, "log": log, "windows": len(chunks)}
    totals["info"] = info
    if probs:
        return PlanResult(
            success=False,
            status=PlanStatus.CHECK_FAILED,
            message="; ".join(probs),
            duration=0.0,
            run=None,
            **totals,
        )
    how = (
        "one solve" if len(chunks) == 1 else f"{len(chunks)} windows of {settings['window']} steps"
    )
    return PlanResult(
        success=True,
        status=PlanStatus.OPTIMAL,
        message=f"tracked {n} steps in {how}",
        duration=n * platform.dt,
        run=run,
        **totals,
    )
