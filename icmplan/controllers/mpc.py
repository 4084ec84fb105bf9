"""Receding-horizon MPC on the spherical ICM with wheel limits, and the PID fallback.

Each control period :class:`MPCController` solves the optimal-control problem of
:mod:`icmplan.ocp` from the measured wheel state (which equals the previous setpoint when the
modules executed it exactly) for the command held over the horizon, or previewed where the
scenario knows the future, warm-started from the previous solution shifted by one period
(IPOPT, the default, with its barrier parameter held at ``MPCSettings.barrier`` so that the
shifted plan is a centred start: :func:`icmplan.ocp.ipopt_receding`). It sends the first
node: steering angles and speeds that agree on one ICM and respect the steering-rate,
steering-acceleration, drive-speed (with the compensation term) and drive-acceleration limits.

When the solver reports failure or infeasibility, or the step overruns its time budget, that
step uses the paper's PID output (:class:`~icmplan.controllers.pid.PIDController`) with its
setpoints clipped to the limits relative to the measured state, and is marked
``Mode.FALLBACK``. The next step tries the optimiser again from the current state,
warm-started from the late (or, for the real-time iteration, the rejected) solution with its
multipliers, and with the OCP's coordination slacks open, since the clipped PID setpoints may
agree on no ICM. After every optimiser step the PID's output is re-seeded with the ICM sent
(``sync``), so a fallback continues without a bump.

A deadband with hysteresis holds the wheels at a command that is only noise around zero: a
command whose scaled twist is below ``deadband`` is treated as zero until it exceeds
``deadband_exit``; at a zero command the optimiser brakes and holds the steering.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np

from icmplan.controllers.pid import PIDController, PIDSettings
from icmplan.errors import InputError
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
from icmplan.state import Mode, Setpoint, WheelState

__all__ = ["MPC_WEIGHTS", "SOLVERS", "MPCController", "MPCSettings", "MPCSolver", "Prediction"]

MPCSolver = Literal["ipopt", "fatrop", "sqpmethod", "rti"]
#: How the MPC predicts the command over its horizon when it has no preview.
Prediction = Literal["hold", "extrapolate"]
#: Values of ``MPCSettings.solver``.
SOLVERS: tuple[str, ...] = ("ipopt", "fatrop", "sqpmethod", "rti")
_PREDICTIONS = ("hold", "extrapolate")
_TERMINALS = ("none", "steer_stop", "rest")
_PARAMETRISATIONS = ("unit", "spherical")

#: The MPC's cost weights: the OCP's, with the steering-acceleration weight 3e-3 (a nearly
#: bang-bang optimum moves a lot per step and overran the budget at 5x slower steering;
#: notes/mpc.md, fourth session) and node 0's tracking weighted 30x (the command answered in
#: the period it is given, not traded against the plan's regularisers: slalom without preview
#: 0.0080 -> 0.0020 m/s RMS; notes/mpc.md, fifth session).
MPC_WEIGHTS = Weights(steer_accel=3e-3, track_first=30.0)

#: Relative tolerance on the limits when checking the optimiser's first node; beyond it the step
#: is treated as a solver failure (the run file's violation threshold is 1e-6).
_CHECK_RTOL = 1e-7
#: A solved first node whose coordination violation (OCP.first_node_violation; m/s, or m/s
#: per unit rho) exceeds this was not coordinated yet: the next solve stays soft.
_COORD_TOL = 1e-9
#: SQP steps of a real-time-iteration solve that starts off its plan.
_RTI_RECOVERY = 4
#: Time a step needs outside the solver's own clock (parameters, checks, the fallback PID), ms:
#: IPOPT's wall-time limit is the budget minus this, so the step returns within the budget.
_STEP_OVERHEAD_MS = 1.5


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
    jit : bool
        Compile the NLP functions with the C compiler (needs gcc; see :class:`OCPSpec`).
    preview : bool
        Use the previewed commands the simulator gives (``icmplan sim --preview`` or
        ``--reference``). Off by default: a command stream's future is unknown on a robot.
    predict : "hold" | "extrapolate"
        Without preview: the command held over the horizon, or extrapolated along its recent
        rate of change, decaying with ``predict_tau``.
    predict_tau : float
        Decay time of the extrapolated rate, s.
    weights : Weights or dict
        Cost weights (:class:`icmplan.ocp.Weights`); a dict gives fields over
        :data:`MPC_WEIGHTS`.
    jerk : bool
        Bound the steering and drive jerk in the OCP (``OCPSpec.jerk``), so that the setpoints
        satisfy every limit the Ruckig smoother enforces. IPOPT only: with the accelerations
        as stage states (HPIPM's structure) an RTI step took 14 ms instead of 0.5 ms, so
        ``rti``, ``sqpmethod`` and ``fatrop`` plan without jerk rows (Ruckig then shapes them).
        Off by default: with the rows, IPOPT's solves do not fit the 20 ms budget (slalom,
        smoothed, load 2: fallback on 99.6 % of steps against 0 % without; the soft recovery
        solves with jerk rows take hundreds of ms), and the smoother still reshapes the
        setpoints wherever a command changes (notes/mpc.md, fifth session).
    jerk_margin : float
        Fraction of the jerk limits the OCP plans with (``OCPSpec.jerk_scale``; the limits
        themselves are checked and clipped). Ruckig interpolates the setpoints in continuous
        time and needs more jerk between samples than their differences show: on slalom at
        Care-O-bot's limits it moved 93 % of setpoints planned at 1.0 and 0.5 of the limits,
        7 % at 0.4, 0.7 % at 0.33 and 0.1 % at 0.25 (notes/mpc.md, fifth session).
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
    predict: Prediction = "hold"
    predict_tau: float = 0.1
    weights: Weights = MPC_WEIGHTS
    jerk: bool = False
    jerk_margin: float = 0.25
    lateral_accel: float | None = None
    terminal: Terminal = "none"
    parametrisation: Parametrisation = "unit"
    deadband: float = 0.01
    deadband_exit: float = 0.02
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
        for name in ("jit", "preview", "jerk"):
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
        # A hard deadline: IPOPT stops at its wall-time limit, the budget less the step's own
        # overhead; its iterate then falls back for this step but warm-starts the next.
        deadline = max(self.budget_ms - _STEP_OVERHEAD_MS, 0.5 * self.budget_ms) * 1e-3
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

    # ------------------------------------------------------------------ interface
    def reset(self, state: WheelState) -> None:
        self.pid.reset(state)
        self._clear()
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
        t0 = time.perf_counter()
        c0 = time.thread_time() if self.config.budget_clock == "cpu" else t0
        n = self.config.horizon
        acc = self._measured_accel(state)
        cmds = self._commands(command, preview, n)
        guess = self._warm_start(state, cmds)
        # After a fallback (or from an unknown initial state) the wheels may agree on no ICM:
        # let the OCP restore coordination through its penalised slacks instead of being
        # infeasible (OCPSpec.slip_penalty).
        # A real-time iteration off its plan (after a fallback, or cold) needs a few SQP steps
        # before the first node is coordinated again (each step squares the residual).
        res = self.ocp.solve(
            state,
            cmds,
            guess,
            soft=self._soft,
            rti_steps=_RTI_RECOVERY if self._soft else None,
            steer_accel=acc,
        )
        self.last_result = res
        if self._seeded:
            self._seed_stayed = bool(np.max(np.abs(res.rho)) < 1e-4)
            self._seeded = False
        reason = ""
        if not res.success:
            reason = f"solver: {res.status}"
        else:
            reason = self._check(res, state, acc)
        if self.config.budget_clock == "cpu":
            elapsed = (time.thread_time() - c0) * 1e3
        else:
            elapsed = (time.perf_counter() - t0) * 1e3
        if not reason and elapsed > self.budget_ms:
            reason = f"budget: {elapsed:.2f} ms > {self.budget_ms:.2f} ms"
        if reason:
            if (
                res.success
                or res.code is SolveStatus.TIME_LIMIT
                or (self.ocp.spec.rti and res.iterations > 0)
            ):
                # Late (or stopped at the budget), or a rejected real-time iteration (which
                # converges over the following steps): still the best start for the next try.
                self._guess = self.ocp.shift(res.guess)
            elif self._guess is not None:
                self._guess = self.ocp.shift(self._guess)
            # The multipliers are kept: without them (the active-set guess) IPOPT needs ~10
            # more iterations, and the next step is late too (notes/mpc.md, third session).
            self._soft = True
            sp = self._fallback(t, cmds[0], state, acc)
            ms = (time.perf_counter() - t0) * 1e3
            info: dict[str, Any] = {
                "reason": reason,
                "status": res.status,
                "code": res.code.value,
                "iterations": res.iterations,
            }
            return Setpoint(sp.steer, sp.speed, sp.icm, Mode.FALLBACK, ms, info)
        self._guess = self.ocp.shift(res.guess)
        # A soft solve from uncoordinated wheels restores coordination over a few steps (the
        # steering acceleration limit): until its first node is coordinated, the next solve
        # must be soft too, else it is infeasible and falls back again.
        self._soft = self.ocp.first_node_violation(res) > _COORD_TOL
        steer, speed = self._clip(res.steer[0], res.speed[0], state, acc)
        icm = res.icm[0].copy()
        self.pid.sync(icm)
        ms = (time.perf_counter() - t0) * 1e3
        info = {
            "status": res.status,
            "code": res.code.value,
            "iterations": res.iterations,
            "solve_ms": res.solve_ms,
        }
        return Setpoint(steer, speed, icm, Mode.OPTIMISER, ms, info)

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
        self._last_cmd = c.copy()
        if preview is not None and self.config.preview and len(preview) > 0:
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

    def _check(self, res: OCPResult, state: WheelState, acc0: np.ndarray) -> str:
        """Empty when the first node is within the limits (to _CHECK_RTOL), else a reason."""
        lim = self.platform.limits
        dt = self.platform.dt
        rate = (res.steer[0] - state.steer) / dt
        acc = (rate - state.steer_rate) / dt
        dacc = (res.speed[0] - state.speed) / dt
        tol = 1.0 + _CHECK_RTOL
        checks: tuple[tuple[np.ndarray, float, str], ...] = (
            (np.abs(rate), lim.steer_rate, "steer rate"),
            (np.abs(acc), lim.steer_accel, "steer accel"),
            (np.abs(res.speed[0]), lim.drive_speed, "drive speed"),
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

    def _fallback(
        self, t: float, command: np.ndarray, state: WheelState, acc0: np.ndarray
    ) -> Setpoint:
        sp = self.pid.step(t, command, state)
        steer, speed = self._clip(sp.steer, sp.speed, state, acc0)
        if not (np.all(np.isfinite(steer)) and np.all(np.isfinite(speed))):
            steer, speed = state.steer.copy(), np.zeros_like(state.speed)
        icm = np.asarray(sp.icm, float)
        if not np.all(np.isfinite(icm)):
            icm = np.zeros(3)
        return Setpoint(steer, speed, icm, Mode.FALLBACK, 0.0, {})
