"""What the optimal-control problem is: the frozen :class:`OCPSpec`, its cost :class:`Weights`,
and the solver option defaults it is built with (the formulation: :mod:`icmplan.ocp`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

from icmplan.platform import Platform

__all__ = [
    "FATROP_DEFAULTS",
    "HPIPM_DEFAULTS",
    "IPOPT_DEFAULTS",
    "RTI_DEFAULTS",
    "RTI_TOL",
    "SQP_DEFAULTS",
    "OCPSpec",
    "Parametrisation",
    "Solver",
    "Terminal",
    "Weights",
    "check_options_taken",
    "ipopt_receding",
]

Solver = Literal["ipopt", "fatrop", "sqpmethod"]
Parametrisation = Literal["unit", "spherical"]
Terminal = Literal["none", "steer_stop", "rest"]


@dataclass(frozen=True)
class Weights:
    """Cost weights, all dimensionless (each term is normalised, see the module docstring).

    Attributes
    ----------
    track : float
        On ``‖t* − t*_cmd‖² / drive_speed²`` per node.
    steer_accel : float
        On ``(steering acceleration / limit)²`` per wheel and node.
    drive_accel : float
        On ``(drive acceleration / limit)²`` per wheel and node.
    steer_rate : float
        On ``(steering rate / limit)²`` per wheel and node: damps the approach to a new angle
        (with a quadratic tracking cost alone the optimum overshoots, Fuller's phenomenon).
    lateral : float
        On ``(v·steer_rate / drive_accel)²`` per wheel and node: steering a moving wheel.
    track_first : float
        Factor on node 0's tracking weight (the setpoint sent now): above 1 the current
        command is answered now rather than traded against the regularisers of the plan.
    """

    track: float = 1.0
    steer_accel: float = 1e-6
    drive_accel: float = 1e-6
    steer_rate: float = 3e-2
    lateral: float = 1e-2
    track_first: float = 1.0


#: IPOPT options tuned for warm-started receding-horizon use (see notes/ocp.md).
IPOPT_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {
        "print_level": 0,
        "sb": "yes",
        "tol": 1e-8,
        "acceptable_tol": 1e-6,
        "constr_viol_tol": 1e-9,
        "max_iter": 200,
        "mu_strategy": "adaptive",
        "linear_solver": "mumps",
        # MUMPS's MC64 permuting scaling and its scaling are recomputed every call; off,
        # a warm call is cheaper and the iteration counts are unchanged (notes/ocp.md).
        "mumps_permuting_scaling": 0,
        "mumps_scaling": 0,
        "warm_start_init_point": "yes",
        "warm_start_bound_push": 1e-9,
        "warm_start_bound_frac": 1e-9,
        "warm_start_slack_bound_frac": 1e-9,
        "warm_start_slack_bound_push": 1e-9,
        "warm_start_mult_bound_push": 1e-9,
        "bound_relax_factor": 0.0,
    }
)


#: The barrier parameter the MPC's IPOPT solves are held at (:func:`ipopt_receding`). With
#: the jerk rows, 1e-3 rather than the 1e-4 chosen without them: at 1e-4 a warm solve after
#: a command change needed more iterations than a 20 ms period holds, and the closed loop
#: fell into a regime where every solve stopped at its time limit (fallback on 40-98 % of
#: the steps of six of the ten bundled scenarios in some runs, on 0.3 % in others); at 1e-3
#: (with ``tol`` following it, below) three repeats of every scenario fell back on at most
#: 1.8 % at Care-O-bot's limits and 5.8 % at steering/5, with zero jerk violations, though
#: stop_and_go still collapsed to 33 % in two of seven runs (notes/mpc.md, eighth session).
RECEDING_BARRIER = 1e-3


def ipopt_receding(barrier: float = RECEDING_BARRIER) -> dict[str, Any]:
    """IPOPT options of the MPC's receding-horizon solves (over :data:`IPOPT_DEFAULTS`): the
    barrier parameter held at ``barrier`` instead of being driven to zero.

    An interior-point method warm-starts badly from a point on the boundary of its bounds:
    when a command change moves the active set of the (nearly bang-bang) optimum, IPOPT
    driving mu to 0 needs many iterations from the shifted plan, its steps cut short by the
    fraction-to-boundary rule. Held at mu = ``barrier``, each solve returns the minimiser of
    the barrier problem -- strictly inside every bound, the equalities (the coordination)
    still to ``constr_viol_tol`` -- so the shifted barrier solution is a centred start for
    the next, and the hard steps take far fewer iterations (figures and the choice of
    :data:`RECEDING_BARRIER`: notes/ocp.md). The planner and a plain :class:`OCP` keep the
    exact optimum.
    """
    if not barrier > 0:
        raise ValueError(f"barrier must be positive, got {barrier}")
    push = 1e-4  # the warm start's distance to its bounds, of the order of the barrier's
    return {
        "mu_strategy": "monotone",
        "mu_init": barrier,
        "mu_target": barrier,
        "warm_start_bound_push": push,
        "warm_start_bound_frac": push,
        "warm_start_slack_bound_push": push,
        "warm_start_slack_bound_frac": push,
        "warm_start_mult_bound_push": push,
        # The barrier problem's solution is met to this: at mu = 1e-3 the scaled dual
        # infeasibility stalls at 1.0e-8 once the iterate has converged (the iterate then no
        # longer moves), so the default tol 1e-8 was never met and every warm solve ran to
        # IPOPT's "acceptable" exit (15 more iterations) or its time limit: 3-4 iterations
        # instead of 7 (time-limited) or 17 (unlimited) per warm solve on slalom and fig10.
        "tol": max(1e-4 * barrier, 1e-8),
        # No mandatory iterative-refinement step per iteration (IPOPT still refines when the
        # residual ratio asks for it): 0.86-0.90x the time per solve, the same iterates to
        # 4e-11 on 1100 replayed closed-loop solves (notes/ipopt-options.md).
        "min_refinement_steps": 0,
    }


FATROP_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {"print_level": 0, "tol": 1e-8, "max_iter": 200}
)

#: sqpmethod options (the fast option): SQP whose QPs are solved by HPIPM with the OCP's stage
#: structure (a Riccati recursion). Warm-started from the shifted previous solution it needs
#: few iterations (notes/ocp.md); ``max_iter`` bounds the time of a hard step (a step that
#: does not converge falls back in the MPC). ``qpsol_options`` given in ``OCPSpec.options``
#: are merged into the defaults below.
SQP_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {
        "qpsol": "hpipm",
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "max_iter": 8,
        # HPIPM's QP accuracy (~1e-8) floors the dual infeasibility at ~1e-7; the primal
        # tolerance is the one that matters for the limits and the slip.
        "tol_du": 1e-6,
        "tol_pr": 1e-9,
    }
)
#: HPIPM: "balance" mode and mu0 = 1 were the fastest reliable settings; the "speed" modes
#: failed often (notes/ocp.md).
HPIPM_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {"iter_max": 50, "mode": "balance", "mu0": 1.0}
)
#: Real-time iteration (``OCPSpec(rti=True)``): one SQP step per control period.
RTI_DEFAULTS: Mapping[str, Any] = MappingProxyType({"max_iter": 1})
#: An RTI step is accepted when node 0's constraints hold to this. The coordination rows are
#: a lateral velocity per unit rho (|rho| < 3 m/s here) and a speed, m/s: 1e-7 keeps the slip
#: of the setpoint sent below 1e-6 m/s; the limits are simple bounds or linear rows, which the
#: QP meets exactly.
RTI_TOL = 1e-7


def check_options_taken(status: str, options: Mapping[str, Any]) -> None:
    """Raise :class:`~icmplan.errors.InputError` when a solve's return ``status`` says the
    solver refused one of ``options`` as it started: IPOPT checks some values (a
    ``linear_solver`` this build lacks) only then, and returns ``Invalid_Option`` from every
    solve, which would otherwise read as one failed solve after another."""
    if status != "Invalid_Option":
        return
    from icmplan.errors import InputError

    hint = ": this CasADi build's IPOPT has MUMPS, not HSL's" if "linear_solver" in options else ""
    raise InputError(f"the solver refused an option's value as it started ({status}){hint}")


@dataclass(frozen=True)
class OCPSpec:
    """Frozen description of the optimal-control problem; :class:`OCP` builds it once.

    Attributes
    ----------
    platform : Platform
    horizon : int
        Number of nodes N (setpoints planned), ≥ 1.
    dt : float or None
        Grid step, s; None = the platform's control period.
    weights : Weights
    solver : "ipopt" | "fatrop" | "sqpmethod"
        IPOPT is the default and the reference. ``sqpmethod`` is the fast option: SQP with a
        Gauss-Newton Hessian and HPIPM on the stage structure (``SQP_DEFAULTS``).
    options : mapping
        Solver options overriding the defaults (IPOPT: ``IPOPT_DEFAULTS``; sqpmethod:
        ``SQP_DEFAULTS``, plus ``qpsol_options`` merged into the HPIPM ones, and
        ``gauss_newton=False`` for the exact Hessian).
    parametrisation : "unit" | "spherical"
        ICM direction as a unit 3-vector (default) or as (phi, theta).
    lateral_accel : float or None
        Hard bound on ``|v·steer_rate|`` per wheel, m/s²; None = only the cost term.
    terminal : "none" | "steer_stop" | "rest"
        ``steer_stop``: steering rates zero at the last node; ``rest``: also speeds zero.
    jit : bool
        Compile the NLP's functions with the C compiler (CasADi JIT).
    slip_penalty : float or None
        Weight of an exact (L1) penalty on violations of the per-wheel coordination equalities
        (parallel rolling direction and speed), through non-negative slacks; None makes them
        hard. A state whose wheels agree on no ICM (after a clipped fallback step, or a bad
        initial state) cannot be coordinated within one step of the steering-acceleration
        limit, and with hard equalities the OCP is then infeasible and IPOPT spends hundreds
        of iterations in restoration. The slacks are fixed at zero (IPOPT removes fixed
        variables, so a normal solve costs nothing more) unless :meth:`OCP.solve` is called
        with ``soft=True``; then the optimiser restores coordination as fast as the limits
        allow, and from a coordinated state the slacks stay zero (exact penalty: the weight
        exceeds the equalities' multipliers). Built for IPOPT only: with the slack
        variables fixed, HPIPM and fatrop were slower, and fatrop did not converge with them
        open (notes/ocp.md); their solves from an uncoordinated state are infeasible
        (fallback).
    rti : bool
        Real-time iteration (sqpmethod only): one Gauss-Newton SQP step per solve from the
        shifted previous plan, accepted when node 0's constraints hold to :data:`RTI_TOL`
        (the setpoint sent is coordinated and within the limits); the plan converges over
        the following steps. The fastest option (notes/ocp.md).
    rti_steps : int
        SQP steps an RTI solve may take until node 0 is accepted (a command change can need
        two; the trade between rejected steps and step time: notes/ocp.md).
    jerk : bool
        Bound the steering and drive jerk (``limits.steer_jerk``, ``drive_jerk``) as hard
        rows on the change of acceleration between nodes, node 0 from the wheels' current
        accelerations (parameters): the plan then satisfies every limit the Ruckig smoother
        enforces. For IPOPT these are rows on consecutive controls; for fatrop and sqpmethod
        the accelerations become states (``x = [s, r, v, a_s, a_v]``), so the stage structure
        is kept. Off by default (the planner's plans and a plain OCP bound rates and
        accelerations only); the MPC turns it on.
    jerk_scale : float
        The jerk rows bound ``jerk_scale·limit`` (0 < scale ≤ 1): a margin for a smoother
        downstream that interpolates the setpoints in continuous time (Ruckig needs more
        jerk between samples than their finite differences show).
    track_floor : float
        The tracking error of node k is weighted by ``1/(|t*_cmd,k|² + (floor·drive_speed)²)``:
        relative to the command, so a slow command is steered to as urgently as a fast one,
        with a floor that keeps a zero command finite.
    """

    platform: Platform
    horizon: int = 20
    dt: float | None = None
    weights: Weights = field(default_factory=Weights)
    solver: Solver = "ipopt"
    options: Mapping[str, Any] = field(default_factory=dict)
    parametrisation: Parametrisation = "unit"
    lateral_accel: float | None = None
    terminal: Terminal = "none"
    jit: bool = False
    slip_penalty: float | None = 1e3
    rti: bool = False
    rti_steps: int = 1
    track_floor: float = 0.1
    jerk: bool = False
    jerk_scale: float = 1.0

    def __post_init__(self) -> None:
        if int(self.horizon) < 1:
            raise ValueError(f"horizon must be ≥ 1, got {self.horizon}")
        object.__setattr__(self, "horizon", int(self.horizon))
        if self.dt is None:
            object.__setattr__(self, "dt", self.platform.dt)
        if not (self.dt is not None and self.dt > 0):
            raise ValueError(f"dt must be positive, got {self.dt}")
        if self.solver not in ("ipopt", "fatrop", "sqpmethod"):
            raise ValueError(f"unknown solver {self.solver!r}")
        if self.parametrisation not in ("unit", "spherical"):
            raise ValueError(f"unknown parametrisation {self.parametrisation!r}")
        if self.terminal not in ("none", "steer_stop", "rest"):
            raise ValueError(f"unknown terminal condition {self.terminal!r}")
        if int(self.rti_steps) < 1:
            raise ValueError(f"rti_steps must be ≥ 1, got {self.rti_steps}")
        if self.rti and self.solver != "sqpmethod":
            raise ValueError("rti (real-time iteration) needs solver='sqpmethod'")
        if not 0.0 < self.jerk_scale <= 1.0:
            raise ValueError(f"jerk_scale must be in (0, 1], got {self.jerk_scale}")
        if self.slip_penalty is not None and not self.slip_penalty > 0:
            raise ValueError(f"slip_penalty must be positive or None, got {self.slip_penalty}")
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))

    @property
    def step(self) -> float:
        """Grid step, s (``dt`` resolved)."""
        assert self.dt is not None
        return float(self.dt)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (for a run file's ``meta``)."""
        return {
            "horizon": self.horizon,
            "dt": self.step,
            "weights": vars(self.weights).copy(),
            "solver": self.solver,
            "options": {k: v for k, v in self.options.items()},
            "parametrisation": self.parametrisation,
            "lateral_accel": self.lateral_accel,
            "terminal": self.terminal,
            "jit": self.jit,
            "slip_penalty": self.slip_penalty,
            "rti": self.rti,
            "rti_steps": self.rti_steps,
            "track_floor": self.track_floor,
            "jerk": self.jerk,
            "jerk_scale": self.jerk_scale,
        }
