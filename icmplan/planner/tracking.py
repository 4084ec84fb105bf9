"""Command tracking with the future known.

The scenario's command, sampled on the control grid and clamped to the command limits as the
simulator does, is tracked from rest at the scenario's initial steering angles by the setpoints
that minimise the run's tracking error within every limit. The cost is the OCP's tracking term
weighted so that it is that error (:data:`TRACK_WEIGHTS`: absolute, not relative to the
command; the wheel-motion terms tiny), so the plan minimises the metric it is judged by.

Two methods (:data:`TrackMethod`):

* ``"splice"`` (the default): wherever the wheels can follow the command exactly, that is the
  optimum (zero error), and it costs no solve: :func:`~icmplan.exact.follow` maps the
  command to its setpoints and finds the first step at which they would break a limit. A window
  of the :class:`~icmplan.ocp.OCP` is solved from ``lookahead`` steps before that step (knowing
  the future, the plan starts turning the wheels early), and exact following takes over again at
  the first node of the window from which it is within the limits for ``lookahead`` steps; if
  there is none, the window keeps ``window − lookahead`` nodes and the next window continues
  from there. On the bench's 300 s slalom-like command 89 % of the steps (13 366 of 15 000)
  are followed exactly, and the 11 windows at the start, the stops and the end are solved in
  11–12 s (jerk-limited, the default).
* ``"windows"``: every step optimised, in overlapping windows (receding horizon with a long
  lookahead): each window of ``window`` nodes keeps its first ``window − lookahead`` nodes and
  starts the next from the state there, warm-started from the shifted solution. The method of
  earlier releases: 15–30 times slower on long commands, and no better (notes/planner.md).

**Jerk** (``jerk=True``, the default): the plan keeps the platform's steering and drive jerk
limits too, so that the default MPC and the Ruckig smoother, which keep them, follow it exactly
(``icmplan sim SCENARIO --reference PLAN``). Exact following then also stops where the
command's own jumps would break them, each window's OCP has the jerk rows
(``OCPSpec.jerk``) from the steering and drive accelerations where it starts, the splice
points are found with the jerk included, and the independent check checks it (from rest at the
start; the command may end in motion). ``jerk=False`` gives the plans of earlier versions,
which carry the command's jumps over.

One long solve over thousands of nodes is slower and no better: the problem is not convex, and
a long solve lands in poorer local optima more often. A window's first guess is the wheels held
(from rest, or continuing a window whose kept end is off the command's path: nearly feasible,
which IPOPT handles far better over a long horizon) or turned toward the command (a window that
starts from exact following), the other one if that solve fails; the windows method also retries
from the other seeds when a wheel reverses in the kept part (a swing through pi: usually a poor
local optimum) and keeps the cheapest.

Build once, solve many: every window has one structure (the last, short one is padded with its
last command), so a plan builds at most one solver (:func:`track_ocp`), only when a window is
needed, and passes each window's data as parameters (commands, the wheel state where it starts)
and initial point. With a :class:`~icmplan.planner.cache.SolverCache` the solver and its bounds
are stored on disk, and a second run with the same structure builds nothing.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from icmplan.errors import InputError
from icmplan.exact import Following, follow, state_after, steer_accel_after
from icmplan.kinematics import clamp_command
from icmplan.ocp import FATROP_DEFAULTS, IPOPT_DEFAULTS, OCP, Guess, OCPResult, OCPSpec, Weights
from icmplan.planner.cache import SolverCache, as_cache
from icmplan.planner.check import check_plan
from icmplan.planner.profiles import bang_bang_steps
from icmplan.planner.result import PlanResult, PlanStatus, Progress, plan_run
from icmplan.platform import Platform
from icmplan.runfile import count_flips
from icmplan.state import WheelState

__all__ = [
    "LOOKAHEAD",
    "SPLICE_KEEP",
    "SPLICE_LOOKAHEAD",
    "SPLICE_SHORT_KEEP",
    "TRACK_FLOOR",
    "TRACK_METHOD",
    "TRACK_SOLVER",
    "TRACK_WEIGHTS",
    "WINDOW",
    "TrackMethod",
    "TrackSolver",
    "plan_commands",
    "splice_window",
    "track_ocp",
]

#: Methods of command tracking (see :func:`plan_commands`): exact following with optimised
#: windows only where the limits forbid it, or every step optimised in receding windows.
TrackMethod = Literal["splice", "windows"]
#: The default method of command tracking.
TRACK_METHOD: TrackMethod = "splice"
#: Window and lookahead of the splice method, steps (:func:`splice_window`): a window starts
#: ``lookahead`` steps before the first step exact following cannot make and keeps at most
#: ``window − lookahead`` nodes; exact following takes over again once it is within the limits
#: for the lookahead. The lookahead is at least SPLICE_LOOKAHEAD and 1.2 times the steps of a
#: rest-to-rest half turn at the steering limits (Care-O-bot 3: 29 steps, so 60; with 5×
#: slower steering 92, so 111): a shorter lead cost 14 % in tracking there (stop_and_go), and
#: windows of 150/40 or 100/30 were faster but landed in poorer optima (notes/planner.md).
SPLICE_LOOKAHEAD = 60
SPLICE_KEEP = 190
#: With the default window, a window before a short stretch beyond the limits (one that ends
#: within SPLICE_SHORT_KEEP − 10 nodes of its start, as the command maps: the start
#: and the end of the bench's command) has ``lookahead + SPLICE_SHORT_KEEP`` nodes, a second
#: solver of its own: 10 s of the bench's command in 0.7 s of solving instead of 1.3 s, with the
#: same plan (notes/planner.md).
SPLICE_SHORT_KEEP = 90
_SPLICE_MARGIN = 10

#: Window and lookahead of the windows method, steps (see the module docstring). 350/150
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
#: MUMPS orders the windows' KKT matrices by approximate minimum fill (AMF, ICNTL(7) = 2)
#: instead of its automatic choice: the same iterations and plans, up to half the solving
#: time (bundled scenarios 0.52-0.97x on Care-O-bot 3, the bench's 10 s command 0.55x, 300 s
#: 0.89x; nineteenth session). The pose NLP keeps the automatic choice: AMF took 602 iterations
#: there against 263 (``_PLAN_IPOPT``), and the MPC's 20-node solves gained nothing.
_TRACK_IPOPT: Mapping[str, Any] = {
    "max_iter": 1000,
    "warm_start_init_point": "no",
    "mumps_pivot_order": 2,
}
#: IPOPT options of the splice method's windows, over ``_TRACK_IPOPT``: they start from the
#: command-seeded guess, close to the optimum away from the few infeasible steps, where
#: Fiacco-McCormick's monotone barrier takes fewer and cheaper iterations than the adaptive
#: one (bench's 300 s command: 326 against 462 iterations, 8.7 s against 14.7 s of solving,
#: the same plan to 1e-6 in RMS; ``notes/planner.md``).
_SPLICE_IPOPT: Mapping[str, Any] = {"mu_strategy": "monotone"}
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
    jerk: bool = True,
) -> tuple[OCP, bool]:
    """The tracking OCP of ``horizon`` nodes, its solver loaded from ``cache`` when an entry
    of this structure is there (else built, and stored); and whether it was a hit.

    Every window of a plan has this one structure (the last, short window is padded to it),
    so a plan builds one solver; its data (commands, initial wheel state, warm start) are
    parameters and the initial point. On a hit neither the ``nlpsol`` nor the symbolic OCP is
    built: the layout comes from the stored bounds (:meth:`OCP.bounds`). With ``jerk`` the OCP
    has jerk rows (``OCPSpec.jerk``), from the accelerations where the window starts."""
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
        jerk=jerk,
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


def splice_window(platform: Platform) -> tuple[int, int]:
    """Default window and lookahead of the splice method on ``platform``, steps: the lookahead
    ``max(SPLICE_LOOKAHEAD, ceil(1.2·n_pi))`` with ``n_pi`` the steps of a rest-to-rest half
    turn of a wheel at the steering limits, the window ``lookahead + SPLICE_KEEP``."""
    lim = platform.limits
    n_pi = bang_bang_steps(math.pi, lim.steer_rate, lim.steer_accel, platform.dt)
    lookahead = max(SPLICE_LOOKAHEAD, math.ceil(1.2 * n_pi))
    return lookahead + SPLICE_KEEP, lookahead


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


#: Starting points of a window's solve, tried in turn: the previous window shifted, the
#: wheels held (braking, a small rho along their ICM), or turned toward the command within the
#: limits (:meth:`OCP.guess_hold`, :meth:`OCP.guess_from_command`).
Seed = Literal["shifted", "hold", "command"]


class _Windows:
    """The solved windows of one plan: the tracking solvers (one per horizon, built or loaded
    on first use), the log of their solves and their totals."""

    def __init__(
        self, platform: Platform, build: Callable[[int], tuple[OCP, bool]], n: int, jerk: bool
    ):
        self.platform, self._build, self.n, self.jerk = platform, build, n, jerk
        self.ocps: dict[int, OCP] = {}
        self.hits: list[bool] = []
        self.log: list[dict[str, Any]] = []
        self.solve_s, self.iters, self.tries = 0.0, 0, 0
        #: Steps followed exactly, without a solve (the splice method).
        self.exact_steps = 0

    def ocp(self, horizon: int) -> OCP:
        """The OCP of ``horizon`` nodes (at most the plan's steps), built on first use."""
        h = min(horizon, self.n)
        if h not in self.ocps:
            self.ocps[h], hit = self._build(h)
            self.hits.append(hit)
        return self.ocps[h]

    def follow(self, state: WheelState, accel: np.ndarray, cmd: np.ndarray) -> Following:
        """Exact following of ``cmd`` from ``state`` (steering acceleration ``accel``), within
        the jerk limits too when the plan keeps them."""
        return follow(self.platform, state, cmd, accel if self.jerk else None)

    @property
    def build_s(self) -> float:
        return sum(o.build_s for o in self.ocps.values())

    @property
    def cached(self) -> bool:
        """Whether every solver this plan used came from the cache."""
        return bool(self.hits) and all(self.hits)

    def solve(
        self,
        k0: int,
        state: WheelState,
        cmd: np.ndarray,
        seeds: tuple[Seed, ...],
        keep: int,
        horizon: int,
        *,
        accel: np.ndarray,
        shifted: Guess | None = None,
        retry_flips: bool = True,
    ) -> OCPResult:
        """Solve the window that starts at step ``k0`` from ``state`` and the steering
        acceleration ``accel`` (its commands padded with the last one to the horizon) from the
        first of ``seeds`` that succeeds.

        A wheel that reverses within the ``keep`` nodes kept is the mark of a poor local
        optimum (the wheels swing through pi from the held seed): with ``retry_flips`` the
        other seeds are then tried too and the cheapest solution kept. (The splice method does
        not retry: on the bench's 300 s command every such retry of its windows kept the first
        solution, 4–45× cheaper than the other seed's; ``notes/planner.md``.)
        """
        ocp = self.ocp(horizon)
        h = ocp.horizon
        seg = cmd[k0 : k0 + h]
        if len(seg) < h:
            seg = np.vstack([seg, np.repeat(seg[-1:], h - len(seg), 0)])
        best: OCPResult | None = None
        res: OCPResult | None = None
        tries = 0
        for seed in seeds:
            if seed == "shifted":
                if shifted is None:
                    continue
                g = shifted
            elif seed == "hold":
                g = ocp.guess_hold(state, seg)
            else:
                g = ocp.guess_from_command(state, seg)
            res = ocp.solve(state, seg, g, steer_accel=accel)
            tries += 1
            self.solve_s += res.solve_ms / 1e3
            self.iters += max(res.iterations, 0)
            if res.success and (best is None or res.cost < best.cost):
                best = res
            if best is not None and (not retry_flips or not np.any(count_flips(best.speed[:keep]))):
                break
        assert res is not None
        res = best if best is not None else res
        self.tries += tries
        self.log.append(
            {
                "window": len(self.log),
                "t0": k0 * self.platform.dt,
                "nodes": h,
                "status": res.status,
                "iterations": res.iterations,
                "solve_s": res.solve_ms / 1e3,
                "tries": tries,
            }
        )
        return res

    def failure(self, k0: int, res: OCPResult) -> PlanResult:
        """The result of a plan whose window at step ``k0`` failed with ``res``."""
        return PlanResult(
            mode="track",
            build_time=self.build_s,
            success=False,
            status=PlanStatus.SOLVER_FAILED,
            message=f"window {len(self.log)} (t = {k0 * self.platform.dt:g} s): "
            f"solver status {res.status}",
            solve_time=self.solve_s,
            iterations=self.iters,
            solves=self.tries,
            duration=0.0,
            run=None,
            info={"log": self.log},
        )


#: One kept stretch of a plan: steering angles (m, W), wheel speeds (m, W), ICM (m, 3).
_Part = tuple[np.ndarray, np.ndarray, np.ndarray]


def _state_of(res: OCPResult, i: int) -> tuple[WheelState, np.ndarray]:
    """The wheel state and the steering acceleration at node ``i`` of a solution."""
    state = WheelState(
        res.steer[i].copy(), res.steer_rate[i].copy(), res.speed[i].copy(), res.speed_rate[i].copy()
    )
    return state, res.steer_accel[i].copy()


def _receding(
    wins: _Windows,
    cmd: np.ndarray,
    state: WheelState,
    window: int,
    lookahead: int,
    progress: Progress | None,
) -> list[_Part] | tuple[int, OCPResult]:
    """The ``"windows"`` method: every step optimised, in windows of ``window`` nodes that keep
    their first ``window − lookahead``; the kept parts, or (step, result) of a failed solve."""
    n = wins.n
    keep = n if n <= window else window - lookahead
    n_windows = 1 if n <= window else math.ceil((n - window) / keep) + 1
    parts: list[_Part] = []
    guess: Guess | None = None
    accel = np.zeros(state.steer.shape)
    k0 = 0
    while k0 < n:
        last = k0 + min(n, window) >= n
        m = n - k0 if last else keep
        # Over a long horizon from rest IPOPT handles the nearly feasible held wheels far
        # better than the command-seeded guess: that one is the last resort.
        seeds: tuple[Seed, ...] = ("shifted", "hold", "command")
        res = wins.solve(k0, state, cmd, seeds, m, window, accel=accel, shifted=guess)
        if progress is not None:
            progress(len(wins.log), n_windows)
        if not res.success:
            return k0, res
        parts.append((res.steer[:m], res.speed[:m], res.icm[:m]))
        if last:
            break
        state, accel = _state_of(res, m - 1)
        guess = wins.ocp(window).shift(res.guess, m, tail="brake")
        k0 += m
    return parts


def _splice_point(
    wins: _Windows, res: OCPResult, cmd: np.ndarray, k0: int, lo: int, hi: int, need: int
) -> int | None:
    """The fewest nodes ``m`` in ``[lo, hi]`` of a window solved from step ``k0`` after which
    exact following is within the limits for ``need`` steps (or to the end), or None."""
    n = len(cmd)
    for m in range(max(lo, 1), hi + 1):
        ahead = min(need, n - k0 - m)
        if ahead <= 0:
            return m
        f = wins.follow(*_state_of(res, m - 1), cmd[k0 + m : k0 + m + ahead])
        if f.feasible >= ahead:
            return m
    return None


def _spliced(
    wins: _Windows,
    cmd: np.ndarray,
    state: WheelState,
    window: int,
    lookahead: int,
    progress: Progress | None,
    short: int | None = None,
) -> list[_Part] | tuple[int, OCPResult]:
    """The ``"splice"`` method: exact following wherever the limits allow it, and windows of
    ``window`` nodes around the steps where they do not (see :func:`plan_commands`); the kept
    parts, or (step, result) of a failed solve. With ``short``, a window that starts from
    exact following before a stretch beyond the limits short enough to be spliced back within
    ``short − lookahead`` nodes has ``short`` nodes instead."""
    platform, n = wins.platform, wins.n
    parts: list[_Part] = []
    on_path = False  # the state is one exact following reached (or spliced back onto)
    accel = np.zeros(state.steer.shape)  # steering acceleration at ``state``
    k = 0
    while k < n:
        f = wins.follow(state, accel, cmd[k:])
        if f.feasible == n - k:
            parts.append((f.steer, f.speed, f.icm))
            wins.exact_steps += n - k
            break
        k0 = k + max(f.feasible - lookahead, 0)
        if k0 > k:
            m = k0 - k
            parts.append((f.steer[:m], f.speed[:m], f.icm[:m]))
            wins.exact_steps += m
            accel = steer_accel_after(platform, state, f.steer[:m])
            state = state_after(platform, state, f.steer[:m], f.speed[:m])
            on_path = True
        size = window
        if short is not None and (on_path or k == 0):
            # Nodes from the window's start to the end of the stretch, as mapped.
            need = f.stretch_end(lookahead) - (k0 - k)
            size = short if need <= short - lookahead - _SPLICE_MARGIN else window
        last = k0 + size >= n
        hi = n - k0 if last else size - lookahead
        # Seeds, measured on the bench's commands (notes/planner.md): from exact following
        # in motion the command-seeded guess (held wheels brake, and find poorer optima at
        # the stops: 300 s RMS 0.0059 against 0.0019); from rest, or continuing a window
        # whose kept end is off the command's path, the held wheels (the command-seeded guess
        # was declared infeasible there, and the previous window shifted ran to max_iter).
        seeds: tuple[Seed, ...] = ("command", "hold") if on_path else ("hold", "command")
        res = wins.solve(k0, state, cmd, seeds, hi, size, accel=accel, retry_flips=False)
        if progress is not None:
            progress(k0 + hi, n)
        if not res.success:
            return k0, res
        bad = k + f.feasible - k0  # the node exact following could not make
        m_splice = _splice_point(wins, res, cmd, k0, bad + 1, hi, lookahead)
        m = hi if m_splice is None else m_splice
        parts.append((res.steer[:m], res.speed[:m], res.icm[:m]))
        state, accel = _state_of(res, m - 1)
        on_path = m_splice is not None
        k = k0 + m
    return parts


def plan_commands(
    platform: Platform,
    commands: Any,
    *,
    initial_steer: Any = None,
    scenario: str = "",
    progress: Progress | None = None,
    method: TrackMethod | None = None,
    window: int | None = None,
    lookahead: int | None = None,
    weights: Weights | None = None,
    options: Mapping[str, Any] | None = None,
    cache: SolverCache | str | Path | None = None,
    solver: TrackSolver | None = None,
    jerk: bool = True,
) -> PlanResult:
    """Track a whole command profile with the future known (see the module docstring).

    Parameters
    ----------
    commands : array_like, shape (n, 3)
        Commanded twists ``(vx, vy, omega)`` at ``t = k·dt`` (robot frame), clamped to the
        command limits as the simulator does; must be finite.
    initial_steer : None, float or array_like (W,)
        Steering angles at the start, rad (None: 0, SPEC §7).
    method : "splice", "windows" or None
        ``"splice"`` (None: :data:`TRACK_METHOD`) follows the command exactly wherever the
        limits allow it and optimises windows only around the steps where they do not, each
        starting ``lookahead`` steps before such a step, the exact setpoints spliced back in
        as soon as exact following is within the limits again for ``lookahead`` steps.
        ``"windows"`` optimises every step, in windows that keep their first ``window −
        lookahead`` nodes. With None, a failed splice plan is planned again by
        ``"windows"`` (its message says so).
    window, lookahead : int or None
        Window size and lookahead, steps (None: :func:`splice_window` of the platform for
        ``"splice"``, :data:`WINDOW` and :data:`LOOKAHEAD` for ``"windows"``).
    weights, options
        Cost weights (default :data:`TRACK_WEIGHTS`, with the OCP's ``track_floor`` =
        :data:`TRACK_FLOOR`) and IPOPT options of the :class:`~icmplan.ocp.OCPSpec`.
    cache : SolverCache, path or None
        Keep the built tracking solver on disk (keyed by its structure: platform, window
        size, weights, options) for the next run; None builds it.
    solver : "ipopt", "fatrop" or None
        The NLP solver of the windows (None: :data:`TRACK_SOLVER`); ``options`` are that
        solver's.
    jerk : bool
        Keep the platform's steering and drive jerk limits too (the default): exact following
        then also stops where the command's own jumps would break them, the windows have jerk
        rows, and the plan is checked for them, so the default MPC (which keeps them) can
        follow it exactly. False: rate and acceleration limits only (the plans of earlier
        versions).

    Returns
    -------
    PlanResult
        ``mode="track"``; ``info["exact_steps"]`` counts the steps followed exactly without a
        solve.
    """
    chosen = method or TRACK_METHOD
    if chosen not in ("splice", "windows"):
        raise InputError(f"plan: unknown tracking method {chosen!r} (splice, windows)")
    args = (platform, commands, initial_steer, scenario, progress)
    rest = (weights, options, cache, solver, jerk)
    res = _plan_track(*args, chosen, window, lookahead, *rest)
    if res.success or method is not None or chosen != "splice":
        return res
    # The default method failed (a window's solve, or the check): optimise every step.
    alt = _plan_track(*args, "windows", None, None, *rest)
    if not alt.success:
        return res
    return replace(alt, message=f"{alt.message} (the splice method failed: {res.message})")


def _plan_track(
    platform: Platform,
    commands: Any,
    initial_steer: Any,
    scenario: str,
    progress: Progress | None,
    method: TrackMethod,
    window: int | None,
    lookahead: int | None,
    weights: Weights | None,
    options: Mapping[str, Any] | None,
    cache: SolverCache | str | Path | None,
    solver: TrackSolver | None,
    jerk: bool,
) -> PlanResult:
    """:func:`plan_commands` by one method."""
    default = splice_window(platform) if method == "splice" else (WINDOW, LOOKAHEAD)
    default_window = window is None
    window = default[0] if window is None else window
    lookahead = default[1] if lookahead is None else lookahead
    cmd_raw, steer0 = _check_inputs(platform, commands, initial_steer, window, lookahead)
    n = cmd_raw.shape[0]
    cmd, _ = clamp_command(platform, cmd_raw)
    weights = weights or TRACK_WEIGHTS
    solver = solver or TRACK_SOLVER
    base = _SPLICE_IPOPT if method == "splice" and solver == "ipopt" else {}
    options = {**base, **(options or {})}
    if solver not in ("ipopt", "fatrop"):
        raise InputError(f"plan: unknown tracking solver {solver!r} (ipopt, fatrop)")
    store = as_cache(cache)
    wins = _Windows(
        platform, lambda h: track_ocp(platform, h, weights, options, store, solver, jerk), n, jerk
    )
    state = WheelState.at_rest(platform, steer0)
    if method == "splice":
        short = lookahead + SPLICE_SHORT_KEEP if default_window else None
        out = _spliced(wins, cmd, state, window, lookahead, progress, short)
    else:
        out = _receding(wins, cmd, state, window, lookahead, progress)
    if isinstance(out, tuple):
        return wins.failure(*out)
    totals: dict[str, Any] = {
        "mode": "track",
        "build_time": wins.build_s,
        "solve_time": wins.solve_s,
        "iterations": wins.iters,
        "solves": wins.tries,
    }
    settings = {
        "mode": "track",
        "method": method,
        "window": window,
        "lookahead": lookahead,
        "track_floor": TRACK_FLOOR,
        "weights": asdict(weights),
        "options": options,
        "solver": solver,
        "jerk": jerk,
    }
    res_out = _track_result(platform, out, cmd, cmd_raw, steer0, scenario, settings, wins, totals)
    res_out.info["cached"] = wins.cached
    return res_out


def _track_result(
    platform: Platform,
    parts: list[_Part],
    cmd: np.ndarray,
    cmd_raw: np.ndarray,
    steer0: np.ndarray,
    scenario: str,
    settings: dict[str, Any],
    wins: _Windows,
    totals: dict[str, Any],
) -> PlanResult:
    """The run of the kept parts, checked, as a :class:`PlanResult`."""
    n = cmd.shape[0]
    steer, speed, icm = (np.vstack([p[i] for p in parts]) for i in range(3))
    log = wins.log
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
        extra_meta={"plan": {"mode": "track", "windows": len(log), "solves": log}},
    )
    probs, vals = check_plan(platform, run, execution_error=err, jerk=wins.jerk)
    exact = wins.exact_steps
    info = {**vals, "log": log, "windows": len(log), "exact_steps": exact}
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
    sizes = "/".join(str(h) for h in sorted({e["nodes"] for e in log}))
    how = "one solve" if len(log) == 1 else f"{len(log)} windows of {sizes} steps"
    if settings["method"] == "splice":
        how = f"exact following on {exact} steps and {len(log)} windows of {sizes or 0} steps"
    return PlanResult(
        success=True,
        status=PlanStatus.OPTIMAL,
        message=f"tracked {n} steps in {how}",
        duration=n * platform.dt,
        run=run,
        **totals,
    )
