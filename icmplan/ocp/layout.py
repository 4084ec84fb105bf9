"""The layout of an :class:`~icmplan.ocp.OCP`'s NLP (:class:`OCPLayout`, :class:`NLP`, the
per-stage sizes) and what a solve returns (:class:`OCPResult`, :class:`Guess`,
:class:`SolveStatus`)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from icmplan.ocp.spec import OCPSpec

__all__ = [
    "NLP",
    "Guess",
    "OCPLayout",
    "OCPResult",
    "SolveStatus",
    "StageDims",
    "make_layout",
]


class SolveStatus(enum.Enum):
    """What a solve ended with, whatever the solver (:attr:`OCPResult.code`)."""

    SOLVED = "solved"
    #: Stopped at its wall- or CPU-time limit (the MPC's deadline); the iterate is returned.
    TIME_LIMIT = "time_limit"
    #: IPOPT's search direction became too small: the iterate no longer moves (with the
    #: barrier held at a positive mu, at that barrier problem's solution to the precision of
    #: its steps, the termination test not quite met); the iterate is returned.
    STALLED = "stalled"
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
        if "search_direction_becomes_too_small" in low:
            return cls.STALLED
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


@dataclass(frozen=True)
class StageDims:
    """Sizes of one stage of the NLP of an :class:`~icmplan.ocp.OCPSpec` (:meth:`of`).

    Attributes
    ----------
    n_wheels, horizon : int
        W and N.
    nd : int
        Direction variables: 3 (``"unit"``) or 2 (``"spherical"``).
    n_slack : int
        Coordination slacks per node (4W, IPOPT with ``slip_penalty``; else 0).
    nu, nx : int
        Controls ``u_k`` and states ``x_{k+1}`` per stage.
    acc_states : bool
        The accelerations are states (jerk rows for a structure-exploiting solver).
    """

    n_wheels: int
    horizon: int
    nd: int
    n_slack: int
    nu: int
    nx: int
    acc_states: bool

    @property
    def n_stage(self) -> int:
        return self.nu + self.nx

    @classmethod
    def of(cls, spec: OCPSpec) -> StageDims:
        w = spec.platform.n_wheels
        nd = 3 if spec.parametrisation == "unit" else 2
        # HPIPM and fatrop were slower with the (fixed) slack variables: IPOPT only.
        soft = spec.slip_penalty is not None and spec.solver == "ipopt"
        n_slack = 4 * w if soft else 0
        # With jerk rows, structure-exploiting solvers get the accelerations as states (the
        # rows stay within a stage); IPOPT gets rows on consecutive controls (fewer variables).
        acc_states = spec.jerk and spec.solver != "ipopt"
        return cls(
            n_wheels=w,
            horizon=spec.horizon,
            nd=nd,
            n_slack=n_slack,
            nu=2 * w + 1 + nd + n_slack,
            nx=5 * w if acc_states else 3 * w,
            acc_states=acc_states,
        )


def make_layout(
    dims: StageDims,
    lbx: list[float],
    ubx: list[float],
    lbg: list[float],
    ubg: list[float],
    ng_stage: list[int],
    n_p: int,
) -> OCPLayout:
    """The :class:`OCPLayout` of an NLP of sizes ``dims`` with these bounds, path rows per
    stage (``OCPLayout.ng_stage``) and parameter length."""
    w, n, nd, ns = dims.n_wheels, dims.horizon, dims.nd, dims.n_slack
    n_x, n_g = len(lbx), len(lbg)
    base = np.arange(n) * dims.n_stage
    xb = base + dims.nu
    n_acc = dims.nx - 3 * w
    ubx_soft = np.array(ubx, float)
    i_slack = base[:, None] + 2 * w + 1 + nd + np.arange(ns)
    ubx_soft[i_slack.ravel()] = 10.0  # above any violation (≲ 3)
    rows: list[slice] = []
    r0 = 0
    for k in range(n):
        r1 = r0 + dims.nx + ng_stage[k]
        rows.append(slice(r0, r1))
        r0 = r1
    nc = 3 * n
    return OCPLayout(
        horizon=n,
        n_wheels=w,
        n_x=n_x,
        n_g=n_g,
        n_p=n_p,
        nu=dims.nu,
        nx=dims.nx,
        n_stage=dims.n_stage,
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
        g_terminal=slice(r0, n_g),
        ng_stage=tuple(ng_stage),
        p_steer=slice(0, w),
        p_rate=slice(w, 2 * w),
        p_speed=slice(2 * w, 3 * w),
        p_steer_accel=slice(3 * w, 4 * w),
        p_drive_accel=slice(4 * w, 5 * w),
        p_cmd=slice(5 * w, 5 * w + nc),
        p_norm=slice(5 * w + nc, 5 * w + nc + n),
    )
