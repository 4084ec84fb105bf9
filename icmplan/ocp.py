"""The optimal-control problem shared by the MPC and the offline planner.

One problem, described by a frozen :class:`OCPSpec` and built once into an :class:`OCP` (a
CasADi ``nlpsol`` Function), then solved many times with new parameters and a warm start.

Formulation
-----------
The grid is the output grid of the wheel modules (``dt`` = control period). Node ``k`` =
0..N−1 is the setpoint sent at step k; node −1 is the measured state (the previous setpoint).
Per node the decision variables are

* the spherical ICM as a **signed magnitude and a unit direction**: ``t*_k = rho_k·u_k`` with
  ``|u_k| = 1`` (``u`` is the direction of the scaled twist on the unit sphere, ``rho`` may be
  negative). The direction is defined at standstill (rho = 0), at pure rotation (where phi is
  not) and across phi's wrap-around; reversing is ``rho`` passing through zero with ``u`` and
  the wheels fixed. (``parametrisation="spherical"`` uses ``(phi, theta)`` for ``u`` instead:
  kept for comparison, see ``notes/ocp.md``.)
* per wheel the steering angle ``s_k`` (continuous, not wrapped), its rate ``r_k`` and the
  contact-point speed ``v_k``, as a discrete double integrator (steering) and integrator
  (speed) driven by normalised accelerations: ``r_k = r_{k−1} + dt·a_max·α_k``,
  ``s_k = s_{k−1} + dt·r_k``, ``v_k = v_{k−1} + dt·b_max·β_k``. So the rates and
  accelerations are exactly the finite differences the modules see on the output grid, and their
  bounds are simple bounds: ``|α|, |β| ≤ 1``, ``|r| ≤ rate limit``, ``|v| ≤ speed limit``.

Wheel coupling, for each wheel i with axis velocity ``(a_i, b_i)`` of the *direction* twist
(``kinematics.axis_velocities`` of ``u``):

* parallel: ``a_i sin s_i − b_i cos s_i = 0`` — the rolling direction is parallel to the axis
  velocity. Smooth, blind to the two branches (s and s + pi), independent of rho (so it is
  regular at standstill), and harmless where the ICM crosses the steering axis (a = b = 0: the
  angle is free there and its rate is still bounded);
* speed: ``v_i = rho·(a_i cos s_i + b_i sin s_i + omega_u·d_i)``, the contact-point speed of
  :func:`icmplan.kinematics.wheel_setpoints` at the chosen branch.

For IPOPT both equalities carry exact-L1 slacks (``OCPSpec.slip_penalty``), fixed at zero
unless a solve asks for ``soft=True``: from wheels that agree on no ICM (after a fallback step
clipped wheel by wheel) the steering-acceleration limit cannot coordinate them within one
step, and the hard problem is infeasible.

Inequalities per wheel and node: drive-motor limit with the compensation term (SPEC §2),
``|v + R·(d/R − kappa)·r| ≤ drive_speed``; optionally the lateral (centripetal) acceleration
``|v·r| ≤ lateral_accel``; and the platform's command limits on ``t*``.

Cost: the tracking error of the scaled twist ``‖rho·u − t*_cmd‖²`` relative to the command,
plus small penalties on the normalised steering and drive accelerations and on the lateral
acceleration ``v·r`` (without it the optimiser steers a moving wheel to shed speed faster than
the drive may brake, e.g. swings the wheels by pi to reverse).

Variables are ordered stage by stage (``u_0, x_1, u_1, …, x_N``) and the constraints as
"dynamics, then path constraints" per stage, so structure-exploiting solvers (fatrop) see the
OCP structure; IPOPT does not care. Solvers: IPOPT (the default and the reference), fatrop,
and CasADi's ``sqpmethod`` with a Gauss-Newton Hessian and HPIPM on the stage structure,
iterated to convergence or, with ``OCPSpec(rti=True)``, one step per solve (real-time
iteration; the fastest option). Every solve goes through ``Function.buffer`` (no numpy/DM
conversion per call).

For the planner: build an :class:`OCPSpec` with ``horizon`` = the number of steps of the whole
scenario, pass the known command profile to :meth:`OCP.solve` and optionally a terminal
condition (``terminal="rest"``: wheels stopped, speeds zero at the end).
"""

from __future__ import annotations

import contextlib
import enum
import math
import os
import shutil
import tempfile
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import casadi as ca
import numpy as np

from icmplan.kinematics import (
    axis_velocities,
    icm_to_twist,
    nearest_branch,
    unscaled_twist,
    wheel_direction,
)
from icmplan.platform import Platform
from icmplan.state import WheelState

__all__ = [
    "NLP",
    "OCP",
    "Guess",
    "OCPLayout",
    "OCPResult",
    "OCPSpec",
    "Parametrisation",
    "SolveStatus",
    "Solver",
    "Terminal",
    "Weights",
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
        # MUMPS's MC64 permuting scaling and its scaling, recomputed every call: off saves
        # ~1.8 ms of a 5-6 ms warm one-iteration call at N = 20 with no change in the
        # iteration counts (notes/mpc.md).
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


def ipopt_receding(barrier: float = 1e-4) -> dict[str, Any]:
    """IPOPT options of the MPC's receding-horizon solves (over :data:`IPOPT_DEFAULTS`): the
    barrier parameter held at ``barrier`` instead of being driven to zero.

    An interior-point method warm-starts badly from a point on the boundary of its bounds:
    when a command change moves the active set of the (nearly bang-bang) optimum, IPOPT
    driving mu to 0 needed 12-21 iterations from the shifted plan, its steps cut short by the
    fraction-to-boundary rule. Held at mu = 1e-4, each solve returns the minimiser of the
    barrier problem -- strictly inside every bound, the equalities (the coordination) still
    to ``constr_viol_tol`` -- the shifted barrier solution is a centred start for the next,
    and the hard steps take 5-10 iterations. Closed loop at 20 ms, fallback 0-77 % -> 0-1 %
    of steps at Care-O-bot's limits, with the exact optimum's tracking (notes/mpc.md, fourth
    session). 1e-3 and 1e-5 were slower; the planner and a plain :class:`OCP` keep the exact
    optimum.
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
    }


FATROP_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {"print_level": 0, "tol": 1e-8, "max_iter": 200}
)

#: sqpmethod options (the fast option): exact-Hessian SQP whose QPs are solved by HPIPM with
#: the OCP's stage structure (a Riccati recursion; see notes/mpc.md). Warm-started from the
#: shifted previous solution it converges in 1–3 iterations; ``max_iter`` bounds the time of a
#: hard step (a step that does not converge falls back in the MPC). ``qpsol_options`` given in
#: ``OCPSpec.options`` are merged into the defaults below.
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
#: HPIPM: "balance" mode and mu0 = 1 took RTI steps from 2.74 to 2.12 ms median (slalom,
#: N = 20, one run, quiet machine); "speed" modes failed often (notes/mpc.md).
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
        variables fixed, HPIPM and fatrop were 2-3x slower, and fatrop did not converge with
        them open; their solves from an uncoordinated state are infeasible (fallback).
    rti : bool
        Real-time iteration (sqpmethod only): one Gauss-Newton SQP step per solve from the
        shifted previous plan, accepted when node 0's constraints hold to :data:`RTI_TOL`
        (the setpoint sent is coordinated and within the limits); the plan converges over
        the following steps. The fastest option (notes/mpc.md).
    rti_steps : int
        SQP steps an RTI solve may take until node 0 is accepted (a command change can need
        two: on the benchmark stream at N = 20, 1 step rejected 1.7 % of steps with p99
        3.9 ms; 2 steps rejected none with p99 6.8 ms).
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


class SolveStatus(enum.Enum):
    """What a solve ended with, whatever the solver (:attr:`OCPResult.code`)."""

    SOLVED = "solved"
    #: Stopped at its wall- or CPU-time limit (the MPC's deadline); the iterate is returned.
    TIME_LIMIT = "time_limit"
    ITERATION_LIMIT = "iteration_limit"
    INFEASIBLE = "infeasible"
    #: A real-time iteration whose first node misses its constraints.
    RTI_REJECTED = "rti_rejected"
    #: Non-finite iterate, solver exception, or any other failure.
    FAILED = "failed"

    @classmethod
    def of(cls, success: bool, status: str) -> SolveStatus:
        """From a solver's return status string (IPOPT, sqpmethod, fatrop, RTI)."""
        if status.startswith("RTI_First_Node"):
            return cls.RTI_REJECTED
        if success:
            return cls.SOLVED
        low = status.lower()
        if "walltime" in low or "cputime" in low or "time_limit" in low:
            return cls.TIME_LIMIT
        if "iteration" in low or "max_iter" in low or low == "solver_ret_limited":
            return cls.ITERATION_LIMIT
        if "infeasib" in low:
            return cls.INFEASIBLE
        return cls.FAILED


@dataclass(frozen=True)
class Guess:
    """Primal (and optionally dual) starting point for :meth:`OCP.solve`.

    Attributes
    ----------
    x : ndarray, shape (n_x,)
        Stacked decision variables (the layout of :class:`OCP`).
    lam_x, lam_g : ndarray or None
        Multipliers of the bounds and constraints (warm start of the duals).
    """

    x: np.ndarray
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None


@dataclass(frozen=True)
class OCPResult:
    """One solve. A solver that does not converge returns this with ``success=False``.

    Attributes
    ----------
    success : bool
    status : str
        Solver return status (IPOPT: ``"Solve_Succeeded"``, ``"Infeasible_Problem_Detected"``,
        ``"Maximum_CpuTime_Exceeded"``, ...).
    message : str
    solve_ms : float
        Wall time of the solver call, ms.
    iterations : int
    cost : float
    steer, steer_rate, steer_accel : ndarray, shape (N, W)
        rad, rad/s, rad/s² at nodes 0..N−1 (rates are finite differences on the grid).
    speed, speed_rate : ndarray, shape (N, W)
        Contact-point speed, m/s, and its rate, m/s².
    rho : ndarray, shape (N,)
        Signed magnitude of the scaled twist, m/s.
    direction : ndarray, shape (N, 3)
        Unit direction ``u`` of the scaled twist.
    icm : ndarray, shape (N, 3)
        ``(rho, phi, theta)`` with signed rho.
    twist : ndarray, shape (N, 3)
        ``(vx, vy, omega)`` of the plan.
    guess : Guess
        This solution as a starting point (shift it with :meth:`OCP.shift`).
    code : SolveStatus
        ``status`` as an enum (solver-independent).
    """

    success: bool
    status: str
    message: str
    solve_ms: float
    iterations: int
    cost: float
    steer: np.ndarray
    steer_rate: np.ndarray
    steer_accel: np.ndarray
    speed: np.ndarray
    speed_rate: np.ndarray
    rho: np.ndarray
    direction: np.ndarray
    icm: np.ndarray
    twist: np.ndarray
    guess: Guess = field(repr=False)
    code: SolveStatus = SolveStatus.FAILED

    def __repr__(self) -> str:
        return (
            f"OCPResult(success={self.success}, status={self.status!r}, "
            f"solve_ms={self.solve_ms:.2f}, iterations={self.iterations}, cost={self.cost:.3g}, "
            f"N={len(self.rho)})"
        )


def _frozen(a: Any) -> np.ndarray:
    out = np.array(a)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class OCPLayout:
    """Frozen description of an :class:`OCP`'s NLP: where every variable, row and parameter is.

    Every index array holds positions in the decision vector ``x`` (length ``n_x``), one row
    per node k = 0..N−1 (the setpoint sent at step k is node 0); arrays are read-only.

    Attributes
    ----------
    horizon, n_wheels : int
        N and W.
    n_x, n_g, n_p : int
        Lengths of the decision vector, the constraint vector and the parameter vector.
    nu, nx, n_stage : int
        Per stage: controls ``u_k``, state after the step ``x_{k+1}``, and their sum. The
        decision vector is ``[u_0, x_1, u_1, x_2, …, u_{N−1}, x_N]``.
    alpha, beta : ndarray (N, W)
        Normalised steering and drive accelerations (``|·| ≤ 1``): the acceleration of node k
        is ``limit·alpha``.
    rho : ndarray (N,)
        Signed magnitude of the scaled twist, m/s.
    direction : ndarray (N, 3) or (N, 2)
        Unit direction ``u`` of the scaled twist (``"unit"``), or ``(phi, theta)``.
    slack : ndarray (N, 4W) or (N, 0)
        Coordination slacks ``[par+, par−, speed+, speed−]`` (fixed at 0 unless soft).
    steer, rate, speed : ndarray (N, W)
        Steering angle, rad, its rate, rad/s, and contact-point speed, m/s, at node k.
    steer_accel, drive_accel : ndarray (N, W) or (N, 0)
        Steering and drive accelerations as states (only with ``OCPSpec.jerk``: the jerk
        bounds are rows on their differences).
    lbx, ubx, ubx_soft : ndarray (n_x,)
        Bounds of ``x``; ``ubx_soft`` opens the slacks (a soft solve).
    lbg, ubg : ndarray (n_g,)
        Bounds of ``g`` (equal for equalities).
    g_stage : tuple of slice
        Rows of stage k (its dynamics first, then its path constraints), k = 0..N−1.
    g_terminal : slice
        Rows of the terminal condition (empty for ``terminal="none"``).
    ng_stage : tuple of int
        Path rows per stage k = 0..N (the last: terminal rows), without the dynamics rows
        (the structure fatrop and HPIPM are given).
    p_steer, p_rate, p_speed, p_steer_accel, p_drive_accel : slice
        The measured wheel state in ``p``: angles, rates, speeds, and the current steering
        and drive accelerations (used by the jerk rows).
    p_cmd : slice
        The command per node, scaled twist ``(vx, vy, omega·d_max)``, node after node
        (``p[p_cmd].reshape(N, 3)``).
    p_norm : slice
        The tracking normaliser per node, 1/(m/s)².
    """

    horizon: int
    n_wheels: int
    n_x: int
    n_g: int
    n_p: int
    nu: int
    nx: int
    n_stage: int
    alpha: np.ndarray
    beta: np.ndarray
    rho: np.ndarray
    direction: np.ndarray
    slack: np.ndarray
    steer: np.ndarray
    rate: np.ndarray
    speed: np.ndarray
    steer_accel: np.ndarray
    drive_accel: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    ubx_soft: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    g_stage: tuple[slice, ...]
    g_terminal: slice
    ng_stage: tuple[int, ...]
    p_steer: slice
    p_rate: slice
    p_speed: slice
    p_steer_accel: slice
    p_drive_accel: slice
    p_cmd: slice
    p_norm: slice


@dataclass(frozen=True, eq=False)
class NLP:
    """The symbolic NLP of an :class:`OCP` (CasADi SX), for a caller that extends it.

    ``minimise f(x, p) subject to lbg ≤ g(x, p) ≤ ubg, lbx ≤ x ≤ ubx`` with the bounds and
    indices of ``layout``. To extend it (the planner does), stack new variables after ``x``
    and new rows after ``g``, evaluate the OCP's part at your own symbols with
    :meth:`evaluate` (``p`` may be an expression, e.g. start angles that are decision
    variables), concatenate the bounds, and build your own ``nlpsol``::

        nlp = ocp.nlp()
        z = ca.SX.sym("z", nlp.layout.n_x)
        f, g = nlp.evaluate(z, p_expr)
        solver = ca.nlpsol("mine", "ipopt", {"x": ca.vertcat(z, extra), "p": q,
                                              "f": f + f_extra, "g": ca.vertcat(g, g_extra)})

    Attributes
    ----------
    x, p : casadi.SX
        Decision and parameter vectors (columns of length ``n_x`` and ``n_p``).
    f : casadi.SX
        The cost (scalar).
    g : casadi.SX
        The constraints (length ``n_g``).
    layout : OCPLayout
    """

    x: Any
    p: Any
    f: Any
    g: Any
    layout: OCPLayout

    def function(self) -> ca.Function:
        """``(x, p) -> (f, g)`` as a CasADi Function."""
        return ca.Function(
            "icmplan_ocp_nlp", [self.x, self.p], [self.f, self.g], ["x", "p"], ["f", "g"]
        )

    def evaluate(self, x: Any, p: Any) -> tuple[Any, Any]:
        """Cost and constraints at the (symbolic or numeric) ``x`` and ``p``."""
        f, g = self.function()(x, p)
        return f, g


class OCP:
    """The NLP of an :class:`OCPSpec`, built once; :meth:`solve` per step.

    Layout of the decision vector, stage by stage for k = 0..N−1: controls
    ``[α (W), β (W), rho, dir (3 or 2)]`` then the state after the step
    ``x_{k+1} = [s_k (W), r_k (W), v_k (W)]``. The initial state ``x_0`` (the measured previous
    setpoint) is a parameter.
    """

    def __init__(
        self,
        spec: OCPSpec,
        solver: bool | ca.Function = True,
        bounds: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """``solver``: True builds the ``nlpsol``; False defers it (``layout``, :meth:`nlp`,
        :meth:`params`, the guesses and :meth:`shift` work, :meth:`solve` needs
        :meth:`attach`); a ``casadi.Function`` is a solver built before for the same structure
        (e.g. loaded from disk), checked against the layout's sizes and used as it is. With
        such a solver, ``bounds`` (:meth:`bounds` of an OCP of an equal spec) skips the
        symbolic build too: the layout comes from them, and :meth:`nlp` is not available."""
        self.spec = spec
        p = spec.platform
        self.n_wheels = w = p.n_wheels
        self.horizon = n = spec.horizon
        self.nd = 3 if spec.parametrisation == "unit" else 2
        # HPIPM and fatrop were 2-3x slower with the (fixed) slack variables: IPOPT only.
        soft = spec.slip_penalty is not None and spec.solver == "ipopt"
        self.n_slack = 4 * w if soft else 0
        self.nu = 2 * w + 1 + self.nd + self.n_slack
        # With jerk rows, structure-exploiting solvers get the accelerations as states (the
        # rows stay within a stage); IPOPT gets rows on consecutive controls (fewer variables).
        self._acc_states = spec.jerk and spec.solver != "ipopt"
        self.nx = 5 * w if self._acc_states else 3 * w
        self.n_stage = self.nu + self.nx
        t0 = time.perf_counter()
        self.solver: ca.Function | None = None
        self._nlp: NLP | None = None
        if bounds is not None and isinstance(solver, ca.Function):
            b = {k: np.asarray(bounds[k], float) for k in ("lbx", "ubx", "lbg", "ubg")}
            self.n_x, self.n_g = len(b["lbx"]), len(b["lbg"])
            ng_stage = [int(v) for v in np.asarray(bounds["ng_stage"])]
            if len(ng_stage) != n + 1:  # N stages and the terminal rows
                raise ValueError(f"bounds of another horizon: {len(ng_stage) - 1} ≠ {n}")
            self.layout = self._make_layout(
                list(b["lbx"]),
                list(b["ubx"]),
                list(b["lbg"]),
                list(b["ubg"]),
                ng_stage,
                int(np.asarray(bounds["n_p"]).ravel()[0]),
            )
        else:
            self._build(solver is True)
        if isinstance(solver, ca.Function):
            self.attach(solver)
        self.build_s = time.perf_counter() - t0
        del n

    # ------------------------------------------------------------------ build
    def _direction(self, d: Any) -> Any:
        if self.spec.parametrisation == "unit":
            return d
        phi, theta = d[0], d[1]
        return ca.vertcat(ca.cos(theta) * ca.cos(phi), ca.cos(theta) * ca.sin(phi), ca.sin(theta))

    def _build(self, make_solver: bool = True) -> None:
        spec, p = self.spec, self.spec.platform
        lim = p.limits
        w, n, dt = self.n_wheels, self.horizon, spec.step
        wts = spec.weights
        dmax = p.d_max
        rr = p.radii * p.comp_factors  # m per steering rad: contact-point equivalent of comp
        offs = p.offsets

        x0 = ca.SX.sym("x0", 3 * w)  # measured steer, rate, speed
        acc0 = ca.SX.sym("acc0", 2 * w)  # measured steering and drive accelerations
        cmd = ca.SX.sym("cmd", 3, n)  # scaled command twist per node
        nrm = ca.SX.sym("nrm", n)  # tracking normaliser per node, 1/(m/s)²
        params = ca.vertcat(x0, acc0, ca.vec(cmd), nrm)

        xs: list[Any] = []
        lbx: list[float] = []
        ubx: list[float] = []
        gs: list[Any] = []
        lbg: list[float] = []
        ubg: list[float] = []
        eq: list[bool] = []
        cost: Any = 0
        resid: list[Any] = []
        ng_stage: list[int] = []

        big = 1e3
        dir_lb = [-1.5] * 3 if self.nd == 3 else [-big, -big]
        dir_ub = [1.5] * 3 if self.nd == 3 else [big, big]
        rho_max = 2.0 * math.sqrt(
            (lim.max_translation or lim.drive_speed * 2) ** 2
            + ((lim.max_rotation or 1e3) * dmax) ** 2
        )

        def add_g(expr: Any, lo: Any, hi: Any, is_eq: bool) -> int:
            m = expr.numel()
            gs.append(expr)
            lbg.extend(np.broadcast_to(lo, (m,)).tolist())
            ubg.extend(np.broadcast_to(hi, (m,)).tolist())
            eq.extend([is_eq] * m)
            return m

        xk = ca.vertcat(x0, acc0) if self._acc_states else x0
        acc_prev: tuple[Any, Any] = (acc0[:w], acc0[w:])
        for k in range(n):
            alpha = ca.SX.sym(f"alpha_{k}", w)
            beta = ca.SX.sym(f"beta_{k}", w)
            rho = ca.SX.sym(f"rho_{k}")
            dvar = ca.SX.sym(f"dir_{k}", self.nd)
            sig = ca.SX.sym(f"slack_{k}", self.n_slack)
            uk = ca.vertcat(alpha, beta, rho, dvar, sig)
            xs.append(uk)
            lbx += [-1.0] * (2 * w) + [-rho_max] + dir_lb + [0.0] * self.n_slack
            ubx += [1.0] * (2 * w) + [rho_max] + dir_ub + [0.0] * self.n_slack
            soft_par: Any = 0.0
            soft_spd: Any = 0.0
            if self.n_slack:  # violation = slack+ − slack−, both ≥ 0, penalised (exact L1)
                assert spec.slip_penalty is not None
                soft_par = sig[:w] - sig[w : 2 * w]
                soft_spd = sig[2 * w : 3 * w] - sig[3 * w :]
                cost = cost + spec.slip_penalty * ca.sum1(sig)

            s_prev, r_prev, v_prev = xk[:w], xk[w : 2 * w], xk[2 * w : 3 * w]
            r_k = r_prev + dt * lim.steer_accel * alpha
            s_k = s_prev + dt * r_k
            v_k = v_prev + dt * lim.drive_accel * beta
            xnext = ca.SX.sym(f"x_{k + 1}", self.nx)
            # dynamics (gap-closing) first, then the path constraints of this stage
            m = 0
            acc_s, acc_v = lim.steer_accel * alpha, lim.drive_accel * beta
            js = spec.jerk_scale * lim.steer_jerk * dt
            jv = spec.jerk_scale * lim.drive_jerk * dt
            if self._acc_states:
                add_g(xnext - ca.vertcat(s_k, r_k, v_k, acc_s, acc_v), 0.0, 0.0, True)
                # Jerk: the change of acceleration from the previous node (the measured one
                # for node 0) within jerk·dt, a linear row on this stage's (x_k, u_k).
                m += add_g(acc_s - xk[3 * w : 4 * w], -js, js, False)
                m += add_g(acc_v - xk[4 * w :], -jv, jv, False)
            else:
                add_g(xnext - ca.vertcat(s_k, r_k, v_k), 0.0, 0.0, True)
                if spec.jerk:  # IPOPT: rows on consecutive controls (no stage structure)
                    # normalised like alpha and beta (rows of order 1 for IPOPT's scaling)
                    na, nb = 1.0 / lim.steer_accel, 1.0 / lim.drive_accel
                    m += add_g(na * (acc_s - acc_prev[0]), -js * na, js * na, False)
                    m += add_g(nb * (acc_v - acc_prev[1]), -jv * nb, jv * nb, False)
            acc_prev = (acc_s, acc_v)
            u = self._direction(dvar)
            tw_dir = unscaled_twist(u, dmax)  # (vx, vy, omega) of the unit direction
            ax, ay = axis_velocities(p, tw_dir)
            m += add_g(ax * ca.sin(s_k) - ay * ca.cos(s_k) - soft_par, 0.0, 0.0, True)
            speed = rho * (ax * ca.cos(s_k) + ay * ca.sin(s_k) + tw_dir[2] * ca.DM(offs))
            m += add_g(v_k - speed - soft_spd, 0.0, 0.0, True)
            if self.nd == 3:
                m += add_g(ca.sumsqr(dvar), 1.0, 1.0, True)
            m += add_g(v_k + ca.DM(rr) * r_k, -lim.drive_speed, lim.drive_speed, False)
            if spec.lateral_accel is not None:
                m += add_g(v_k * r_k, -spec.lateral_accel, spec.lateral_accel, False)
            if lim.max_translation is not None:
                m += add_g(
                    rho * rho * (u[0] * u[0] + u[1] * u[1]), -ca.inf, lim.max_translation**2, False
                )
            if lim.max_rotation is not None:
                m += add_g(rho * u[2], -lim.max_rotation * dmax, lim.max_rotation * dmax, False)
            ng_stage.append(m)

            tstar = rho * u
            err = tstar - cmd[:, k]
            w_track = wts.track * (wts.track_first if k == 0 else 1.0)
            cost += w_track * ca.sumsqr(err) * nrm[k]
            cost += wts.steer_accel * ca.sumsqr(alpha) + wts.drive_accel * ca.sumsqr(beta)
            cost += wts.lateral * ca.sumsqr(v_k * r_k) / lim.drive_accel**2
            cost += wts.steer_rate * ca.sumsqr(r_k) / lim.steer_rate**2
            # The same cost as a sum of squares (Gauss-Newton Hessian of the fast option).
            resid.append(math.sqrt(w_track) * ca.sqrt(nrm[k]) * err)
            resid.append(math.sqrt(wts.steer_accel) * alpha)
            resid.append(math.sqrt(wts.drive_accel) * beta)
            resid.append(math.sqrt(wts.lateral) / lim.drive_accel * v_k * r_k)
            resid.append(math.sqrt(wts.steer_rate) / lim.steer_rate * r_k)

            xs.append(xnext)
            sb = 1e4  # steering angle itself is unbounded (continuous); keep finite for fatrop
            lbx += [-sb] * w + [-lim.steer_rate] * w + [-lim.drive_speed] * w
            ubx += [sb] * w + [lim.steer_rate] * w + [lim.drive_speed] * w
            if self._acc_states:
                lbx += [-lim.steer_accel] * w + [-lim.drive_accel] * w
                ubx += [lim.steer_accel] * w + [lim.drive_accel] * w
            xk = xnext

        m = 0
        if spec.terminal in ("steer_stop", "rest"):
            m += add_g(xk[w : 2 * w], 0.0, 0.0, True)
        if spec.terminal == "rest":
            m += add_g(xk[2 * w : 3 * w], 0.0, 0.0, True)
        ng_stage.append(m)

        x = ca.vertcat(*xs)
        g = ca.vertcat(*gs) if gs else ca.SX(0, 1)
        nlp = {"x": x, "p": params, "f": cost, "g": g}
        self.n_x = x.numel()
        self.n_g = g.numel()
        self.layout = self._make_layout(lbx, ubx, lbg, ubg, ng_stage, params.numel())
        self._nlp = NLP(x, params, cost, g, self.layout)

        opts: dict[str, Any] = {"expand": True, "print_time": False, "error_on_fail": False}
        if spec.solver == "ipopt":
            opts["ipopt"] = {**IPOPT_DEFAULTS, **spec.options}
        elif spec.solver == "fatrop":
            nxs = [0] + [self.nx] * n
            nus = [self.nu] * n + [0]
            opts.update(
                {
                    "structure_detection": "manual",
                    "N": n,
                    "nx": nxs,
                    "nu": nus,
                    "ng": ng_stage,
                    "equality": eq,
                    "fatrop": {**FATROP_DEFAULTS, **spec.options},
                }
            )
        else:
            sqp = {**SQP_DEFAULTS, **(RTI_DEFAULTS if spec.rti else {}), **spec.options}
            qpo: dict[str, Any] = {"error_on_fail": False}
            if sqp["qpsol"] == "hpipm":
                # The stage layout of the module docstring is HPIPM's: [x0 u0 x1 u1 ...] with
                # x0 empty (the measured state is a parameter), rows [gap0 con0 gap1 con1 ...].
                qpo.update(
                    {
                        "N": n,
                        "nx": [0] + [self.nx] * n,
                        "nu": [self.nu] * n + [0],
                        "ng": ng_stage,
                        "hpipm": dict(HPIPM_DEFAULTS),
                    }
                )
            elif sqp["qpsol"] == "qrqp":
                qpo.update({"print_iter": False, "print_header": False})
            if (
                sqp.pop("gauss_newton", True)
                and sqp.get("hessian_approximation") != "limited-memory"
            ):
                # Gauss-Newton Hessian 2·JᵀJ of the residuals: positive semidefinite, so every
                # QP is convex (the exact Lagrangian Hessian is indefinite near rho = 0 and
                # HPIPM's steps then blow up the multipliers).
                r = ca.vertcat(*resid)
                jr = ca.jacobian(r, x)
                lam_f = ca.SX.sym("lam_f")
                lam_g = ca.SX.sym("lam_g", g.numel())
                hgn = 2.0 * lam_f * ca.mtimes(jr.T, jr)
                sqp["hess_lag"] = ca.Function(
                    "hess_gn",
                    [x, params, lam_f, lam_g],
                    [hgn],
                    ["x", "p", "lam:f", "lam:g"],
                    ["hess:gamma:x:x"],
                )
            user_qpo = dict(spec.options.get("qpsol_options", {}))
            if "hpipm" in user_qpo and "hpipm" in qpo:
                user_qpo["hpipm"] = {**qpo["hpipm"], **user_qpo["hpipm"]}
            qpo.update(user_qpo)
            sqp["qpsol_options"] = qpo
            opts.update(sqp)
        if not make_solver:
            return
        if spec.jit:
            with _jit_workdir() as tmp:
                opts.update(_jit_options(tmp))
                solver = ca.nlpsol("icmplan_ocp", spec.solver, nlp, opts)
        else:
            solver = ca.nlpsol("icmplan_ocp", spec.solver, nlp, opts)
        self.attach(solver)

    def attach(self, solver: ca.Function) -> None:
        """Solve with ``solver``, an ``nlpsol`` of this structure built before (by another
        :class:`OCP` of an equal spec, or loaded with ``casadi.Function.load``). Its sizes are
        checked against the layout: ValueError when they differ."""
        lay = self.layout
        want = {"x0": lay.n_x, "p": lay.n_p, "lbg": lay.n_g, "lam_g0": lay.n_g}
        try:
            got = {k: solver.size1_in(solver.index_in(k)) for k in want}
        except RuntimeError as exc:
            raise ValueError(f"not an nlpsol: {exc}") from exc
        if got != want:
            raise ValueError(f"solver of another structure: sizes {got}, this OCP {want}")
        self.solver = solver
        # Zero-copy calls through persistent arrays (Function.buffer): converting the eight
        # numpy inputs to DM and the outputs back took ~0.8 ms per call, a third of an RTI
        # step (notes/mpc.md).
        sv = solver
        self._in = {
            sv.name_in(i): np.zeros(sv.size1_in(i) * sv.size2_in(i)) for i in range(sv.n_in())
        }
        self._out = {
            sv.name_out(i): np.zeros(sv.size1_out(i) * sv.size2_out(i)) for i in range(sv.n_out())
        }
        self._buf: Any  # casadi's stubs want an explicit byte size; the typemap takes it
        self._buf, self._trigger = sv.buffer()
        for i in range(sv.n_in()):
            self._buf.set_arg(i, self._in[sv.name_in(i)].data)
        for i in range(sv.n_out()):
            self._buf.set_res(i, self._out[sv.name_out(i)].data)
        self._in["lbx"][:] = lay.lbx  # constant bounds: set once; ubx per solve (soft)
        self._in["lbg"][:] = lay.lbg
        self._in["ubg"][:] = lay.ubg

    def _make_layout(
        self,
        lbx: list[float],
        ubx: list[float],
        lbg: list[float],
        ubg: list[float],
        ng_stage: list[int],
        n_p: int,
    ) -> OCPLayout:
        w, n, nd, ns = self.n_wheels, self.horizon, self.nd, self.n_slack
        base = np.arange(n) * self.n_stage
        xb = base + self.nu
        n_acc = self.nx - 3 * w
        ubx_soft = np.array(ubx, float)
        i_slack = base[:, None] + 2 * w + 1 + nd + np.arange(ns)
        ubx_soft[i_slack.ravel()] = 10.0  # above any violation (≲ 3)
        rows: list[slice] = []
        r0 = 0
        for k in range(n):
            r1 = r0 + self.nx + ng_stage[k]
            rows.append(slice(r0, r1))
            r0 = r1
        nc = 3 * n
        return OCPLayout(
            horizon=n,
            n_wheels=w,
            n_x=self.n_x,
            n_g=self.n_g,
            n_p=n_p,
            nu=self.nu,
            nx=self.nx,
            n_stage=self.n_stage,
            alpha=_frozen(base[:, None] + np.arange(w)),
            beta=_frozen(base[:, None] + w + np.arange(w)),
            rho=_frozen(base + 2 * w),
            direction=_frozen(base[:, None] + 2 * w + 1 + np.arange(nd)),
            slack=_frozen(i_slack),
            steer=_frozen(xb[:, None] + np.arange(w)),
            rate=_frozen(xb[:, None] + w + np.arange(w)),
            speed=_frozen(xb[:, None] + 2 * w + np.arange(w)),
            steer_accel=_frozen(xb[:, None] + 3 * w + np.arange(n_acc // 2)),
            drive_accel=_frozen(xb[:, None] + 3 * w + n_acc // 2 + np.arange(n_acc // 2)),
            lbx=_frozen(np.array(lbx, float)),
            ubx=_frozen(np.array(ubx, float)),
            ubx_soft=_frozen(ubx_soft),
            lbg=_frozen(np.array(lbg, float)),
            ubg=_frozen(np.array(ubg, float)),
            g_stage=tuple(rows),
            g_terminal=slice(r0, self.n_g),
            ng_stage=tuple(ng_stage),
            p_steer=slice(0, w),
            p_rate=slice(w, 2 * w),
            p_speed=slice(2 * w, 3 * w),
            p_steer_accel=slice(3 * w, 4 * w),
            p_drive_accel=slice(4 * w, 5 * w),
            p_cmd=slice(5 * w, 5 * w + nc),
            p_norm=slice(5 * w + nc, 5 * w + nc + n),
        )

    def nlp(self) -> NLP:
        """The symbolic NLP (x, p, f, g) and its layout, for a caller that extends it and
        builds its own solver (see :class:`NLP`)."""
        if self._nlp is None:
            raise RuntimeError("OCP made from a solver and bounds: no symbolic NLP")
        return self._nlp

    def bounds(self) -> dict[str, np.ndarray]:
        """The arrays that, with this OCP's solver, make an equal OCP without the symbolic
        build (``OCP(spec, solver, bounds)``; e.g. stored next to the solver on disk)."""
        lay = self.layout
        return {
            "lbx": np.array(lay.lbx),
            "ubx": np.array(lay.ubx),
            "lbg": np.array(lay.lbg),
            "ubg": np.array(lay.ubg),
            "ng_stage": np.array(lay.ng_stage, dtype=np.int64),
            "n_p": np.array([lay.n_p], dtype=np.int64),
        }

    # ------------------------------------------------------------------ guesses
    def params(
        self, state: WheelState, commands: np.ndarray, steer_accel: Any = None
    ) -> np.ndarray:
        """Parameter vector (``layout.p_*``) from the measured state, the command twists
        (N, 3) and the wheels' current steering acceleration, rad/s² (W,; default 0; the
        drive's is ``state.speed_rate``)."""
        c = np.asarray(commands, dtype=float).reshape(self.horizon, 3)
        cs = c.copy()
        cs[:, 2] *= self.spec.platform.d_max
        w = self.n_wheels
        acc = np.zeros(w) if steer_accel is None else np.asarray(steer_accel, float)
        floor = self.spec.track_floor * self.spec.platform.limits.drive_speed
        nrm = 1.0 / (np.sum(cs * cs, axis=1) + floor * floor)
        return np.concatenate(
            [state.steer, state.steer_rate, state.speed, acc, state.speed_rate, cs.reshape(-1), nrm]
        )

    def guess_from_command(self, state: WheelState, commands: np.ndarray) -> Guess:
        """A cold-start guess: the wheels turned toward each node's command within the limits.

        Each wheel follows a braking-curve profile (rate and acceleration limited) toward the
        setpoint of the command on the branch nearest its angle; the ICM direction of each node
        is the one the guessed wheel angles agree on best, signed toward the command, and rho
        the command's component along it. This breaks the saddle at rest (where the cost has
        no gradient in the ICM direction) without pointing the ICM where the wheels cannot be.
        """
        p = self.spec.platform
        lim = p.limits
        n, dt = self.horizon, self.spec.step
        c = np.asarray(commands, dtype=float).reshape(n, 3)
        x = np.zeros(self.n_x)
        s_prev = np.asarray(state.steer, float).copy()
        v_prev = np.asarray(state.speed, float).copy()
        r_prev = np.asarray(state.steer_rate, float).copy()
        u_prev = _direction_of_wheels(p, s_prev)
        da, dr, dv = lim.steer_accel * dt, lim.steer_rate, lim.drive_accel * dt
        for k in range(n):
            tstar = c[k].copy()
            tstar[2] *= p.d_max
            mag = float(np.linalg.norm(tstar))
            if mag > 1e-9:
                target = _branch_nearest(p, tstar / mag, s_prev)
            else:
                target = s_prev
            e = target - s_prev
            want = np.sign(e) * np.minimum(dr, np.sqrt(2.0 * lim.steer_accel * np.abs(e)))
            r_k = np.clip(np.clip(want, r_prev - da, r_prev + da), -dr, dr)
            s_k = s_prev + dt * r_k
            u = _direction_of_wheels(p, s_k)
            if float(u @ tstar) < 0.0 or (mag <= 1e-9 and float(u @ u_prev) < 0.0):
                u = -u
            rho_k = float(u @ tstar)
            v_k = rho_k * _speed_factor(p, u, s_k)
            v_k = np.clip(np.clip(v_k, v_prev - dv, v_prev + dv), -lim.drive_speed, lim.drive_speed)
            self._set_stage(x, k, (r_prev, v_prev), (s_k, r_k, v_k), rho_k, u)
            s_prev, r_prev, v_prev, u_prev = s_k, r_k, v_k, u
        return Guess(x)

    def guess_hold(self, state: WheelState, commands: np.ndarray, rho: float = 1e-3) -> Guess:
        """A nearly feasible guess: wheels held (braking any steering rate), ICM direction the
        one the wheels agree on, signed toward the first non-zero command, and a small rho
        ramp along it so that the cost has a gradient toward the command's direction (at
        rho = 0 the ICM direction is a saddle)."""
        p = self.spec.platform
        lim = p.limits
        n, dt = self.horizon, self.spec.step
        c = np.asarray(commands, dtype=float).reshape(n, 3) * np.array([1.0, 1.0, p.d_max])
        x = np.zeros(self.n_x)
        s_prev = np.asarray(state.steer, float).copy()
        r_prev = np.asarray(state.steer_rate, float).copy()
        v_prev = np.asarray(state.speed, float).copy()
        nz = np.flatnonzero(np.linalg.norm(c, axis=1) > 1e-9)
        ref = c[nz[0]] if len(nz) else None
        da, dv = lim.steer_accel * dt, lim.drive_accel * dt
        for k in range(n):
            r_k = np.clip(0.0, r_prev - da, r_prev + da)
            s_k = s_prev + dt * r_k
            u = _direction_of_wheels(p, s_k)
            if ref is not None and float(u @ ref) < 0.0:
                u = -u
            f = _speed_factor(p, u, s_k)
            # Keep the measured speeds' sign (rho of the wheels now) and brake toward rho.
            rho_now = float(f @ v_prev / max(float(f @ f), 1e-12))
            rho_k = rho_now + float(np.clip(rho - rho_now, -dv, dv))
            v_k = rho_k * f
            self._set_stage(x, k, (r_prev, v_prev), (s_k, r_k, v_k), rho_k, u)
            s_prev, r_prev, v_prev = s_k, r_k, v_k
        return Guess(x)

    def _set_stage(
        self,
        x: np.ndarray,
        k: int,
        prev: tuple[np.ndarray, np.ndarray],
        wheels: tuple[np.ndarray, np.ndarray, np.ndarray],
        rho: float,
        u: np.ndarray,
    ) -> None:
        """Write stage k of a guess: the wheels' (steer, rate, speed), the normalised
        accelerations from the previous (rate, speed), rho and the ICM direction."""
        lim, dt = self.spec.platform.limits, self.spec.step
        s_k, r_k, v_k = wheels
        alpha = np.clip((r_k - prev[0]) / (lim.steer_accel * dt), -1, 1)
        beta = np.clip((v_k - prev[1]) / (lim.drive_accel * dt), -1, 1)
        x[self.layout.alpha[k]] = alpha
        x[self.layout.beta[k]] = beta
        if self._acc_states:
            x[self.layout.steer_accel[k]] = lim.steer_accel * alpha
            x[self.layout.drive_accel[k]] = lim.drive_accel * beta
        x[self.layout.rho[k]] = rho
        x[self.layout.direction[k]] = self._dir_vars(u)
        x[self.layout.steer[k]] = s_k
        x[self.layout.rate[k]] = r_k
        x[self.layout.speed[k]] = v_k

    def _dir_vars(self, u: np.ndarray) -> np.ndarray:
        if self.nd == 3:
            return u
        return np.array([math.atan2(u[1], u[0]), math.asin(float(np.clip(u[2], -1, 1)))])

    def shift(self, guess: Guess, steps: int = 1) -> Guess:
        """The guess advanced by ``steps`` nodes (receding horizon).

        The freed stages at the end continue the last one consistently with the dynamics:
        the steering brakes toward rest at the acceleration limit (zero rate within one step
        when it can, so the angles and with them the parallel constraints are held), the drive
        speed, rho and the ICM direction are held. Repeating the last stage verbatim instead
        would leave a dynamics gap of ``dt·steer_accel·alpha`` (0.8 rad/s at Care-O-bot's
        limits when the plan ends in a turn), and IPOPT needed 10–23 iterations to close it.
        """
        if steps <= 0:
            return guess
        ns = self.n_stage
        k = min(steps, self.horizon)

        def sh(v: np.ndarray | None) -> np.ndarray | None:
            if v is None:
                return None
            out = np.empty_like(v)
            out[: len(v) - k * ns] = v[k * ns :]
            tail = v[len(v) - ns :]
            for j in range(k):
                out[len(v) - (j + 1) * ns : len(v) - j * ns] = tail
            return out

        x = sh(guess.x)
        assert x is not None
        lim = self.spec.platform.limits
        da = self.spec.step * lim.steer_accel
        # With jerk rows the braking alpha changes by at most jerk·dt/accel per node.
        js = self.spec.jerk_scale * self.spec.step
        dj = js * lim.steer_jerk / lim.steer_accel if self.spec.jerk else 2.0
        djv = js * lim.drive_jerk / lim.drive_accel if self.spec.jerk else 2.0
        for j in range(self.horizon - k, self.horizon):
            r_prev = x[self.layout.rate[j - 1]] if j > 0 else x[self.layout.rate[j]]
            s_prev = x[self.layout.steer[j - 1]] if j > 0 else x[self.layout.steer[j]]
            a_prev = x[self.layout.alpha[j - 1]] if j > 0 else 0.0
            b_prev = x[self.layout.beta[j - 1]] if j > 0 else 0.0
            alpha = np.clip(np.clip(-r_prev / da, a_prev - dj, a_prev + dj), -1.0, 1.0)
            beta = np.clip(0.0, b_prev - djv, b_prev + djv)
            r_j = r_prev + da * alpha
            x[self.layout.alpha[j]] = alpha
            x[self.layout.beta[j]] = beta
            if self._acc_states:
                x[self.layout.steer_accel[j]] = da / self.spec.step * alpha
                x[self.layout.drive_accel[j]] = lim.drive_accel * beta
            x[self.layout.rate[j]] = r_j
            x[self.layout.steer[j]] = s_prev + self.spec.step * r_j
            if j > 0:
                x[self.layout.speed[j]] = (
                    x[self.layout.speed[j - 1]] + self.spec.step * lim.drive_accel * beta
                )
        lam_g = guess.lam_g
        if lam_g is not None and len(lam_g) != self.n_g:
            lam_g = None
        lam_g_s = self._shift_g(lam_g, k) if lam_g is not None else None
        return Guess(x, sh(guess.lam_x), lam_g_s)

    def _shift_g(self, lam: np.ndarray, k: int) -> np.ndarray:
        per = self.layout.g_stage[0].stop  # every stage has the same rows
        body = lam[: self.horizon * per]
        out = np.empty_like(lam)
        out[: (self.horizon - k) * per] = body[k * per :]
        for j in range(self.horizon - k, self.horizon):
            out[j * per : (j + 1) * per] = body[(self.horizon - 1) * per :]
        out[self.horizon * per :] = lam[self.horizon * per :]
        return out

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        state: WheelState,
        commands: np.ndarray,
        guess: Guess | None = None,
        *,
        soft: bool = False,
        rti_steps: int | None = None,
        steer_accel: Any = None,
    ) -> OCPResult:
        """Solve from the measured ``state`` for the command twists ``commands`` (N, 3).

        ``guess`` = None uses :meth:`guess_hold`. ``soft`` opens the coordination slacks
        (``OCPSpec.slip_penalty``) for a state whose wheels may agree on no ICM.
        ``rti_steps`` overrides ``OCPSpec.rti_steps`` for this solve. ``steer_accel`` is the
        wheels' current steering acceleration (W,), rad/s² (default 0; the jerk rows start
        from it). The time budget is the caller's: it measures ``solve_ms``.
        """
        if self.solver is None:
            raise RuntimeError("OCP built with solver=False: attach() a solver first")
        if guess is None:
            guess = self.guess_hold(state, commands)
        t0 = time.perf_counter()
        a = self._in
        a["x0"][:] = guess.x
        a["p"][:] = self.params(state, commands, steer_accel)
        a["ubx"][:] = self.layout.ubx_soft if soft and self.n_slack else self.layout.ubx
        a["lam_x0"][:] = 0.0 if guess.lam_x is None else guess.lam_x
        a["lam_g0"][:] = 0.0 if guess.lam_g is None else guess.lam_g
        steps = 0
        try:
            while True:
                self._trigger()
                steps += 1
                stats = self._buf.stats()
                ok = bool(stats.get("success", False))
                status = str(stats.get("return_status", "unknown"))
                if not self.spec.rti:
                    break
                ok, status = self._rti_accept()
                if ok or steps >= (rti_steps or self.spec.rti_steps):
                    break
                # One more SQP step from this iterate (a command change moved the optimum).
                a["x0"][:] = self._out["x"]
                a["lam_x0"][:] = self._out["lam_x"]
                a["lam_g0"][:] = self._out["lam_g"]
            message = ""
            solved = True
        except RuntimeError as exc:  # a plugin that raises despite error_on_fail=False
            stats = {}
            ok = False
            status = "Exception"
            message = str(exc).splitlines()[0] if str(exc) else "solver raised"
            solved = False
        if self.spec.rti and solved:
            stats = {**stats, "iter_count": steps}
        solve_ms = (time.perf_counter() - t0) * 1e3
        if not solved:
            xv = guess.x
            lam_x = lam_g = None
            cost = math.nan
        else:
            out = self._out
            xv = out["x"].copy()
            lam_x = out["lam_x"].copy()
            lam_g = out["lam_g"].copy()
            cost = float(out["f"][0])
            if not np.all(np.isfinite(xv)):
                ok = False
                status = status + " (non-finite)"
        return self._result(xv, lam_x, lam_g, state, ok, status, message, solve_ms, stats, cost)

    def first_node_violation(self, result: OCPResult) -> float:
        """The largest coordination violation of node 0 in a soft solve (slack+ − slack−; 0
        without slacks): how far the setpoint sent is from agreeing on one ICM."""
        if not self.n_slack:
            return 0.0
        w = self.n_wheels
        sig = result.guess.x[self.layout.slack[0]]
        # violation = slack+ − slack− (both are ~mu/penalty inside the barrier, not zero)
        return float(
            max(
                np.max(np.abs(sig[:w] - sig[w : 2 * w])),
                np.max(np.abs(sig[2 * w : 3 * w] - sig[3 * w :])),
            )
        )

    def _rti_accept(self) -> tuple[bool, str]:
        """Real-time iteration: accept the one SQP step when node 0 (the setpoint sent) meets
        its constraints to ``RTI_TOL``; the rest of the plan only warm-starts the next step."""
        rows = self.layout.g_stage[0]  # stage 0: its dynamics and its path constraints
        g = self._out["g"][rows]
        viol = float(np.max(np.maximum(self.layout.lbg[rows] - g, g - self.layout.ubg[rows])))
        if np.isfinite(viol) and viol <= RTI_TOL:
            return True, "RTI_Accepted"
        return False, f"RTI_First_Node_Infeasible ({viol:.1e})"

    def _result(
        self,
        xv: np.ndarray,
        lam_x: np.ndarray | None,
        lam_g: np.ndarray | None,
        state: WheelState,
        ok: bool,
        status: str,
        message: str,
        solve_ms: float,
        stats: Mapping[str, Any],
        cost: float,
    ) -> OCPResult:
        p = self.spec.platform
        dt = self.spec.step
        steer = xv[self.layout.steer]
        rate = xv[self.layout.rate]
        speed = xv[self.layout.speed]
        prev_r = np.vstack([np.asarray(state.steer_rate, float)[None], rate[:-1]])
        prev_v = np.vstack([np.asarray(state.speed, float)[None], speed[:-1]])
        accel = (rate - prev_r) / dt
        vrate = (speed - prev_v) / dt
        rho = xv[self.layout.rho]
        dv = xv[self.layout.direction]
        if self.nd == 3:
            u = dv / np.maximum(np.linalg.norm(dv, axis=1, keepdims=True), 1e-300)
        else:
            phi, theta = dv[:, 0], dv[:, 1]
            u = np.stack(
                [np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], axis=1
            )
        icm = np.stack([rho, np.arctan2(u[:, 1], u[:, 0]), np.arcsin(np.clip(u[:, 2], -1, 1))], 1)
        twist = icm_to_twist(icm, p.d_max)
        iters = int(stats.get("iter_count", -1)) if stats else -1
        return OCPResult(
            success=ok,
            status=status,
            message=message or status,
            solve_ms=solve_ms,
            iterations=iters,
            cost=cost,
            steer=steer,
            steer_rate=rate,
            steer_accel=accel,
            speed=speed,
            speed_rate=vrate,
            rho=rho,
            direction=u,
            icm=icm,
            twist=twist,
            guess=Guess(xv.copy(), lam_x, lam_g),
            code=SolveStatus.of(ok, status),
        )

    def __repr__(self) -> str:
        s = self.spec
        return (
            f"OCP(solver={s.solver!r}, horizon={s.horizon}, dt={s.step:g}, "
            f"parametrisation={s.parametrisation!r}, n_x={self.n_x}, n_g={self.n_g})"
        )


# ---------------------------------------------------------------------- JIT
@contextlib.contextmanager
def _jit_workdir() -> Iterator[str]:
    """A private temporary directory, also the working directory while CasADi compiles.

    CasADi's JIT writes ``<jit_name>*.c`` into the *current* directory even when the shell
    compiler is given another ``directory`` (nlpsol in casadi 3.8), and the shell compiler's
    ``tmp_casadi_compiler_shell*.o/.so`` by default too, leaving files in the user's working
    directory. Everything goes here instead and is removed after the build: the compiled
    library stays mapped once loaded. (The working directory is process-wide: do not build
    a JIT OCP concurrently with code that depends on the current directory.)
    """
    tmp = tempfile.mkdtemp(prefix="icmplan_jit_")
    try:
        with contextlib.chdir(tmp):
            yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _jit_options(tmp: str) -> dict[str, Any]:
    """CasADi options: JIT-compile the NLP's functions with gcc -O2 inside ``tmp``."""
    return {
        "jit": True,
        "jit_name": "icmplan_ocp",
        "jit_temp_suffix": True,
        "jit_cleanup": False,  # the directory is removed as a whole
        "compiler": "shell",
        "jit_options": {
            "flags": ["-O2"],
            "verbose": False,
            "directory": tmp + os.sep,
            "cleanup": False,
        },
    }


# ---------------------------------------------------------------------- numpy helpers
def _axis_dir(platform: Platform, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tw = np.array([u[0], u[1], u[2] / platform.d_max])
    return axis_velocities(platform, tw)


def _unbranched(platform: Platform, u: np.ndarray) -> np.ndarray:
    ax, ay = _axis_dir(platform, u)
    return np.arctan2(ay, ax)


def _branch_nearest(platform: Platform, u: np.ndarray, steer: np.ndarray) -> np.ndarray:
    ax, ay = _axis_dir(platform, u)
    return nearest_branch(np.arctan2(ay, ax), np.hypot(ax, ay), steer)


def _speed_factor(platform: Platform, u: np.ndarray, steer: np.ndarray) -> np.ndarray:
    ax, ay = _axis_dir(platform, u)
    return ax * np.cos(steer) + ay * np.sin(steer) + u[2] / platform.d_max * platform.offsets


def _direction_of_wheels(platform: Platform, steer: np.ndarray) -> np.ndarray:
    """Unit scaled-twist direction best agreeing with the wheel angles
    (:func:`icmplan.kinematics.wheel_direction`), signed so that the first wheel rolls forward.
    Used to seed a guess at rest."""
    u, _ = wheel_direction(platform, steer)
    ax, ay = _axis_dir(platform, u)
    s = np.asarray(steer, float)
    if ax[0] * np.cos(s[0]) + ay[0] * np.sin(s[0]) < 0:
        u = -u
    return u
