"""Receding-horizon MPC on the spherical ICM with wheel limits, and the PID fallback.

Each control period :class:`MPCController` solves the optimal-control problem of
:mod:`icmplan.ocp` from the measured wheel state (which equals the previous setpoint when the
modules executed it exactly) for the command held over the horizon, or previewed where the
scenario knows the future, warm-started from the previous solution shifted by one period
(IPOPT, the default, with its barrier parameter held at ``MPCSettings.barrier`` so that the
shifted plan is a centred start: :func:`icmplan.ocp.ipopt_receding`). It sends the first
node: steering angles and speeds that agree on one ICM and respect the steering-rate,
steering-acceleration, drive-speed (with the compensation term) and drive-acceleration limits.

With IPOPT the OCP bounds the steering and drive jerk too (``MPCSettings.jerk``), so the
setpoints are within every limit the Ruckig smoother knows and pass it unchanged.

When the solver reports failure or infeasibility, or the step reaches its time budget (the
solve runs in a thread the step stops waiting for at the deadline, ``MPCSettings.deadline``),
that step is marked ``Mode.FALLBACK`` and sends

* the last plan's next node, when the wheels executed the setpoints sent since that plan and
  the node is within the limits from the measured state: coordinated and jerk-limited like
  every node of the plan, so the wheels stay on one ICM and the next solve starts from a
  coordinated state (``info["fallback"] = "plan"``);
* otherwise the paper's PID output (:class:`~icmplan.controllers.pid.PIDController`) with its
  setpoints clipped to the limits relative to the measured state (``"pid"``). The next solves
  then open the OCP's coordination slacks, since the clipped PID setpoints may agree on no ICM.

The next step tries the optimiser again from the current state, warm-started from the late (or,
for the real-time iteration, the rejected) solution with its multipliers. After every optimiser
step the PID's output is re-seeded with the ICM sent (``sync``), so a PID fallback continues
without a bump.

A deadband with hysteresis holds the wheels at a command that is only noise around zero: a
command whose scaled twist is below ``deadband`` is treated as zero until it exceeds
``deadband_exit``; at a zero command the optimiser brakes and holds the steering.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
import weakref
from collections.abc import Mapping
from concurrent.futures import Future, wait
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np

from icmplan.controllers.pid import PIDController, PIDSettings
from icmplan.errors import InputError
from icmplan.kinematics import wheel_direction, wheel_setpoints
from icmplan.limits import clip_setpoints
from icmplan.ocp import (
    OCP,
    Guess,
    OCPResult,
    OCPSpec,
    Parametrisation,
    SolveStatus,
    Terminal,
    Weights,
    ipopt_receding,
)
from icmplan.platform import Platform
from icmplan.state import WITHIN_LIMITS, Mode, Setpoint, WheelState

__all__ = ["MPC_WEIGHTS", "SOLVERS", "MPCController", "MPCSettings", "MPCSolver", "Prediction"]

MPCSolver = Literal["ipopt", "fatrop", "sqpmethod", "rti"]
#: How the MPC predicts the command over its horizon when it has no preview.
Prediction = Literal["hold", "extrapolate"]
#: Values of ``MPCSettings.solver``.
SOLVERS: tuple[str, ...] = ("ipopt", "fatrop", "sqpmethod", "rti")
_PREDICTIONS = ("hold", "extrapolate")
_TERMINALS = ("none", "steer_stop", "rest")
_PARAMETRISATIONS = ("unit", "spherical")

#: The MPC's cost weights: tracking, node 0's weighted 30x (the command answered in the period
#: it is given); no steering-rate and next to no acceleration penalties (the jerk rows keep
#: the plan smooth, and those penalties traded tracking for smaller rates, most at tight
#: steering limits); the lateral term on a moving wheel's steering, which settles the 90° step
#: (notes/mpc.md, seventh session).
MPC_WEIGHTS = Weights(steer_accel=1e-5, steer_rate=0.0, lateral=3e-2, track_first=30.0)

#: Relative tolerance on the limits when checking the optimiser's first node; beyond it the step
#: is treated as a solver failure (the run file's violation threshold is 1e-6).
_CHECK_RTOL = 1e-7
#: A solved first node whose coordination violation (OCP.first_node_violation; m/s, or m/s
#: per unit rho) exceeds this was not coordinated yet: the next solve stays soft.
_COORD_TOL = 1e-9
#: SQP steps of a real-time-iteration solve that starts off its plan.
_RTI_RECOVERY = 4
#: IPOPT's own time limit as a share of the budget: it looks at the clock once per iteration,
#: so the rest of the budget is left for the iteration it is in (1.5-5 ms at N = 20) and the
#: step's checks; a solve stopped there is used if its first node is coordinated (_node).
_IPOPT_TIME_SHARE = 0.65
#: Time kept for the fallback when the step waits for its solve in the solve thread, ms: the
#: PID step and the clip (well under 0.5 ms).
_FALLBACK_RESERVE_MS = 1.0
#: The wheels are taken to have executed the last setpoint when they are within this of it
#: (rad, m/s); then the last plan's next node is a feasible, coordinated fallback.
_ON_PLAN_TOL = 1e-9
#: A plan node whose angles (rad) and speeds (m/s) are within this of its ICM's is put on it
#: exactly (MPCController._node); further, it is not coordinated.
_PROJECT_TOL = 1e-5
#: Up to this (rad, m/s) from its ICM, the first node of a solve stopped at its time limit
#: leaves the next solve hard (MPCController._near_iterate).
_NEAR_TOL = 1e-3
#: A command changing faster than this many times the drive acceleration (scaled twist, m/s²)
#: is a jump: ``predict="extrapolate"`` holds it.
_JUMP = 2.0


@dataclass
class _Plan:
    """The nodes of the last solved plan, and the index of the next node not yet sent."""

    steer: np.ndarray
    speed: np.ndarray
    rho: np.ndarray
    direction: np.ndarray
    icm: np.ndarray
    next: int = 1


class _SolveThread:
    """A daemon thread that runs the MPC's solves, so that a step stops waiting at its
    deadline: a CasADi call cannot be interrupted, and IPOPT looks at its time limit once per
    iteration only (one iteration of a large platform takes longer than a period). CasADi
    releases the GIL while it solves. One solve at a time: the OCP's buffers are its own."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue[tuple[Any, Future[Any]] | None] = queue.SimpleQueue()
        threading.Thread(target=self._run, name="icmplan-mpc-solve", daemon=True).start()

    def _run(self) -> None:
        while (job := self._jobs.get()) is not None:
            fn, fut = job
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(fn())
                except BaseException as exc:  # handed to the waiting step
                    fut.set_exception(exc)

    def submit(self, fn: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        self._jobs.put((fn, fut))
        return fut

    def close(self) -> None:
        self._jobs.put(None)


def _bad(what: str) -> InputError:
    return InputError(f"controller 'mpc': {what}")


def _number(name: str, value: Any, *, positive: bool = False, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and not value > 0) or (not positive and value < 0):
        need = "positive" if positive else "non-negative"
        tail = " or None" if allow_none else ""
        raise _bad(f"{name} must be a finite {need} number{tail}, got {value!r}")


def _weights(value: Any) -> Weights:
    if isinstance(value, Weights):
        w = value
    elif isinstance(value, Mapping):
        known = {f.name for f in fields(Weights)}
        unknown = sorted(set(value) - known)
        if unknown:
            raise _bad(f"unknown weights {unknown} (known: {', '.join(sorted(known))})")
        w = replace(MPC_WEIGHTS, **dict(value))
    else:
        raise _bad(f"weights must be a Weights or a dict of its fields, got {value!r}")
    for f in fields(Weights):
        _number(f"weights.{f.name}", getattr(w, f.name))
    return w


@dataclass(frozen=True)
class MPCSettings:
    """Settings of the MPC (all JSON-serialisable; ``make_controller("mpc", p, **fields)``).

    Attributes
    ----------
    horizon : int
        Nodes N of the OCP (N·dt seconds ahead).
    solver : "ipopt" | "fatrop" | "sqpmethod" | "rti"
        NLP solver; IPOPT is the default and the reference. ``sqpmethod`` is Gauss-Newton SQP
        with HPIPM (:data:`icmplan.ocp.SQP_DEFAULTS`) iterated to convergence; ``rti`` is the
        fastest option, its real-time iteration (one SQP step per period from the shifted
        plan, ``OCPSpec(rti=True)``). The same OCP and constraints; a step not solved (for
        ``rti``: whose first node misses its constraints) falls back to the PID like any
        other.
    rti_steps : int
        SQP steps an ``rti`` solve may take until its first node is accepted
        (``OCPSpec.rti_steps``); 1 is the pure real-time iteration.
    budget_ms : float or None
        Time budget of one step, ms; None = the control period. IPOPT is stopped at it (its
        ``max_wall_time``, or ``max_cpu_time`` with ``budget_clock="cpu"``, less the step's own
        overhead); a step over it falls back.
    budget_clock : "wall" | "cpu"
        What the budget is measured in: wall time (a robot's deadline) or the CPU time of the
        thread running the step (``time.thread_time``), which parallel runs on a loaded machine
        do not inflate (``icmplan sweep`` uses it). ``solve_ms`` stays wall time either way.
    deadline : bool
        With the wall clock: solve in a separate thread and stop waiting at the budget (less
        ``_FALLBACK_RESERVE_MS``), so that every step returns within it even when one solver
        iteration takes longer; the late solve finishes in the background and warm-starts a
        later step, and no new solve starts before it has (those steps fall back). False
        solves in the calling thread (the budget then bounds IPOPT's iterations only).
    jit : bool
        Compile the NLP functions with the C compiler (needs gcc; see :class:`OCPSpec`).
    preview : bool
        Use the previewed commands the simulator gives (``icmplan sim --preview`` or
        ``--reference``). Off by default: a command stream's future is unknown on a robot.
    predict : "hold" | "extrapolate"
        Without preview: the command held over the horizon, or (the default) extrapolated
        along its recent rate of change, decaying with ``predict_tau``; a jump (faster than
        twice the drive acceleration) is held.
    predict_tau : float
        Decay time of the extrapolated rate, s.
    weights : Weights or dict
        Cost weights (:class:`icmplan.ocp.Weights`); a dict gives fields over
        :data:`MPC_WEIGHTS`.
    jerk : bool
        Bound the steering and drive jerk in the OCP (``OCPSpec.jerk``, from the wheels'
        measured accelerations), so that the setpoints satisfy every limit the Ruckig smoother
        enforces and it passes them on unchanged (``SmoothingSettings.pass_within``). IPOPT
        only: ``rti``, ``sqpmethod`` and ``fatrop`` plan without jerk rows (with the
        accelerations as stage states, HPIPM's structure, an RTI step took 28 times longer),
        and Ruckig then shapes their setpoints. False gives the OCP without jerk rows.
    jerk_margin : float
        Fraction of the jerk limits the OCP plans with (``OCPSpec.jerk_scale``; the limits
        themselves are checked and clipped). 1 by default; below 1 only leaves a margin.
    lateral_accel : float or None
        Hard bound on ``|v·steer_rate|``, m/s² (None: cost term only).
    terminal : "none" | "steer_stop" | "rest"
        Terminal condition of the OCP.
    parametrisation : "unit" | "spherical"
    deadband, deadband_exit : float
        Hysteresis on the command's |t*|, m/s: below ``deadband`` it is zero until it exceeds
        ``deadband_exit``.
    barrier : float or None
        IPOPT only: its barrier parameter is held at this value
        (:func:`icmplan.ocp.ipopt_receding`), so that each solve warm-starts from a centred
        plan; None drives it to zero (the exact optimum).
    options : dict
        Solver options, over the defaults of :mod:`icmplan.ocp` (and over ``barrier``'s).
    pid : dict
        Settings of the fallback PID (fields of :class:`PIDSettings`).
    """

    horizon: int = 20
    solver: MPCSolver = "ipopt"
    rti_steps: int = 2
    budget_ms: float | None = None
    budget_clock: Literal["wall", "cpu"] = "wall"
    jit: bool = False
    preview: bool = False
    predict: Prediction = "extrapolate"
    predict_tau: float = 0.3
    weights: Weights = MPC_WEIGHTS
    deadline: bool = True
    jerk: bool = True
    jerk_margin: float = 1.0
    lateral_accel: float | None = None
    terminal: Terminal = "none"
    parametrisation: Parametrisation = "unit"
    deadband: float = 0.005
    deadband_exit: float = 0.01
    barrier: float | None = 1e-4
    options: Mapping[str, Any] = field(default_factory=dict)
    pid: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise _bad(f"horizon must be an integer ≥ 1, got {self.horizon!r}")
        if self.solver not in SOLVERS:
            raise _bad(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if (
            isinstance(self.rti_steps, bool)
            or not isinstance(self.rti_steps, int)
            or (self.rti_steps < 1)
        ):
            raise _bad(f"rti_steps must be an integer ≥ 1, got {self.rti_steps!r}")
        _number("budget_ms", self.budget_ms, positive=True, allow_none=True)
        if self.budget_clock not in ("wall", "cpu"):
            raise _bad(f"budget_clock must be 'wall' or 'cpu', got {self.budget_clock!r}")
        _number("barrier", self.barrier, positive=True, allow_none=True)
        _number("lateral_accel", self.lateral_accel, positive=True, allow_none=True)
        _number("predict_tau", self.predict_tau, positive=True)
        _number("jerk_margin", self.jerk_margin, positive=True)
        if self.jerk_margin > 1.0:
            raise _bad(f"jerk_margin must be at most 1, got {self.jerk_margin!r}")
        _number("deadband", self.deadband)
        _number("deadband_exit", self.deadband_exit)
        for name in ("jit", "preview", "jerk", "deadline"):
            if not isinstance(getattr(self, name), bool):
                raise _bad(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.predict not in _PREDICTIONS:
            raise _bad(f"predict must be one of {', '.join(_PREDICTIONS)}, got {self.predict!r}")
        if self.terminal not in _TERMINALS:
            raise _bad(f"unknown terminal {self.terminal!r} (known: {', '.join(_TERMINALS)})")
        if self.parametrisation not in _PARAMETRISATIONS:
            raise _bad(f"unknown parametrisation {self.parametrisation!r}")
        if not (self.deadband <= self.deadband_exit):
            raise _bad("need 0 ≤ deadband ≤ deadband_exit")
        if not isinstance(self.options, Mapping) or not isinstance(self.pid, Mapping):
            raise _bad("options and pid must be tables (dicts)")
        object.__setattr__(self, "weights", _weights(self.weights))
        object.__setattr__(self, "options", dict(self.options))
        object.__setattr__(self, "pid", dict(self.pid))

    def solver_options(self) -> dict[str, Any]:
        """The OCP's solver options: ``options`` over, for IPOPT with a ``barrier``,
        :func:`icmplan.ocp.ipopt_receding`."""
        if self.solver == "ipopt" and self.barrier is not None:
            return {**ipopt_receding(self.barrier), **self.options}
        return dict(self.options)

    def ocp_spec(self, platform: Platform, deadline_s: float | None = None) -> OCPSpec:
        """The OCP these settings describe; ``deadline_s`` = IPOPT's time limit, in the
        budget's clock (``max_wall_time`` or ``max_cpu_time``)."""
        opts = self.solver_options()
        if deadline_s is not None and self.solver == "ipopt":
            key = "max_cpu_time" if self.budget_clock == "cpu" else "max_wall_time"
            opts.setdefault(key, deadline_s)
        return OCPSpec(
            platform,
            horizon=self.horizon,
            weights=self.weights,
            solver="sqpmethod" if self.solver == "rti" else self.solver,
            rti=self.solver == "rti",
            rti_steps=self.rti_steps,
            options=opts,
            parametrisation=self.parametrisation,
            lateral_accel=self.lateral_accel,
            terminal=self.terminal,
            jit=self.jit,
            jerk=self.jerk and self.solver == "ipopt",
            jerk_scale=self.jerk_margin,
        )


class MPCController:
    """Receding-horizon MPC with PID fallback (controller name ``mpc``).

    Parameters
    ----------
    platform : Platform
    settings : MPCSettings, optional
    """

    name = "mpc"

    def __init__(self, platform: Platform, settings: MPCSettings | None = None) -> None:
        self.platform = platform
        self.config = settings or MPCSettings()
        budget = self.config.budget_ms
        self.budget_ms = platform.dt * 1e3 if budget is None else float(budget)
        # IPOPT stops at its own time limit, well before the step's deadline (_run_solve).
        deadline = _IPOPT_TIME_SHARE * self.budget_ms * 1e-3
        try:
            self.ocp = OCP(self.config.ocp_spec(platform, deadline))
        except RuntimeError as exc:  # CasADi/IPOPT reject an option (one line for the user)
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            raise _bad(f"the solver rejected its options: {lines[-1] if lines else exc}") from None
        self.preview_steps = self.config.horizon if self.config.preview else 0
        try:
            self.pid = PIDController(platform, PIDSettings(**self.config.pid))
        except TypeError as exc:
            raise InputError(f"controller 'mpc': bad pid settings: {exc}") from None
        self._thread: _SolveThread | None = None
        self._late: tuple[Future[OCPResult], int] | None = None
        self._returned = 0.0  # perf_counter when the last step returned
        self._clear()
        self._warm_up()

    def _warm_up(self) -> None:
        """A soft and a hard solve at rest, discarded: the solver's first call allocates its
        workspace (~15 ms at N = 20, more than the budget), which a controller pays before its
        loop."""
        rest = WheelState.at_rest(self.platform)
        zero = np.zeros((self.config.horizon, 3))
        self.ocp.solve(rest, zero, soft=True)
        self.ocp.solve(rest, zero, soft=False)

    def _clear(self) -> None:
        """The per-run state: no plan yet, deadband holding, the first solve soft."""
        self._guess: Guess | None = None
        self._hold = True
        self._seeded = False
        self._seed_stayed = False
        self._soft = True
        self.last_result: OCPResult | None = None
        self._last_rate: np.ndarray | None = None
        self._last_cmd: np.ndarray | None = None
        self._cmd_rate = np.zeros(3)
        self._plan: _Plan | None = None
        self._sent: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ interface
    def reset(self, state: WheelState) -> None:
        """Start a run from ``state``; the first solve is soft unless the wheels stand still
        at angles that agree on an ICM."""
        if self._late is not None:  # a late solve of the last run: let it end, forget it
            with contextlib.suppress(Exception):
                self._late[0].result()
            self._late = None
        self.pid.reset(state)
        self._clear()
        _, disagreement = wheel_direction(self.platform, state.steer)
        still = not np.any(np.asarray(state.speed)) and not np.any(np.asarray(state.steer_rate))
        self._soft = not (still and disagreement <= _COORD_TOL)
        self._last_rate = np.asarray(state.steer_rate, float).copy()

    def _measured_accel(self, state: WheelState) -> np.ndarray:
        """The wheels' current steering acceleration, from the measured rates of this step and
        the last (0 at the first step): the real state, whatever the smoother did."""
        rate = np.asarray(state.steer_rate, float)
        prev = self._last_rate
        self._last_rate = rate.copy()
        if prev is None or prev.shape != rate.shape:
            return np.zeros_like(rate)
        return (rate - prev) / self.platform.dt

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        self._collect_late()
        sp = self._step(t, command, state, preview)
        self._returned = time.perf_counter()
        return sp

    def _step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None
    ) -> Setpoint:
        t0 = time.perf_counter()
        cpu = self.config.budget_clock == "cpu"
        c0 = time.thread_time() if cpu else t0
        n = self.config.horizon
        acc = self._measured_accel(state)
        cmds = self._commands(command, preview, n)
        res: OCPResult | None = None
        if self._late is not None:
            reason = "budget: the previous solve is still running"
        else:
            guess = self._warm_start(state, cmds)
            # After a PID fallback (or from an unknown initial state) the wheels may agree on
            # no ICM: let the OCP restore coordination through its penalised slacks instead of
            # being infeasible (OCPSpec.slip_penalty). A real-time iteration off its plan needs
            # a few SQP steps before the first node is coordinated again.
            soft = self._soft
            # A real-time iteration from a cold or rejected start needs a few SQP steps.
            recover = soft or self._plan is None or self._plan.next > 1

            def solve() -> OCPResult:
                return self.ocp.solve(
                    state,
                    cmds,
                    guess,
                    soft=soft,
                    rti_steps=_RTI_RECOVERY if recover else None,
                    steer_accel=acc,
                )

            res, reason = self._run_solve(solve, t0)
        if res is not None:
            self.last_result = res
            if self._seeded:
                self._seed_stayed = bool(np.max(np.abs(res.rho)) < 1e-4)
                self._seeded = False
            steer, speed = res.steer[0], res.speed[0]
            coordinated = False
            if res.success or res.code is SolveStatus.TIME_LIMIT:
                # The first node put exactly on its ICM; a solve stopped at its time limit is
                # used only so. A soft solve still restoring the coordination sends its own.
                plan = _Plan(res.steer, res.speed, res.rho, res.direction, res.icm, next=0)
                node = self._node(plan, 0)
                if node is not None and not self._check(*node, state, acc):
                    (steer, speed), coordinated = node, True
                elif res.success:
                    reason = self._check(steer, speed, state, acc)
                else:
                    reason = f"solver: {res.status} (first node not coordinated)"
            else:
                reason = f"solver: {res.status}"
            elapsed = (time.thread_time() - c0 if cpu else time.perf_counter() - t0) * 1e3
            if not reason and elapsed > self.budget_ms:
                reason = f"budget: {elapsed:.2f} ms > {self.budget_ms:.2f} ms"
        if reason:
            return self._fallback_step(t, cmds[0], state, acc, res, reason, t0)
        assert res is not None
        self._guess = self.ocp.shift(res.guess)
        # A soft solve from uncoordinated wheels restores coordination over a few steps (the
        # steering acceleration limit): until its first node is coordinated, the next solve
        # must be soft too, else it is infeasible and falls back again.
        self._soft = not coordinated and self.ocp.first_node_violation(res) > _COORD_TOL
        steer, speed = self._clip(steer, speed, state, acc)
        plan.next = 1
        self._plan = None if self._soft else plan
        self._sent = (steer, speed)
        icm = res.icm[0].copy()
        self.pid.sync(icm)
        ms = (time.perf_counter() - t0) * 1e3
        info = {
            "status": res.status,
            "code": res.code.value,
            "iterations": res.iterations,
            "solve_ms": res.solve_ms,
            WITHIN_LIMITS: self.ocp.spec.jerk,
        }
        return Setpoint(steer, speed, icm, Mode.OPTIMISER, ms, info)

    def _node(
        self, plan: _Plan, k: int, tol: float = _PROJECT_TOL
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Node ``k`` of ``plan`` put exactly on its ICM: the wheel angles and speeds of
        :func:`icmplan.kinematics.wheel_setpoints` for the node's ``rho·u``, on the branch of
        the plan's angles. The solver meets the coordination to its tolerance (1e-9) when it
        converges and to about 1e-7 when stopped at its time limit; None when the plan's
        angles or speeds are further than ``tol`` from the ICM's (not coordinated)."""
        u = plan.direction[k]
        nu = float(np.linalg.norm(u))
        if not (math.isfinite(nu) and nu > 0.0):
            return None
        u = u / nu
        icm = np.array([1.0, math.atan2(u[1], u[0]), math.atan2(u[2], math.hypot(u[0], u[1]))])
        steer, unit_speed = wheel_setpoints(self.platform, icm, plan.steer[k])
        speed = plan.rho[k] * np.asarray(unit_speed)
        gap = max(np.max(np.abs(steer - plan.steer[k])), np.max(np.abs(speed - plan.speed[k])))
        return (np.asarray(steer), speed) if gap <= tol else None

    def _run_solve(self, solve: Any, t0: float) -> tuple[OCPResult | None, str]:
        """Run ``solve``: in the calling thread with the CPU clock, else in the solve thread,
        waited for until the step's deadline (the budget less what the fallback needs). A
        solve still running then is left to finish (IPOPT stops at its own time limit soon
        after); its result only warm-starts a later step (:meth:`_collect_late`)."""
        if self.config.budget_clock == "cpu" or not self.config.deadline:
            return solve(), ""
        if self._thread is None:
            self._thread = _SolveThread()
            weakref.finalize(self, self._thread.close)
        fut = self._thread.submit(solve)
        wait = self.budget_ms - _FALLBACK_RESERVE_MS - (time.perf_counter() - t0) * 1e3
        try:
            return fut.result(timeout=max(wait, 0.0) * 1e-3), ""
        except TimeoutError:
            self._late = (fut, 0)
            return None, f"budget: no solution at the deadline ({self.budget_ms:g} ms)"

    def _collect_late(self) -> None:
        """A late solve that has finished since: its plan, shifted to now, warm-starts the
        next solve.

        A loop paced at the control period gives a late solve the rest of the period to
        finish; the simulator calls the steps back to back, so a late solve is first waited
        for until one period after the last step returned (that wait is not the step's)."""
        if self._late is None:
            return
        fut, age = self._late
        idle = self.platform.dt - (time.perf_counter() - self._returned)
        if idle > 0.0 and not fut.done():
            wait([fut], timeout=idle)
        if not fut.done():
            self._late = (fut, age + 1)
            return
        self._late = None
        try:
            res = fut.result()
        except Exception:  # a failed late solve only loses its warm start
            return
        if res.success or res.code is SolveStatus.TIME_LIMIT:
            self._guess = self.ocp.shift(res.guess, age + 1)

    def _fallback_step(
        self,
        t: float,
        command: np.ndarray,
        state: WheelState,
        acc: np.ndarray,
        res: OCPResult | None,
        reason: str,
        t0: float,
    ) -> Setpoint:
        """A step without a new solution (``reason``): the previous plan's next node when the
        wheels executed that plan so far and the node is within the limits from the measured
        state (coordinated, like every node of the plan), else the PID's output clipped to the
        limits. Both are ``Mode.FALLBACK``; between them, a solve stopped at its time limit
        whose first node is nearly coordinated sends that (:meth:`_near_iterate`).

        The next solve starts from this step's late (or stopped at the budget) solution or
        rejected real-time iteration shifted, which converges over the following steps (the
        last plan shifted, a feasible start when its node was sent, is one for the old
        command: after a command step the solves started from it all ran late).
        The multipliers are kept: without them (the active-set guess) IPOPT needs ~10 more
        iterations, and the next step is late too (notes/mpc.md)."""
        info: dict[str, Any] = {"reason": reason}
        if res is not None:
            info.update(status=res.status, code=res.code.value, iterations=res.iterations)
        node = self._plan_node(state, acc)
        if node is not None:
            info["fallback"] = "plan"
        elif res is not None and res.code is SolveStatus.TIME_LIMIT:
            node = self._near_iterate(res, state, acc)
            info["fallback"] = "iterate"
        usable = res is not None and (
            res.success
            or res.code is SolveStatus.TIME_LIMIT
            or (self.ocp.spec.rti and res.iterations > 0)
        )
        if usable:
            assert res is not None
            self._guess = self.ocp.shift(res.guess)
        elif self._guess is not None:
            self._guess = self.ocp.shift(self._guess)
        if node is not None:
            steer, speed, icm = node
        else:
            self._plan = None
            self._soft = True
            sp = self._pid_step(t, command, state, acc)
            steer, speed, icm = sp.steer, sp.speed, sp.icm
            info["fallback"] = "pid"
        self._sent = (steer, speed)
        info[WITHIN_LIMITS] = self.ocp.spec.jerk  # clipped with the jerk windows too
        ms = (time.perf_counter() - t0) * 1e3
        return Setpoint(steer, speed, icm, Mode.FALLBACK, ms, info)

    def _near_iterate(
        self, res: OCPResult, state: WheelState, acc: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The first node of a solve stopped at its time limit, clipped to the limits (an
        interior-point iterate meets its bounds, not yet all its rows). Within ``_NEAR_TOL``
        of its ICM it is off by far less than the one-step reach of the jerk bound and the
        next solve stays hard; further, the next solve is soft. Either way the next solve
        continues from this iterate with the wheels where it put them and converges over the
        following steps, where a PID step clipped wheel by wheel would start every solve from
        wheels its plan does not know. None if the iterate is not finite."""
        plan = _Plan(res.steer, res.speed, res.rho, res.direction, res.icm, next=0)
        raw_s, raw_v = res.steer[0], res.speed[0]
        if not (np.all(np.isfinite(raw_s)) and np.all(np.isfinite(raw_v))):
            return None
        steer, speed = self._clip(raw_s, raw_v, state, acc)
        moved = max(np.max(np.abs(steer - raw_s)), np.max(np.abs(speed - raw_v)))
        if moved > _NEAR_TOL or self._node(plan, 0, _NEAR_TOL) is None:
            self._soft = True
        icm = res.icm[0].copy()
        self.pid.sync(icm)
        self._plan = None
        return steer, speed, icm

    def _plan_node(
        self, state: WheelState, acc: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The last plan's next node, clipped exactly, if the wheels are where the last
        setpoint sent them and the node is within every limit from there; else None."""
        plan, sent = self._plan, self._sent
        if plan is None or sent is None or plan.next >= len(plan.steer):
            return None
        if not (
            np.allclose(state.steer, sent[0], rtol=0.0, atol=_ON_PLAN_TOL)
            and np.allclose(state.speed, sent[1], rtol=0.0, atol=_ON_PLAN_TOL)
        ):
            return None
        k = plan.next
        node = self._node(plan, k)
        if node is None or self._check(*node, state, acc):
            return None
        plan.next += 1
        steer, speed = self._clip(*node, state, acc)
        icm = plan.icm[k].copy()
        self.pid.sync(icm)
        return steer, speed, icm

    def settings(self) -> dict[str, Any]:
        d = asdict(self.config)
        d["weights"] = asdict(self.config.weights)
        d["budget_ms"] = self.budget_ms
        return d

    def __repr__(self) -> str:
        c = self.config
        return (
            f"MPCController(platform={self.platform.name!r}, horizon={c.horizon}, "
            f"solver={c.solver!r}, budget_ms={self.budget_ms:g}, jit={c.jit})"
        )

    # ------------------------------------------------------------------ helpers
    def _commands(self, command: np.ndarray, preview: np.ndarray | None, n: int) -> np.ndarray:
        c = np.asarray(command, dtype=float).reshape(3)
        dt = self.platform.dt
        if self._last_cmd is not None:
            self._cmd_rate = (c - self._last_cmd) / dt
            # A jump is not a rate: a command that changes faster than the base can follow
            # (scaled, beyond _JUMP times the drive acceleration) is held, not extrapolated.
            jump = np.linalg.norm(self._cmd_rate * np.array([1.0, 1.0, self.platform.d_max]))
            if not jump <= _JUMP * self.platform.limits.drive_accel:
                self._cmd_rate = np.zeros(3)
        self._last_cmd = c.copy()
        previewed = preview is not None and self.config.preview and len(preview) > 0
        if previewed:
            rows = np.asarray(preview, dtype=float).reshape(-1, 3)[:n].copy()
            rows[0] = c
            if len(rows) < n:
                rows = np.vstack([rows, np.repeat(rows[-1:], n - len(rows), axis=0)])
        elif self.config.predict == "extrapolate":
            # The recent rate of change, decaying: sum_{i=1..k} q^i·dt with q = exp(−dt/tau).
            q = math.exp(-dt / self.config.predict_tau)
            k = np.arange(n, dtype=float)
            gain = dt * q * (1.0 - q**k) / (1.0 - q)
            rows = c[None] + gain[:, None] * self._cmd_rate[None]
            ok = np.all(np.isfinite(rows), axis=1)
            rows[~ok] = c
        else:
            rows = np.repeat(c[None], n, axis=0)
        scale = np.array([1.0, 1.0, self.platform.d_max])
        mag = np.linalg.norm(rows * scale, axis=1)
        cfg = self.config
        # Hysteresis on the current command; previewed rows use the entry threshold.
        if self._hold and mag[0] > cfg.deadband_exit:
            self._hold = False
        elif not self._hold and mag[0] < cfg.deadband:
            self._hold = True
        small = mag < (cfg.deadband_exit if self._hold else cfg.deadband)
        if self._hold:
            small[0] = True
            if not previewed:  # noise is not extrapolated out of the deadband
                small[:] = True
        rows[small] = 0.0
        return rows

    def _warm_start(self, state: WheelState, cmds: np.ndarray) -> Guess | None:
        g = self._guess
        if g is None:
            return None  # the OCP seeds toward the command
        scale = np.array([1.0, 1.0, self.platform.d_max])
        moving = np.linalg.norm(cmds * scale, axis=1) > 0.0
        if not np.any(moving):
            self._seed_stayed = False
            return g
        rho = g.x[self.ocp.layout.rho]
        if float(np.max(np.abs(rho))) < 1e-4 and (moving[0] or not self._seed_stayed):
            # From rest the cost has a saddle in the ICM direction: seed toward the command.
            # When only previewed motion is ahead and the seeded optimum stayed at rest, don't
            # seed again (a cold start every step) until the motion is commanded now.
            self._seeded = True
            return self.ocp.guess_hold(state, cmds)
        return g

    def _check(
        self, steer: np.ndarray, speed: np.ndarray, state: WheelState, acc0: np.ndarray
    ) -> str:
        """Empty when the setpoint is within the limits from ``state`` (to _CHECK_RTOL), else
        a reason."""
        lim = self.platform.limits
        dt = self.platform.dt
        rate = (steer - state.steer) / dt
        acc = (rate - state.steer_rate) / dt
        dacc = (speed - state.speed) / dt
        tol = 1.0 + _CHECK_RTOL
        checks: tuple[tuple[np.ndarray, float, str], ...] = (
            (np.abs(rate), lim.steer_rate, "steer rate"),
            (np.abs(acc), lim.steer_accel, "steer accel"),
            (np.abs(speed), lim.drive_speed, "drive speed"),
            (np.abs(dacc), lim.drive_accel, "drive accel"),
        )
        if self.ocp.spec.jerk:
            checks += (
                (np.abs(acc - acc0) / dt, lim.steer_jerk, "steer jerk"),
                (np.abs(dacc - state.speed_rate) / dt, lim.drive_jerk, "drive jerk"),
            )
        for value, bound, what in checks:
            if not np.all(np.isfinite(value)) or float(np.max(value)) > bound * tol:
                return f"limits: {what} {float(np.max(value)):.6g} > {bound:g}"
        return ""

    def _clip(
        self, steer: np.ndarray, speed: np.ndarray, state: WheelState, acc0: np.ndarray
    ) -> tuple[Any, Any]:
        """Setpoints clipped exactly to the limits relative to the measured state.

        For an optimiser step this moves them by at most the solver's tolerance; for the
        fallback it is what keeps the PID's setpoints feasible
        (:func:`icmplan.limits.clip_setpoints`: the drive-motor bound with its compensation too).
        """
        jerk = acc0 if self.ocp.spec.jerk else None
        return clip_setpoints(self.platform, state, steer, speed, steer_accel=jerk)

    def _pid_step(
        self, t: float, command: np.ndarray, state: WheelState, acc0: np.ndarray
    ) -> Setpoint:
        """The paper's PID step, clipped to the limits from the measured state."""
        sp = self.pid.step(t, command, state)
        steer, speed = self._clip(sp.steer, sp.speed, state, acc0)
        if not (np.all(np.isfinite(steer)) and np.all(np.isfinite(speed))):
            steer, speed = state.steer.copy(), np.zeros_like(state.speed)
        icm = np.asarray(sp.icm, float)
        if not np.all(np.isfinite(icm)):
            icm = np.zeros(3)
        return Setpoint(steer, speed, icm, Mode.FALLBACK, 0.0, {})
