"""Receding-horizon MPC on the spherical ICM with wheel limits, and the PID fallback.

Each control period :class:`MPCController` solves the optimal-control problem of
:mod:`icmplan.ocp` from the measured wheel state (which equals the previous setpoint when the
modules executed it exactly) for the command held over the horizon, or previewed where the
scenario knows the future, warm-started from the previous solution shifted by one period
(IPOPT, the default, with its barrier parameter held at ``MPCSettings.barrier`` so that the
shifted plan is a centred start: :func:`icmplan.ocp.ipopt_receding`). It sends the first
node: steering angles and speeds that agree on one ICM and respect the steering-rate,
steering-acceleration, drive-speed (with the compensation term) and drive-acceleration limits.

Where the wheels can follow the command exactly -- exact following of the predicted (or
previewed) commands over the whole horizon is within every limit from the measured state,
jerk included, with room to brake after it (``MPCSettings.exact``, :meth:`MPCController._exact`)
-- the step sends those exact setpoints (zero tracking error) instead of the plan's first node,
which trades the current command against the plan's regularisers (a residual of 0.3-2 mm/s on
commands a greedy setpoint generator follows exactly). The solve still runs: its plan is the
warm start for the steps where the command cannot be followed.

With IPOPT the OCP bounds the steering and drive jerk too (``MPCSettings.jerk``), so the
setpoints are within every limit the Ruckig smoother knows and pass it unchanged.

When the solver reports failure or infeasibility, or the step reaches its time budget (the
solve runs in a thread the step stops waiting for at the deadline, ``MPCSettings.deadline``),
that step is marked ``Mode.FALLBACK`` and sends

* the exact setpoints, when the command can be followed exactly as above
  (``info["fallback"] = "exact"``);
* at rest, or next to it (stopping them within every limit in one step), the wheels held
  where they are (``"hold"``): a solve stopped at its time limit from rest is not sent
  either, since its first node would leave rest on a path the next solves, restarted every
  period with two IPOPT iterations each, do not converge from;
* the last plan's next node, when the wheels executed the setpoints sent since that plan and
  the node is within the limits from the measured state: coordinated and jerk-limited like
  every node of the plan, so the wheels stay on one ICM and the next solve starts from a
  coordinated state (``info["fallback"] = "plan"``);
* otherwise the paper's PID output (:class:`~icmplan.controllers.pid.PIDController`) with its
  setpoints clipped to the limits relative to the measured state (``"pid"``). The next solves
  then open the OCP's coordination slacks, since the clipped PID setpoints may agree on no ICM.

The next step tries the optimiser again from the current state, warm-started from the late (or,
for the real-time iteration, the rejected) solution with its multipliers -- as it is, not
shifted, when the wheels were held at rest where it started. At rest every solve, and after
``_PLAN_STEPS_BEFORE_LONG`` plan nodes in a row the next one, is a **long** one (IPOPT's
time limit at ``_LONG_PERIODS`` budgets, in the solve thread; the step waits for it until its
deadline, then the steps keep holding or following the plan): at rest from the current state;
on a plan from the state its next ``_LONG_PERIODS`` nodes put the wheels in, for the commands
predicted from then. Its result warm-starts the regular solve of the step the wheels get there,
and a converged plan from there is the fallback plan from then on. (Restarted each period, a
solve from rest toward a new ICM got two iterations and never converged: notes/mpc.md,
eleventh session.) Only with IPOPT (``deadline``); with ``budget_clock="cpu"`` only at rest,
in the caller's thread: that step overruns its budget and holds the wheels. A start from rest
toward a new ICM starts from :meth:`~icmplan.ocp.OCP.guess_turn` (the wheels turned along the
great circle to the command's ICM within the steering limits), solved with IPOPT's own initial
multipliers: 7-12 iterations on eight captured starts, against 9-35 from the wheels held
(notes/mpc.md, fourteenth session).

After every optimiser step the PID's output is re-seeded with the ICM sent (``sync``), so a
PID fallback continues without a bump.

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
from collections.abc import Callable
from concurrent.futures import Future, wait
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from icmplan.controllers.mpc_settings import (
    MPC_WEIGHTS,
    RTI_WEIGHTS,
    SOLVERS,
    MPCSettings,
    MPCSolver,
    Prediction,
    setting_error,
)
from icmplan.controllers.pid import PIDController, PIDSettings
from icmplan.errors import InputError
from icmplan.exact import follow, state_after
from icmplan.kinematics import wheel_direction, wheel_setpoints
from icmplan.limits import clip_setpoints
from icmplan.ocp import (
    OCP,
    Guess,
    OCPResult,
    SolveStatus,
)
from icmplan.platform import Platform
from icmplan.state import WITHIN_LIMITS, Mode, Setpoint, WheelState

__all__ = [
    "MPC_WEIGHTS",
    "RTI_WEIGHTS",
    "SOLVERS",
    "MPCController",
    "MPCSettings",
    "MPCSolver",
    "Prediction",
]


#: Relative tolerance on the limits when checking the optimiser's first node; beyond it the step
#: is treated as a solver failure (the run file's violation threshold is 1e-6).
_CHECK_RTOL = 1e-7
#: A solved first node whose coordination violation (OCP.first_node_violation; m/s, or m/s
#: per unit rho) exceeds this was not coordinated yet: the next solve stays soft.
_COORD_TOL = 1e-9
#: The long solve (MPCController._long): IPOPT's time limit in budgets, and how many steps
#: ahead on the plan it starts. From rest a solve needed 9-35 iterations (up to 90 ms here)
#: from the wheels held, 7-12 (22 ms on average) from OCP.guess_turn; restarted every period
#: it got two and never converged.
_LONG_PERIODS = 6
#: Plan nodes sent in a row (solves that did not converge) before a long solve from the
#: plan's state ahead (MPCController._solve_ahead): the plan is for the command as it was,
#: a regular solve often converges on the next step, and following the plan meanwhile costs
#: tracking (fig10 0.066-0.070 m/s after one plan node against 0.056-0.058).
_PLAN_STEPS_BEFORE_LONG = 3
#: A first node that moves the wheels by more than this (rad, m/s) leaves rest.
_LEAVE_TOL = 1e-6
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
#: Solves that return a usable iterate, not converged: stopped at IPOPT's time limit, or
#: stalled (its search direction too small: at the barrier solution, the termination test
#: missed; 5-20 % of the warm solves at the barrier 1e-3 before ipopt_receding's tolerance
#: followed the barrier, rare since). Their first node is used when it is coordinated
#: (within _PROJECT_TOL) and within the limits.
_ITERATES = (SolveStatus.TIME_LIMIT, SolveStatus.STALLED)
#: A command changing faster than this many times the drive acceleration (scaled twist, m/s²)
#: is a jump: ``predict="extrapolate"`` holds it.
_JUMP = 2.0


def _direction_icm(u: np.ndarray, rho: float) -> np.ndarray:
    """The spherical ICM ``(rho, phi, theta)`` of the unit scaled-twist direction ``u``
    (paper eqs. 7-9)."""
    return np.array([rho, math.atan2(u[1], u[0]), math.atan2(u[2], math.hypot(u[0], u[1]))])


def _at_rest(state: WheelState) -> bool:
    """The wheels stand still: no steering rate, no speed, no drive acceleration (to
    _ON_PLAN_TOL). A setpoint that holds them there leaves the next step's state this one."""
    return bool(
        np.all(np.abs(state.steer_rate) <= _ON_PLAN_TOL)
        and np.all(np.abs(state.speed) <= _ON_PLAN_TOL)
        and np.all(np.abs(state.speed_rate) <= _ON_PLAN_TOL)
    )


def _same_state(a: WheelState, b: WheelState, dt: float) -> bool:
    """Two wheel states equal to the projection of a plan node onto its ICM (angles and
    speeds to _PROJECT_TOL, their rates to what that makes of a difference over ``dt``)."""
    tol, rate_tol = _PROJECT_TOL, 2.0 * _PROJECT_TOL / dt
    return bool(
        np.allclose(a.steer, b.steer, rtol=0.0, atol=tol)
        and np.allclose(a.speed, b.speed, rtol=0.0, atol=tol)
        and np.allclose(a.steer_rate, b.steer_rate, rtol=0.0, atol=rate_tol)
        and np.allclose(a.speed_rate, b.speed_rate, rtol=0.0, atol=rate_tol)
    )


def _stays(state: WheelState, steer: np.ndarray, speed: np.ndarray) -> bool:
    """The setpoint stops the wheels at their angles: the next step starts at rest there."""
    return bool(
        np.allclose(steer, state.steer, rtol=0.0, atol=_ON_PLAN_TOL)
        and np.all(np.abs(speed) <= _ON_PLAN_TOL)
    )


@dataclass
class _Plan:
    """The nodes of the last solved plan, and the index of the next node not yet sent."""

    steer: np.ndarray
    speed: np.ndarray
    rho: np.ndarray
    direction: np.ndarray
    icm: np.ndarray
    next: int = 1


#: How long closing a solve thread waits for its running solve, s (a solve ends at IPOPT's time
#: limit, a few budgets; this only keeps a solver that ignores it from hanging the exit).
_CLOSE_TIMEOUT_S = 10.0


class _SolveThread:
    """A daemon thread that runs the MPC's solves, so that a step stops waiting at its
    deadline: a CasADi call cannot be interrupted, and IPOPT looks at its time limit once per
    iteration only (one iteration of a large platform takes longer than a period). CasADi
    releases the GIL while it solves. One solve at a time: the OCP's buffers are its own.

    :meth:`close` (called when its controller is collected, and at exit) waits for the solve
    running then: a solve left running while its owner's objects are freed, or while the
    interpreter exits, runs on freed memory (a test run once died at exit with
    "malloc_consolidate(): invalid chunk size"; notes/mpc.md, thirteenth session)."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue[tuple[Any, Future[Any]] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="icmplan-mpc-solve", daemon=True)
        self._thread.start()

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
        """End the thread after its current solve, and wait for that (unless called from the
        thread itself, when its owner is collected there); IPOPT's time limit bounds the wait."""
        self._jobs.put(None)
        if threading.current_thread() is not self._thread:
            self._thread.join(_CLOSE_TIMEOUT_S)


def _overshoot(acc: np.ndarray, jerk: float, dt: float) -> np.ndarray:
    """How far a rate (or speed) still moves while its acceleration ``acc`` is brought to zero
    at the jerk limit on the control grid: ``dt·Σ_{k=1..K} (|a| − k·J·dt)`` with ``K =
    ⌊|a|/(J·dt)⌋`` (the acceleration falls by ``J·dt`` a period and the last remainder, less
    than ``J·dt``, goes in one step), signed like ``acc``. Below the continuous
    ``a·|a|/(2·J)`` by about ``|a|·dt/2``: a jerk-limited plan brakes exactly like this."""
    mag = np.abs(acc)
    k = np.floor(mag / (jerk * dt))
    return np.sign(acc) * dt * (k * mag - jerk * dt * k * (k + 1) / 2.0)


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
        cpu_clock = self.config.budget_clock == "cpu"
        try:
            self.ocp = OCP(self.config.ocp_spec(platform, deadline))
        except RuntimeError as exc:  # CasADi/IPOPT reject an option (one line for the user)
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            raise setting_error(
                f"the solver rejected its options {self.config.options}: "
                f"{lines[-1] if lines else exc}"
            ) from None
        self.preview_steps = self.config.horizon if self.config.preview else 0
        try:
            self.pid = PIDController(platform, PIDSettings(**self.config.pid))
        except TypeError as exc:
            raise InputError(f"controller 'mpc': bad pid settings: {exc}") from None
        self._thread: _SolveThread | None = None
        # The long solve (every solve at rest, or ahead on the plan, _solve_ahead): IPOPT's
        # time limit at _LONG_PERIODS budgets. With the wall clock it runs in the solve thread
        # (a step never waits for it beyond its budget); with the CPU clock only at rest, in
        # the caller's thread: that step overruns its budget and holds the wheels, and the
        # next starts from its result (a second thread would compete with parallel cells).
        self._long: OCP | None = None
        # The long solver with IPOPT's own initial multipliers, for a start from rest seeded
        # with OCP.guess_turn (which has none): from zero multipliers IPOPT needed 88
        # iterations on eight captured starts, with its own 74 (notes/mpc.md, fourteenth
        # session).
        self._cold: OCP | None = None
        if self.config.solver == "ipopt" and self.config.deadline:
            long_s = _IPOPT_TIME_SHARE * _LONG_PERIODS * self.budget_ms * 1e-3
            key = "max_cpu_time" if cpu_clock else "max_wall_time"
            self._long = self.ocp.with_options({key: long_s})
            self._cold = self.ocp.with_options({key: long_s, "warm_start_init_point": "no"})
        # A solve running after its step: its future, the steps since, the state it starts
        # from, and the step (from its launch) whose state that is (0: the launch's; more: a
        # long solve ahead on the plan, _solve_ahead).
        self._late: tuple[Future[OCPResult], int, WheelState, int] | None = None
        self._returned = 0.0  # perf_counter when the last step returned
        self._angles: np.ndarray | None = None  # a plan's steering angles (set_reference_angles)
        self._clear()
        self._warm_up()

    def _warm_up(self) -> None:
        """A soft and a hard solve at rest, discarded: the solver's first call allocates its
        workspace (~15 ms at N = 20, more than the budget), which a controller pays before its
        loop. An option value the solver refuses only when it runs (IPOPT's
        ``Invalid_Option``) is an :class:`InputError` here, not a run of fallbacks."""
        rest = WheelState.at_rest(self.platform)
        zero = np.zeros((self.config.horizon, 3))
        try:  # an option refused here would make every step a fallback, silently
            self.ocp.solve(rest, zero, soft=True)
        except InputError as exc:
            raise setting_error(f"{exc}; options given: {self.config.options}") from None
        self.ocp.solve(rest, zero, soft=False)
        for ocp in (self._long, self._cold):
            if ocp is not None:
                ocp.solve(rest, zero, soft=False)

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
        self._on_plan = 0  # consecutive steps that sent the last plan's nodes

    # ------------------------------------------------------------------ interface
    def set_reference_angles(self, steer: np.ndarray | None) -> None:
        """Follow a plan's steering angles too (``icmplan sim --reference``): ``steer`` (n, W),
        rad, row k at ``t = k·dt``, or None. Exact following (:meth:`_exact`) then takes the
        plan's angle wherever the previewed twist leaves a wheel's angle free (a standstill,
        or the ICM on its steering axis) instead of holding the last one: a plan may turn
        its wheels at a standstill, and its twist does not show it. Beyond the last row the
        last angles are held; exact following near the plan's end is checked on the plan's
        own rows only (:meth:`_reference_ahead`). They stay set for later runs (``reset``)
        until set to None."""
        if steer is None:
            self._angles = None
            return
        a = np.asarray(steer, dtype=float)
        if a.ndim != 2 or a.shape[1] != self.platform.n_wheels or not np.all(np.isfinite(a)):
            raise InputError(
                f"reference angles must be finite, shape (n, {self.platform.n_wheels}), "
                f"got {a.shape}"
            )
        self._angles = a.copy()

    def _reference_ahead(self, t: float, n: int) -> tuple[np.ndarray | None, int]:
        """The reference angles of the ``n`` steps from ``t`` (the last row held past the
        plan's end; None without a reference), and how many of those steps the plan still
        has (``n`` without one, or from its end on).

        Past a plan's last row the preview holds its last twist, which the wheels need not be
        able to follow from where the plan leaves them: a plan may end in motion (its wheels
        turning, which the held twist would stop within a step). Following the plan's own
        rows exactly is what executes it, so only they are checked (``notes/planner.md``,
        nineteenth session)."""
        if self._angles is None or len(self._angles) == 0:
            return None, n
        k = max(0, round(t / self.platform.dt))
        rows = self._angles[min(k, len(self._angles) - 1) : k + n]
        left = len(self._angles) - k
        angles = np.vstack([rows, np.repeat(rows[-1:], n - len(rows), 0)])
        return angles, min(n, left) if left > 0 else n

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
        self._collect_late(state)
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
        previewed = self._previewed(preview)
        further = self._predict(command, preview, n + _LONG_PERIODS)
        ahead = further[:n]
        cmds = self._deadband(ahead, previewed=previewed)
        res: OCPResult | None = None
        exact: list[_Plan | None] = [None]

        def follow_exactly() -> None:
            if self.config.exact:
                angles, rows = self._reference_ahead(t, len(ahead))
                exact[0] = self._exact(ahead, state, acc, angles, rows)

        if self._late is not None:
            reason = "budget: the previous solve is still running"
            follow_exactly()
        elif (
            self._on_plan >= _PLAN_STEPS_BEFORE_LONG
            and not _at_rest(state)
            and self._solve_ahead(state, further, previewed)
        ):
            # On the last plan after solves that did not converge: a long solve from where
            # that plan puts the wheels _LONG_PERIODS steps on, while the steps follow it.
            reason = "solver: a long solve from the plan's state ahead"
            follow_exactly()
        else:
            guess, turn = self._warm_start(state, cmds)
            # After a PID fallback (or from an unknown initial state) the wheels may agree on
            # no ICM: let the OCP restore coordination through its penalised slacks instead of
            # being infeasible (OCPSpec.slip_penalty). A real-time iteration off its plan needs
            # a few SQP steps before the first node is coordinated again.
            soft = self._soft
            # A real-time iteration from a cold or rejected start needs a few SQP steps.
            recover = soft or self._plan is None or self._plan.next > 1
            # At rest: the long OCP (the step waits for it until its deadline; if it has not
            # converged by then it runs on while the steps hold) instead of restarts that
            # each get two IPOPT iterations, too few to converge from rest.
            ocp = self.ocp
            if self._long is not None and not soft and _at_rest(state):
                # From a turn toward the command (no multipliers): IPOPT's own initial ones.
                ocp = self._cold if turn and self._cold is not None else self._long

            def solve() -> OCPResult:
                return ocp.solve(
                    state,
                    cmds,
                    guess,
                    soft=soft,
                    rti_steps=_RTI_RECOVERY if recover else None,
                    steer_accel=acc,
                )

            # Exact following is found while the solve runs (CasADi releases the GIL).
            res, reason = self._run_solve(solve, t0, follow_exactly, state)
        if res is not None:
            self.last_result = res
            if self._seeded:
                self._seed_stayed = bool(np.max(np.abs(res.rho)) < 1e-4)
                self._seeded = False
            steer, speed = res.steer[0], res.speed[0]
            coordinated = False
            if (
                res.code is SolveStatus.TIME_LIMIT
                and self._leaves_rest(res, state)
                and self._stop_here(state, acc) is not None
            ):
                # At (or next to) rest the wheels wait for a converged plan: an iterate's
                # first node sent from there leaves rest on a path the next solves, two
                # IPOPT iterations each, do not converge from (notes/mpc.md, eleventh
                # session).
                reason = f"solver: {res.status} (held at rest)"
            elif res.success or res.code in _ITERATES:
                # The first node put exactly on its ICM; a solve stopped at its time limit (or
                # stalled) is used only so.
                plan = _Plan(res.steer, res.speed, res.rho, res.direction, res.icm, next=0)
                node = self._node(plan, 0)
                if node is not None and not self._check(*node, state, acc):
                    (steer, speed), coordinated = node, True
                elif res.success or (self._soft and res.code is SolveStatus.STALLED):
                    # A soft solve restoring the coordination sends its own first node
                    # (a stalled one too: it is at its barrier solution).
                    reason = self._check(steer, speed, state, acc)
                else:
                    reason = f"solver: {res.status} (first node not coordinated)"
            else:
                reason = f"solver: {res.status}"
            elapsed = (time.thread_time() - c0 if cpu else time.perf_counter() - t0) * 1e3
            if not reason and elapsed > self.budget_ms:
                reason = f"budget: {elapsed:.2f} ms > {self.budget_ms:.2f} ms"
        if reason:
            return self._fallback_step(t, cmds[0], state, acc, res, reason, t0, exact[0])
        assert res is not None
        self._on_plan = 0
        icm = res.icm[0].copy()
        if (along := exact[0]) is not None:
            steer, speed, icm = along.steer[0], along.speed[0], along.icm[0].copy()
            coordinated = True
            plan = along
            self._guess = self.ocp.shift(self._along(state, along, res.guess))
        else:
            self._guess = self.ocp.shift(res.guess)
        # A soft solve from uncoordinated wheels restores coordination over a few steps (the
        # steering acceleration limit): until its first node is coordinated, the next solve
        # must be soft too, else it is infeasible and falls back again.
        self._soft = not coordinated and self.ocp.first_node_violation(res) > _COORD_TOL
        steer, speed = self._clip(steer, speed, state, acc)
        plan.next = 1
        self._plan = None if self._soft else plan
        self._sent = (steer, speed)
        self.pid.sync(icm)
        ms = (time.perf_counter() - t0) * 1e3
        info = {
            "status": res.status,
            "code": res.code.value,
            "iterations": res.iterations,
            "solve_ms": res.solve_ms,
            "exact": along is not None,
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
        icm = _direction_icm(u / nu, 1.0)
        steer, unit_speed = wheel_setpoints(self.platform, icm, plan.steer[k])
        speed = plan.rho[k] * np.asarray(unit_speed)
        gap = max(np.max(np.abs(steer - plan.steer[k])), np.max(np.abs(speed - plan.speed[k])))
        return (np.asarray(steer), speed) if gap <= tol else None

    def _run_solve(
        self, solve: Any, t0: float, meanwhile: Callable[[], None], state: WheelState
    ) -> tuple[OCPResult | None, str]:
        """Run ``solve``: in the calling thread with the CPU clock, else in the solve thread,
        waited for until the step's deadline (the budget less what the fallback needs), with
        ``meanwhile`` run in the calling thread before the wait. A solve still running then is
        left to finish (IPOPT stops at its own time limit soon after); its result only
        warm-starts a later step (:meth:`_collect_late`)."""
        if self.config.budget_clock == "cpu" or not self.config.deadline:
            res = solve()
            meanwhile()
            return res, ""
        if self._thread is None:
            self._thread = _SolveThread()
            weakref.finalize(self, self._thread.close)
        fut = self._thread.submit(solve)
        meanwhile()
        wait = self.budget_ms - _FALLBACK_RESERVE_MS - (time.perf_counter() - t0) * 1e3
        try:
            return fut.result(timeout=max(wait, 0.0) * 1e-3), ""
        except TimeoutError:
            self._late = (fut, 0, state, 0)
            return None, f"budget: no solution at the deadline ({self.budget_ms:g} ms)"

    def _collect_late(self, state: WheelState) -> None:
        """A late solve that has finished since: its plan, shifted to now, warm-starts the
        next solve (as it is when the wheels have stood still where it started).

        A loop paced at the control period gives a late solve the rest of the period to
        finish; the simulator calls the steps back to back, so a late solve is first waited
        for until one period after the last step returned (that wait is not the step's)."""
        if self._late is None:
            return
        fut, age, origin, due = self._late
        idle = self.platform.dt - (time.perf_counter() - self._returned)
        if idle > 0.0 and not fut.done():
            wait([fut], timeout=idle)
        if not fut.done():
            self._late = (fut, age + 1, origin, due)
            return
        if age + 1 < due:  # done before the wheels are where it starts: keep it till then
            self._late = (fut, age + 1, origin, due)
            return
        self._late = None
        try:
            res = fut.result()
        except Exception:  # a failed late solve only loses its warm start
            return
        if due:  # the long solve ahead on the plan has ended: count plan steps afresh
            self._on_plan = 0
        if res.success or res.code in _ITERATES:
            there = _same_state(origin, state, self.platform.dt)  # where it started
            self._guess = res.guess if there else self.ocp.shift(res.guess, age + 1 - due)
            if due and there and res.success:
                # A converged plan from this very state: the fallback plan from now on (a
                # step whose own solve does not converge sends its nodes, from the first).
                self._plan = _Plan(res.steer, res.speed, res.rho, res.direction, res.icm, 0)

    def _fallback_step(
        self,
        t: float,
        command: np.ndarray,
        state: WheelState,
        acc: np.ndarray,
        res: OCPResult | None,
        reason: str,
        t0: float,
        exact: _Plan | None = None,
    ) -> Setpoint:
        """A step without a new solution (``reason``): the ``exact`` plan's first node when
        the predicted commands can be followed exactly (:meth:`_exact`), else the wheels held
        where they are when they are at (or next to) rest (:meth:`_stop_here`; the next solve
        at rest is the long one), else the previous plan's next node when the wheels executed
        that plan so far and the node is within the limits from the measured state
        (coordinated, like every node of the plan), else the PID's output clipped to the
        limits. All are ``Mode.FALLBACK``; between the last two, a solve stopped at its time
        limit whose first node is nearly coordinated sends that (:meth:`_near_iterate`).

        The next solve starts from this step's late (or stopped at the budget) solution or
        rejected real-time iteration -- as it is when the setpoint keeps the wheels at rest
        where it started, else shifted -- which converges over the following steps (the
        last plan shifted, a feasible start when its node was sent, is one for the old
        command: after a command step the solves started from it all ran late).
        The multipliers are kept: without them (the active-set guess) IPOPT needs ~10 more
        iterations, and the next step is late too (notes/mpc.md)."""
        info: dict[str, Any] = {"reason": reason}
        if res is not None:
            info.update(status=res.status, code=res.code.value, iterations=res.iterations)
        node: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        plan_run, self._on_plan = self._on_plan, 0
        if exact is not None:
            exact.next = 1
            self._plan = exact
            self._soft = False  # the wheels agree on the command's ICM
            node = exact.steer[0], exact.speed[0], exact.icm[0].copy()
            self.pid.sync(node[2])
            info["fallback"] = "exact"
        elif (node := self._stop_here(state, acc)) is not None:
            # The wheels stop where they are; the next solve starts there (at rest: long).
            self.pid.sync(node[2])
            self._plan = None
            info["fallback"] = "hold"
        elif (node := self._plan_node(state, acc)) is not None:
            self._on_plan = plan_run + 1
            info["fallback"] = "plan"
        elif res is not None and res.code in _ITERATES:
            node = self._near_iterate(res, state, acc)
            info["fallback"] = "iterate"
        if node is not None:
            steer, speed, icm = node
        else:
            self._plan = None
            self._soft = True
            sp = self._pid_step(t, command, state, acc)
            steer, speed, icm = sp.steer, sp.speed, sp.icm
            info["fallback"] = "pid"
        usable = res is not None and (
            res.success or res.code in _ITERATES or (self.ocp.spec.rti and res.iterations > 0)
        )
        like = res.guess if usable and res is not None else None
        # Stopped (or kept) at rest where they are, the wheels start the next solve where
        # this one started: its iterate as it is continues its progress (shifted, or the
        # exact plan's guess, every solve from rest started over and none converged).
        stays = _stays(state, steer, speed)
        if stays and like is not None:
            self._guess = like
        elif exact is not None:
            self._guess = self.ocp.shift(self._along(state, exact, like))
        elif like is not None:
            self._guess = self.ocp.shift(like)
        elif self._guess is not None:
            self._guess = self.ocp.shift(self._guess, 0 if stays else 1)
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

    def _stop_here(
        self, state: WheelState, acc: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The setpoint that stops the wheels where they are (their angles, zero speeds),
        with the ICM of their angles at rho = 0, if it is within every limit from ``state``
        -- at rest, or next to it -- and the wheels agree on an ICM (not in soft mode);
        else None. Only where a long solve can follow (IPOPT)."""
        if self._soft or self._long is None:
            return None
        steer = np.asarray(state.steer, float).copy()
        speed = np.zeros_like(steer)
        if self._check(steer, speed, state, acc):
            return None
        u, _ = wheel_direction(self.platform, steer)
        return steer, speed, _direction_icm(u, 0.0)

    def _solve_ahead(self, state: WheelState, further: np.ndarray, previewed: bool) -> bool:
        """Start a long solve (in the solve thread) from the state the last plan's next
        _LONG_PERIODS nodes put the wheels in, for the commands predicted from then on
        (``further``: the prediction from now, before the deadband), warm-started from the
        last warm start shifted that far, and return True. False (nothing started) without
        a long OCP or a solve thread (the CPU clock) or such a plan, or when the wheels are
        not where the last setpoint sent them."""
        plan, d, n = self._plan, _LONG_PERIODS, self.config.horizon
        if self._long is None or self.config.budget_clock == "cpu" or plan is None:
            return False
        if plan.next + d > len(plan.steer) or not self._where_sent(state):
            return False
        rows = [self._node(plan, k) for k in range(plan.next, plan.next + d)]
        if any(r is None for r in rows):
            return False
        steer = np.array([r[0] for r in rows if r is not None])
        speed = np.array([r[1] for r in rows if r is not None])
        origin = state_after(self.platform, state, steer, speed)
        dt = self.platform.dt
        rates = np.diff(np.vstack([state.steer, steer]), axis=0) / dt
        before = np.vstack([state.steer_rate, rates])
        acc = (before[-1] - before[-2]) / dt
        cmds = self._deadband(further[d : d + n], previewed=previewed, update=False)
        guess = None if self._guess is None else self.ocp.shift(self._guess, d)
        long = self._long

        def solve() -> OCPResult:
            return long.solve(origin, cmds, guess, soft=False, steer_accel=acc)

        if self._thread is None:
            self._thread = _SolveThread()
            weakref.finalize(self, self._thread.close)
        self._late = (self._thread.submit(solve), 0, origin, d)
        return True

    @staticmethod
    def _leaves_rest(res: OCPResult, state: WheelState) -> bool:
        """The solve's first node moves the wheels (speed or angle, by more than
        _LEAVE_TOL)."""
        moved = np.max(np.abs(np.asarray(res.steer[0]) - state.steer), initial=0.0)
        return bool(max(moved, np.max(np.abs(res.speed[0]), initial=0.0)) > _LEAVE_TOL)

    def _where_sent(self, state: WheelState) -> bool:
        """The wheels are where the last setpoint sent them (to _ON_PLAN_TOL)."""
        sent = self._sent
        return sent is not None and bool(
            np.allclose(state.steer, sent[0], rtol=0.0, atol=_ON_PLAN_TOL)
            and np.allclose(state.speed, sent[1], rtol=0.0, atol=_ON_PLAN_TOL)
        )

    def _plan_node(
        self, state: WheelState, acc: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The last plan's next node, clipped exactly, if the wheels are where the last
        setpoint sent them and the node is within every limit from there; else None."""
        plan = self._plan
        if plan is None or plan.next >= len(plan.steer) or not self._where_sent(state):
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
        d["weights"] = asdict(self.config.cost_weights)
        d["budget_ms"] = self.budget_ms
        return d

    def __repr__(self) -> str:
        c = self.config
        return (
            f"MPCController(platform={self.platform.name!r}, horizon={c.horizon}, "
            f"solver={c.solver!r}, budget_ms={self.budget_ms:g}, jit={c.jit})"
        )

    # ------------------------------------------------------------------ helpers
    def _previewed(self, preview: np.ndarray | None) -> bool:
        return preview is not None and self.config.preview and len(preview) > 0

    def _predict(self, command: np.ndarray, preview: np.ndarray | None, n: int) -> np.ndarray:
        """The commands over the horizon, shape (n, 3): previewed, else held or extrapolated
        (``MPCSettings.predict``), before the deadband."""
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
        if self._previewed(preview):
            assert preview is not None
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
        return rows

    def _deadband(self, ahead: np.ndarray, *, previewed: bool, update: bool = True) -> np.ndarray:
        """The commands the OCP tracks: ``ahead`` with the deadband's hysteresis applied
        (``update``: its state moved by ``ahead``'s first row, the current command)."""
        rows = ahead.copy()
        scale = np.array([1.0, 1.0, self.platform.d_max])
        mag = np.linalg.norm(rows * scale, axis=1)
        cfg = self.config
        # Hysteresis on the current command; previewed rows use the entry threshold.
        hold = self._hold
        if hold and mag[0] > cfg.deadband_exit:
            hold = False
        elif not hold and mag[0] < cfg.deadband:
            hold = True
        if update:
            self._hold = hold
        small = mag < (cfg.deadband_exit if hold else cfg.deadband)
        if hold:
            small[0] = True
            if not previewed:  # noise is not extrapolated out of the deadband
                small[:] = True
        rows[small] = 0.0
        return rows

    def _warm_start(self, state: WheelState, cmds: np.ndarray) -> tuple[Guess, bool]:
        """The guess of this step's solve, and whether it is a turn from rest toward the
        commands' ICM (:meth:`_seed`)."""
        g = self._guess
        if g is None:
            return self._seed(state, cmds)
        scale = np.array([1.0, 1.0, self.platform.d_max])
        moving = np.linalg.norm(cmds * scale, axis=1) > 0.0
        if not np.any(moving):
            self._seed_stayed = False
            return g, False
        rho = g.x[self.ocp.layout.rho]
        if float(np.max(np.abs(rho))) < 1e-4 and (moving[0] or not self._seed_stayed):
            # From rest the cost has a saddle in the ICM direction: seed toward the command.
            # When only previewed motion is ahead and the seeded optimum stayed at rest, don't
            # seed again (a cold start every step) until the motion is commanded now.
            self._seeded = True
            return self._seed(state, cmds)
        return g, False

    def _seed(self, state: WheelState, cmds: np.ndarray) -> tuple[Guess, bool]:
        """A guess without multipliers toward the commands, and whether it is a turn: at
        rest, for the cold long solver, the wheels turned along the great circle to the
        command's ICM (:meth:`~icmplan.ocp.OCP.guess_turn`); else (or with nothing
        commanded) the wheels held with a small rho along their direction
        (:meth:`~icmplan.ocp.OCP.guess_hold`), for the warm long solver: with IPOPT's own
        initial multipliers the first solve of a run at a zero command missed its 20 ms
        deadline (steering/5, rotate_to_translate), with zero ones it took 3 iterations."""
        if self._cold is not None and _at_rest(state):
            turn = self.ocp.guess_turn(state, cmds)
            if turn is not None:
                return turn, True
        return self.ocp.guess_hold(state, cmds), False

    def _exact(
        self,
        ahead: np.ndarray,
        state: WheelState,
        acc0: np.ndarray,
        angles: np.ndarray | None = None,
        rows: int | None = None,
    ) -> _Plan | None:
        """The plan that follows the predicted (or previewed) commands ``ahead`` exactly from
        ``state`` (their ICMs' angles on the branch nearest the measured ones,
        :func:`icmplan.exact.follow`); None unless it is feasible. Its first node answers the
        current command with no error.

        Feasible: every row within the rate, acceleration, wheel-speed and drive-motor limits
        as the modules execute them (``follow``), and with the jerk rows within the jerk limits
        (from the measured accelerations) and, after the last row, with room to brake: a
        wheel at rate ``r`` accelerating at ``a`` overshoots to ``r + a·|a|/(2·J)`` while its
        acceleration is brought to zero at the jerk limit ``J`` (the same for the drive
        speed). A one-step test is not enough: a wheel that
        reaches the command's angle with a rate left over is on the path for one step only,
        and the 90° step then cycled between exact steps and the optimiser's recovery.

        ``ahead`` is the command itself, not the deadband's zero: a ramp from rest that the
        wheels can follow exactly is answered from its first step, noise at zero mostly
        cannot be. ``angles`` (a plan's, :meth:`set_reference_angles`) are taken where the
        commands leave a wheel's angle free. With ``rows`` less than the horizon (a plan that
        ends within it) only the leading ``rows`` are checked, and no room to brake after
        them: the plan ends there."""
        jerk = self.ocp.spec.jerk
        m = len(ahead) if rows is None else rows
        f = follow(self.platform, state, ahead, acc0 if jerk else None, angles)
        if f.over[:m].any() or not (
            np.all(np.isfinite(f.steer[:m])) and np.all(np.isfinite(f.speed[:m]))
        ):
            return None
        if jerk and m == len(ahead):
            lim, dt = self.platform.limits, self.platform.dt
            # The last two rates (a row before the state makes its rate the first difference).
            s = np.vstack([state.steer - dt * state.steer_rate, state.steer, f.steer])
            rates = np.diff(s[-3:], axis=0) / dt
            r, a = rates[-1], (rates[-1] - rates[-2]) / dt
            v = np.vstack([state.speed, f.speed])
            b = (v[-1] - v[-2]) / dt
            v = v[-1]
            tol = 1.0 + _CHECK_RTOL
            if np.any(np.abs(r + _overshoot(a, lim.steer_jerk, dt)) > lim.steer_rate * tol) or (
                np.any(np.abs(v + _overshoot(b, lim.drive_jerk, dt)) > lim.drive_speed * tol)
            ):
                return None
        direction = ahead * np.array([1.0, 1.0, self.platform.d_max])
        rho = np.linalg.norm(direction, axis=1)
        return _Plan(f.steer, f.speed, rho, direction, f.icm, next=0)

    def _along(self, state: WheelState, exact: _Plan, like: Guess | None) -> Guess:
        """The exact plan as a guess (the next solve's warm start once shifted): the wheels
        are where its first node sent them, not where the solved plan's first node would
        have, and from the solved plan shifted the jerk rows started off by the difference
        (after a step that sent exact setpoints the next solve needed more iterations)."""
        return self.ocp.guess_from_wheels(state, exact.steer, exact.speed, exact.direction, like)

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
