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

import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from icmplan.controllers.pid import PIDController, PIDSettings
from icmplan.errors import InputError
from icmplan.ocp import OCP, Guess, OCPResult, OCPSpec, Weights, ipopt_receding
from icmplan.platform import Platform
from icmplan.state import Mode, Setpoint, WheelState

__all__ = ["SOLVERS", "MPCController", "MPCSettings"]

#: Values of ``MPCSettings.solver``.
SOLVERS = ("ipopt", "fatrop", "sqpmethod", "rti")

#: Relative tolerance on the limits when checking the optimiser's first node; beyond it the step
#: is treated as a solver failure (the run file's violation threshold is 1e-6).
_CHECK_RTOL = 1e-7
#: A solved first node whose coordination violation (OCP.first_node_violation; m/s, or m/s
#: per unit rho) exceeds this was not coordinated yet: the next solve stays soft.
_COORD_TOL = 1e-9
#: SQP steps of a real-time-iteration solve that starts off its plan.
_RTI_RECOVERY = 4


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
        (``OCPSpec.rti_steps``). 2 (a second step only when the first is rejected): closed
        loop at 20 ms, fallback ≤ 0.8 % on every bundled scenario at Care-O-bot's limits
        (1.5 % with 1), p99 ≤ 9 ms; 1 is the pure real-time iteration (p99 3.9 ms).
    budget_ms : float or None
        Time budget of one step, ms; None = the control period. A step over it falls back.
    budget_clock : "wall" | "cpu"
        What the budget is measured in: wall time (a robot's deadline) or the CPU time of the
        thread running the step (``time.thread_time``), which parallel runs on a loaded machine
        do not inflate (``icmplan sweep`` uses it). ``solve_ms`` stays wall time either way.
    jit : bool
        Compile the NLP functions with the C compiler (needs gcc; see :class:`OCPSpec`).
    preview : bool
        Use the previewed commands where the simulator gives them (else hold the command).
    w_track, w_steer_accel, w_drive_accel, w_steer_rate, w_lateral : float
        Cost weights (:class:`icmplan.ocp.Weights`). The MPC's ``w_steer_accel`` is 3e-3
        against the OCP's 1e-6: a nearly bang-bang optimum moves a lot per step, and at 5×
        slower steering its solves overran the budget often enough to spiral into fallbacks
        (rosette 68 %, near_axis 27 %; with 3e-3 ≤ 1 % on every scenario), while the 90° step
        stays within 1.02× its bound (notes/mpc.md, fourth session).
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
        plan; None drives it to zero (the exact optimum, which overruns the budget on command
        changes: fallback 0-77 % of steps against 0-1 % with 1e-4).
    options : dict
        Solver options, over the defaults of :mod:`icmplan.ocp` (and over ``barrier``'s).
    pid : dict
        Settings of the fallback PID (fields of :class:`PIDSettings`).
    """

    horizon: int = 20
    solver: str = "ipopt"
    rti_steps: int = 2
    budget_ms: float | None = None
    budget_clock: str = "wall"
    jit: bool = False
    preview: bool = True
    w_track: float = 1.0
    w_steer_accel: float = 3e-3
    w_drive_accel: float = 1e-6
    w_steer_rate: float = 3e-2
    w_lateral: float = 1e-2
    lateral_accel: float | None = None
    terminal: str = "none"
    parametrisation: str = "unit"
    deadband: float = 0.01
    deadband_exit: float = 0.02
    barrier: float | None = 1e-4
    options: Mapping[str, Any] = field(default_factory=dict)
    pid: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise InputError(
                f"controller 'mpc': horizon must be an integer ≥ 1, got {self.horizon!r}"
            )
        if self.solver not in SOLVERS:
            raise InputError(
                f"controller 'mpc': solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}"
            )
        if (
            isinstance(self.rti_steps, bool)
            or not isinstance(self.rti_steps, int)
            or (self.rti_steps < 1)
        ):
            raise InputError(
                f"controller 'mpc': rti_steps must be an integer ≥ 1, got {self.rti_steps!r}"
            )
        if self.budget_ms is not None and not (
            isinstance(self.budget_ms, int | float) and self.budget_ms > 0
        ):
            raise InputError(
                f"controller 'mpc': budget_ms must be positive, got {self.budget_ms!r}"
            )
        if self.budget_clock not in ("wall", "cpu"):
            raise InputError(
                f"controller 'mpc': budget_clock must be 'wall' or 'cpu', got {self.budget_clock!r}"
            )
        if self.barrier is not None and not (
            isinstance(self.barrier, int | float)
            and not isinstance(self.barrier, bool)
            and self.barrier > 0
        ):
            raise InputError(
                f"controller 'mpc': barrier must be positive or None, got {self.barrier!r}"
            )
        if self.terminal not in ("none", "steer_stop", "rest"):
            raise InputError(f"controller 'mpc': unknown terminal {self.terminal!r}")
        if self.parametrisation not in ("unit", "spherical"):
            raise InputError(f"controller 'mpc': unknown parametrisation {self.parametrisation!r}")
        if not (0.0 <= self.deadband <= self.deadband_exit):
            raise InputError("controller 'mpc': need 0 ≤ deadband ≤ deadband_exit")
        object.__setattr__(self, "options", dict(self.options))
        object.__setattr__(self, "pid", dict(self.pid))

    def solver_options(self) -> dict[str, Any]:
        """The OCP's solver options: ``options`` over, for IPOPT with a ``barrier``,
        :func:`icmplan.ocp.ipopt_receding`."""
        if self.solver == "ipopt" and self.barrier is not None:
            return {**ipopt_receding(self.barrier), **self.options}
        return dict(self.options)

    def ocp_spec(self, platform: Platform) -> OCPSpec:
        """The OCP these settings describe."""
        return OCPSpec(
            platform,
            horizon=self.horizon,
            weights=Weights(
                track=self.w_track,
                steer_accel=self.w_steer_accel,
                drive_accel=self.w_drive_accel,
                steer_rate=self.w_steer_rate,
                lateral=self.w_lateral,
            ),
            solver="sqpmethod" if self.solver == "rti" else self.solver,  # type: ignore[arg-type]
            rti=self.solver == "rti",
            rti_steps=self.rti_steps,
            options=self.solver_options(),
            parametrisation=self.parametrisation,  # type: ignore[arg-type]
            lateral_accel=self.lateral_accel,
            terminal=self.terminal,  # type: ignore[arg-type]
            jit=self.jit,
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
        # IPOPT is not stopped at the budget (options={"max_wall_time": ...} would): a late
        # solution is discarded for this step (fallback) but is the best warm start for the
        # next, while a solve cut short leaves an iterate that makes the next one late too.
        self.ocp = OCP(self.config.ocp_spec(platform))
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

    # ------------------------------------------------------------------ interface
    def reset(self, state: WheelState) -> None:
        self.pid.reset(state)
        self._clear()

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        t0 = time.perf_counter()
        c0 = time.thread_time() if self.config.budget_clock == "cpu" else t0
        n = self.config.horizon
        cmds = self._commands(command, preview, n)
        guess = self._warm_start(state, cmds)
        # After a fallback (or from an unknown initial state) the wheels may agree on no ICM:
        # let the OCP restore coordination through its penalised slacks instead of being
        # infeasible (OCPSpec.slip_penalty).
        # A real-time iteration off its plan (after a fallback, or cold) needs a few SQP steps
        # before the first node is coordinated again (each step squares the residual).
        res = self.ocp.solve(
            state, cmds, guess, soft=self._soft, rti_steps=_RTI_RECOVERY if self._soft else None
        )
        self.last_result = res
        if self._seeded:
            self._seed_stayed = bool(np.max(np.abs(res.rho)) < 1e-4)
            self._seeded = False
        reason = ""
        if not res.success:
            reason = f"solver: {res.status}"
        else:
            reason = self._check(res, state)
        if self.config.budget_clock == "cpu":
            elapsed = (time.thread_time() - c0) * 1e3
        else:
            elapsed = (time.perf_counter() - t0) * 1e3
        if not reason and elapsed > self.budget_ms:
            reason = f"budget: {elapsed:.2f} ms > {self.budget_ms:.2f} ms"
        if reason:
            if res.success or "Time" in res.status or (self.ocp.spec.rti and res.iterations > 0):
                # Late (or stopped at the budget), or a rejected real-time iteration (which
                # converges over the following steps): still the best start for the next try.
                self._guess = self.ocp.shift(res.guess)
            elif self._guess is not None:
                self._guess = self.ocp.shift(self._guess)
            # The multipliers are kept: without them (the active-set guess) IPOPT needs ~10
            # more iterations, and the next step is late too (notes/mpc.md, third session).
            self._soft = True
            sp = self._fallback(t, cmds[0], state)
            ms = (time.perf_counter() - t0) * 1e3
            info = {"reason": reason, "status": res.status, "iterations": res.iterations}
            return Setpoint(sp.steer, sp.speed, sp.icm, Mode.FALLBACK, ms, info)
        self._guess = self.ocp.shift(res.guess)
        # A soft solve from uncoordinated wheels restores coordination over a few steps (the
        # steering acceleration limit): until its first node is coordinated, the next solve
        # must be soft too, else it is infeasible and falls back again.
        self._soft = self.ocp.first_node_violation(res) > _COORD_TOL
        steer, speed = self._clip(res.steer[0], res.speed[0], state)
        icm = res.icm[0].copy()
        self.pid.sync(icm)
        ms = (time.perf_counter() - t0) * 1e3
        info = {"status": res.status, "iterations": res.iterations, "solve_ms": res.solve_ms}
        return Setpoint(steer, speed, icm, Mode.OPTIMISER, ms, info)

    def settings(self) -> dict[str, Any]:
        d = asdict(self.config)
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
        if preview is not None and self.config.preview and len(preview) > 0:
            rows = np.asarray(preview, dtype=float).reshape(-1, 3)[:n].copy()
            rows[0] = c
            if len(rows) < n:
                rows = np.vstack([rows, np.repeat(rows[-1:], n - len(rows), axis=0)])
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
        rho = g.x[self.ocp._i_rho]
        if float(np.max(np.abs(rho))) < 1e-4 and (moving[0] or not self._seed_stayed):
            # From rest the cost has a saddle in the ICM direction: seed toward the command.
            # When only previewed motion is ahead and the seeded optimum stayed at rest, don't
            # seed again (a cold start every step) until the motion is commanded now.
            self._seeded = True
            return self.ocp.guess_hold(state, cmds)
        return g

    def _check(self, res: OCPResult, state: WheelState) -> str:
        """Empty when the first node is within the limits (to _CHECK_RTOL), else a reason."""
        lim = self.platform.limits
        dt = self.platform.dt
        rate = (res.steer[0] - state.steer) / dt
        acc = (rate - state.steer_rate) / dt
        dacc = (res.speed[0] - state.speed) / dt
        tol = 1.0 + _CHECK_RTOL
        checks = (
            (np.abs(rate), lim.steer_rate, "steer rate"),
            (np.abs(acc), lim.steer_accel, "steer accel"),
            (np.abs(res.speed[0]), lim.drive_speed, "drive speed"),
            (np.abs(dacc), lim.drive_accel, "drive accel"),
        )
        for value, bound, what in checks:
            if not np.all(np.isfinite(value)) or float(np.max(value)) > bound * tol:
                return f"limits: {what} {float(np.max(value)):.6g} > {bound:g}"
        return ""

    def _clip(self, steer: np.ndarray, speed: np.ndarray, state: WheelState) -> tuple[Any, Any]:
        """Setpoints clipped exactly to the limits relative to the measured state.

        For an optimiser step this moves them by at most the solver's tolerance; for the
        fallback it is what keeps the PID's setpoints feasible.
        """
        lim = self.platform.limits
        dt = self.platform.dt
        r0 = np.asarray(state.steer_rate, float)
        rate = (np.asarray(steer, float) - state.steer) / dt
        lo = np.maximum(r0 - lim.steer_accel * dt, -lim.steer_rate)
        hi = np.minimum(r0 + lim.steer_accel * dt, lim.steer_rate)
        rate = np.clip(rate, lo, np.maximum(lo, hi))
        new_steer = state.steer + rate * dt
        v0 = np.asarray(state.speed, float)
        vlo = np.maximum(v0 - lim.drive_accel * dt, -lim.drive_speed)
        vhi = np.minimum(v0 + lim.drive_accel * dt, lim.drive_speed)
        new_speed = np.clip(np.asarray(speed, float), vlo, np.maximum(vlo, vhi))
        # The drive motor's limit includes the compensation of the steering rate (SPEC §2).
        comp = self.platform.radii * self.platform.comp_factors * rate
        new_speed = np.clip(new_speed, -lim.drive_speed - comp, lim.drive_speed - comp)
        return new_steer, new_speed

    def _fallback(self, t: float, command: np.ndarray, state: WheelState) -> Setpoint:
        sp = self.pid.step(t, command, state)
        steer, speed = self._clip(sp.steer, sp.speed, state)
        if not (np.all(np.isfinite(steer)) and np.all(np.isfinite(speed))):
            steer, speed = state.steer.copy(), np.zeros_like(state.speed)
        icm = np.asarray(sp.icm, float)
        if not np.all(np.isfinite(icm)):
            icm = np.zeros(3)
        return Setpoint(steer, speed, icm, Mode.FALLBACK, 0.0, {})
