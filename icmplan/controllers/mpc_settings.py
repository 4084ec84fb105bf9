"""Settings of the MPC (:class:`MPCSettings`), its solver names and its cost weights.

Validated on construction: a bad value is an :class:`icmplan.errors.InputError` naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from icmplan.errors import InputError
from icmplan.ocp import OCPSpec, Parametrisation, Terminal, Weights, ipopt_receding
from icmplan.ocp.spec import RECEDING_BARRIER
from icmplan.platform import Platform

__all__ = [
    "MPC_WEIGHTS",
    "RTI_WEIGHTS",
    "SOLVERS",
    "MPCSettings",
    "MPCSolver",
    "Prediction",
    "setting_error",
]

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
#: The real-time iteration's weights (``solver="rti"``): :data:`MPC_WEIGHTS` with node 0's
#: tracking weighted like the others'. With node 0 at 30x, the one Gauss-Newton step from the
#: shifted plan moves node 0 further than its linearisation holds: on the bench stream
#: (`scripts/bench_mpc.py`, N = 20, one step) 111 of 350 first nodes missed their constraints
#: and p99 was 9.1 ms, against 18 and 3.6-4.2 ms at 1x; in closed loop (no smoothing, the CPU
#: clock) the fallback over the bundled scenarios fell from 0-5.3 % to 0-1.0 %, the tracking
#: within 2 % (notes/mpc.md, fourteenth session).
RTI_WEIGHTS = replace(MPC_WEIGHTS, track_first=1.0)


def setting_error(what: str) -> InputError:
    """A one-line error about the MPC's settings."""
    return InputError(f"controller 'mpc': {what}")


def _number(name: str, value: Any, *, positive: bool = False, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and not value > 0) or (not positive and value < 0):
        need = "positive" if positive else "non-negative"
        tail = " or None" if allow_none else ""
        raise setting_error(f"{name} must be a finite {need} number{tail}, got {value!r}")


def _weights(value: Any, base: Weights) -> Weights:
    """``value`` as weights: a :class:`Weights` as it is, a dict of fields over ``base``, None
    ``base``."""
    if value is None:
        w = base
    elif isinstance(value, Weights):
        w = value
    elif isinstance(value, Mapping):
        known = {f.name for f in fields(Weights)}
        unknown = sorted(set(value) - known)
        if unknown:
            raise setting_error(f"unknown weights {unknown} (known: {', '.join(sorted(known))})")
        w = replace(base, **dict(value))
    else:
        raise setting_error(f"weights must be a Weights or a dict of its fields, got {value!r}")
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
        With ``"cpu"`` the step solves in the caller's thread; at rest that is the long solve
        (six budgets), so a start from rest overruns its budget once and holds the wheels.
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
    weights : Weights or dict or None
        Cost weights (:class:`icmplan.ocp.Weights`); a dict gives fields over the solver's
        defaults, None (the default) those defaults: :data:`RTI_WEIGHTS` for ``"rti"``,
        :data:`MPC_WEIGHTS` otherwise. A Weights after construction.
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
    exact : bool
        Send the setpoints that follow the current command exactly (its ICM's wheel angles and
        speeds, :func:`icmplan.exact.follow`) instead of the plan's first node whenever exact
        following of the predicted (or previewed) commands over the whole horizon is within
        every limit from the measured state, jerk included, with room to brake after it
        (:meth:`MPCController._exact`); a step whose solve failed or came too late sends them
        too (``Mode.FALLBACK``, ``info["fallback"] = "exact"``). The plan's first node trades
        the current command against the plan's regularisers; where the limits allow no error,
        none is made. False sends the plan's first node always.
    deadband, deadband_exit : float
        Hysteresis on the command's |t*|, m/s: below ``deadband`` it is zero until it exceeds
        ``deadband_exit``.
    barrier : float or None
        IPOPT only: its barrier parameter is held at this value
        (:func:`icmplan.ocp.ipopt_receding`; default ``RECEDING_BARRIER`` = 1e-3, and why),
        so that each solve warm-starts from a centred plan; None drives it to zero (the
        exact optimum).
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
    weights: Weights | Mapping[str, float] | None = None
    deadline: bool = True
    jerk: bool = True
    jerk_margin: float = 1.0
    lateral_accel: float | None = None
    terminal: Terminal = "none"
    parametrisation: Parametrisation = "unit"
    exact: bool = True
    deadband: float = 0.005
    deadband_exit: float = 0.01
    barrier: float | None = RECEDING_BARRIER
    options: Mapping[str, Any] = field(default_factory=dict)
    pid: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise setting_error(f"horizon must be an integer ≥ 1, got {self.horizon!r}")
        if self.solver not in SOLVERS:
            raise setting_error(f"solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if (
            isinstance(self.rti_steps, bool)
            or not isinstance(self.rti_steps, int)
            or (self.rti_steps < 1)
        ):
            raise setting_error(f"rti_steps must be an integer ≥ 1, got {self.rti_steps!r}")
        _number("budget_ms", self.budget_ms, positive=True, allow_none=True)
        if self.budget_clock not in ("wall", "cpu"):
            raise setting_error(f"budget_clock must be 'wall' or 'cpu', got {self.budget_clock!r}")
        _number("barrier", self.barrier, positive=True, allow_none=True)
        _number("lateral_accel", self.lateral_accel, positive=True, allow_none=True)
        _number("predict_tau", self.predict_tau, positive=True)
        _number("jerk_margin", self.jerk_margin, positive=True)
        if self.jerk_margin > 1.0:
            raise setting_error(f"jerk_margin must be at most 1, got {self.jerk_margin!r}")
        _number("deadband", self.deadband)
        _number("deadband_exit", self.deadband_exit)
        for name in ("jit", "preview", "jerk", "deadline", "exact"):
            if not isinstance(getattr(self, name), bool):
                raise setting_error(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.predict not in _PREDICTIONS:
            raise setting_error(
                f"predict must be one of {', '.join(_PREDICTIONS)}, got {self.predict!r}"
            )
        if self.terminal not in _TERMINALS:
            raise setting_error(
                f"unknown terminal {self.terminal!r} (known: {', '.join(_TERMINALS)})"
            )
        if self.parametrisation not in _PARAMETRISATIONS:
            raise setting_error(f"unknown parametrisation {self.parametrisation!r}")
        if not (self.deadband <= self.deadband_exit):
            raise setting_error("need 0 ≤ deadband ≤ deadband_exit")
        if not isinstance(self.options, Mapping) or not isinstance(self.pid, Mapping):
            raise setting_error("options and pid must be tables (dicts)")
        base = RTI_WEIGHTS if self.solver == "rti" else MPC_WEIGHTS
        object.__setattr__(self, "weights", _weights(self.weights, base))
        object.__setattr__(self, "options", dict(self.options))
        object.__setattr__(self, "pid", dict(self.pid))

    @property
    def cost_weights(self) -> Weights:
        """The cost weights (``weights`` as constructed: always a :class:`Weights`)."""
        assert isinstance(self.weights, Weights)
        return self.weights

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
            weights=self.cost_weights,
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
