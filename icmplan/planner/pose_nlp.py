"""The pose-to-pose NLP: the OCP of :mod:`icmplan.ocp` over ``n`` nodes, taken over through its
NLP and extended with the world pose per node, obstacles, elastic pose targets, free start
angles and jerk rows; and the retiming of a trajectory to another number of nodes (a warm start).

The pose is integrated from the planned twist with the SE(2) exponential of a twist held over
one period: the same formula as :func:`~icmplan.kinematics.integrate_poses` (``sin(a)/a`` and
``(1 − cos a)/a`` as series, exact to rounding for the ``|omega·dt|`` a base reaches), so the
run's pose, integrated from the fitted twist, ends where the plan does. Every node's position
keeps ``clearance`` from the obstacles (circle: squared distance; box: the C¹ exterior distance
``|max(q, 0)|``).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import casadi as ca
import numpy as np

from icmplan.errors import InputError
from icmplan.ocp import (
    IPOPT_DEFAULTS,
    NLP,
    OCP,
    SOLVE_LOCK,
    OCPLayout,
    OCPSpec,
    Weights,
    check_options_taken,
)
from icmplan.planner.cache import SolverCache
from icmplan.platform import Platform
from icmplan.scenario import PoseTask
from icmplan.state import WheelState

__all__ = ["BOX_EPS", "PLAN_IPOPT_NO_SCALING", "POSE_WEIGHTS", "SLACK_WEIGHT", "PoseNLP", "retime"]

#: Obstacle constraint of a box with zero clearance: keep this far outside, m.
BOX_EPS = 1e-3
#: Price of missing a pose target in the elastic solves, per m (heading × d_max): far above
#: what reaching it costs in the OCP's cost, so the penalty is exact (zero miss when reachable).
SLACK_WEIGHT = 1e3
#: Cost weights of pose tasks: the motion term is only a regulariser here.
POSE_WEIGHTS = Weights(
    track=1e-3, steer_accel=1e-6, drive_accel=1e-6, steer_rate=1e-4, lateral=1e-4
)

#: IPOPT options of the pose solves (over ``IPOPT_DEFAULTS``). Tried and left out (this
#: session, notes/planner.md): ``nlp_scaling_method="none"`` (p2p_park 125 iterations
#: instead of 148, ~10 % less CPU, the same plans, but a bisection plan then executed to
#: 3e-9 instead of < 1e-9), ``mu_strategy="monotone"`` and ``hessian_approximation=
#: "limited-memory"`` (no convergence in 150 iterations: bisection, 25x slower), other MUMPS
#: orderings (the same time per iteration; with the jerk rows, AMF 602 iterations against 263
#: and AMD 312: p2p_park no faster, nineteenth session), looser tolerances for the coarse
#: solve (fewer iterations there, more in the solve on the final grid).
_PLAN_IPOPT: Mapping[str, Any] = {
    "warm_start_init_point": "no",
    "max_iter": 150,
    # A guard, not a budget: a solve that runs away (Care-O-bot 4's p2p_park without jerk
    # rows, from a converged coarse solve: Hessian regularisation 1e11, 5 s an iteration)
    # stops here and counts as not converged; the usual ones take 0.2-10 s.
    "max_wall_time": 60.0,
    "print_level": 0,
}
#: ``options`` of the pose solves that the benchmark compares with the default in the same
#: run (the scaling above).
PLAN_IPOPT_NO_SCALING: Mapping[str, Any] = {"nlp_scaling_method": "none"}


def _ocp_params(ocp: OCP, steer: Any) -> Any:
    """The OCP's parameter vector (``layout.p_*``) for a start at rest at the (symbolic) angles
    ``steer`` and a zero command."""
    w = ocp.n_wheels
    zero = np.zeros((ocp.horizon, 3))
    p0 = ocp.params(WheelState.at_rest(ocp.spec.platform, np.zeros(w)), zero)
    out = ca.SX(ca.DM(p0))
    out[ocp.layout.p_steer] = steer
    return out


def _time_scale(lay: OCPLayout) -> np.ndarray:
    """Per entry of the OCP's decision vector, the power of ``c`` that maps a plan with step
    ``c·dt`` onto the OCP's grid of step ``dt`` (same angles and path, faster): normalised
    accelerations ``c²``, rates, speeds and rho ``c``, angles and directions 1."""
    pw = np.zeros(lay.n_x)
    pw[lay.alpha.ravel()] = 2.0
    pw[lay.beta.ravel()] = 2.0
    pw[lay.rho.ravel()] = 1.0
    pw[lay.rate.ravel()] = 1.0
    pw[lay.speed.ravel()] = 1.0
    if lay.steer_accel.size or lay.drive_accel.size:
        raise RuntimeError("planner: free time is not formulated for the OCP's jerk states")
    return pw


def _pose_series(a: Any) -> tuple[Any, Any]:
    """``sin(a)/a`` and ``(1 − cos a)/a`` by their series (|a| = |omega·dt| ≪ 1), error
    < a⁸/9! ≈ 1e-13 at |a| = 0.1 (a base with 3 rad/s at 50 Hz has |a| ≤ 0.06)."""
    a2 = a * a
    sa = 1 - a2 / 6 * (1 - a2 / 20 * (1 - a2 / 42 * (1 - a2 / 72)))
    ca_ = a / 2 * (1 - a2 / 12 * (1 - a2 / 30 * (1 - a2 / 56 * (1 - a2 / 90))))
    return sa, ca_


def _pose_rows(x: Any, lay: OCPLayout, q: Any, start: Any, d_max: float, dt: float) -> Any:
    """Equalities ``pose_k = pose_{k−1} ⊕ exp(twist_k·dt)`` (``pose_{−1}`` = ``start``) of the
    OCP's variables ``x`` and the poses ``q`` (3, n): x rows, then y, then heading."""
    n = q.shape[1]
    rho = x[lay.rho.tolist()]
    u0 = x[lay.direction[:, 0].tolist()]
    u1 = x[lay.direction[:, 1].tolist()]
    u2 = x[lay.direction[:, 2].tolist()]
    vx, vy, om = rho * u0, rho * u1, rho * u2 / d_max
    a = om * dt
    sa, cb = _pose_series(a)
    dxb = (vx * sa - vy * cb) * dt
    dyb = (vx * cb + vy * sa) * dt
    qx, qy, qh = q[0, :].T, q[1, :].T, q[2, :].T
    px = ca.vertcat(start[0], qx[: n - 1])
    py = ca.vertcat(start[1], qy[: n - 1])
    ph = ca.vertcat(start[2], qh[: n - 1])
    ch, sh = ca.cos(ph), ca.sin(ph)
    return ca.vertcat(
        qx - (px + ch * dxb - sh * dyb), qy - (py + sh * dxb + ch * dyb), qh - (ph + a)
    )


def _jerk_rows(x: Any, lay: OCPLayout, platform: Platform) -> Any:
    """Steering and drive jerk rows, within ±1: ``(a_k − a_{k−1})/(dt·J)`` per node and wheel
    of the OCP's variables ``x``, from rest before node 0 (``a_{−1} = 0``) and to rest after
    the last node (``a_n = 0``: the plan is held at rest after it). Linear rows.

    With free time, ``x`` holds the physical values at step ``c·dt``; the rows use ``dt``, not
    ``c·dt``: on the control grid (``c ≤ 1``: normalised accelerations × c², one period
    ``dt``) the jerk is then ``c²`` times the row's ≤ the limit, so the plan keeps it. (With
    ``c·dt`` the rows would be exact but put the free ``c`` into each of them: p2p_park's
    solves on the grid took 1.3× as long per iteration, and more iterations.)"""
    lim = platform.limits
    rows = []
    for idx, acc, jerk in (
        (lay.alpha, lim.steer_accel, lim.steer_jerk),
        (lay.beta, lim.drive_accel, lim.drive_jerk),
    ):
        a = ca.horzcat(*[x[idx[:, j].tolist()] for j in range(idx.shape[1])])  # (n, W)
        zero = ca.SX.zeros(1, idx.shape[1])
        d = ca.vertcat(a, zero) - ca.vertcat(zero, a)  # (n + 1, W)
        rows.append(ca.vec(d) * (acc / (jerk * platform.dt)))
    return ca.vertcat(*rows)


def _obstacle_rows(qx: Any, qy: Any, task: PoseTask) -> list[Any]:
    """Per obstacle, one row per node that is ≥ 0 where the node keeps ``task.clearance``."""
    rows = []
    c = task.clearance
    for ob in task.obstacles:
        if ob.kind == "circle":
            cx, cy, r = ob.values
            rows.append(((qx - cx) ** 2 + (qy - cy) ** 2) - (r + c) ** 2)
        else:
            x0, y0, x1, y1 = ob.values
            ex = ca.fmax(ca.fabs(qx - (x0 + x1) / 2) - (x1 - x0) / 2, 0)
            ey = ca.fmax(ca.fabs(qy - (y0 + y1) / 2) - (y1 - y0) / 2, 0)
            rows.append(ex * ex + ey * ey - max(c, BOX_EPS) ** 2)
    return rows


#: Kinds of the pose NLP's rows (``arrays["g_kind"]``; ``arrays["g_node"]`` is their node).
_DYN, _COORD, _PATH, _JERK, _POSE, _OBST, _PIN = range(7)


def _ocp_row_kinds(lay: OCPLayout) -> tuple[np.ndarray, np.ndarray]:
    """Node and kind of every row of the OCP's NLP: per stage its dynamics first, then its
    path rows, equalities (the coordination of the wheels on one ICM, the unit direction)
    and inequalities (drive motor, command limits); terminal rows have node −1."""
    node = np.full(lay.n_g, -1)
    kind = np.full(lay.n_g, _PATH)
    eq = lay.lbg == lay.ubg
    for k, rows in enumerate(lay.g_stage):
        idx = np.arange(rows.start, rows.stop)
        node[idx] = k
        kind[idx] = np.where(eq[idx], _COORD, _PATH)
        kind[idx[: lay.nx]] = _DYN
    return node, kind


@dataclass(frozen=True)
class _Index:
    """Where the OCP's variables sit in the pose NLP's decision vector (node × wheel)."""

    alpha: np.ndarray
    beta: np.ndarray
    rho: np.ndarray
    direction: np.ndarray
    steer: np.ndarray
    rate: np.ndarray
    speed: np.ndarray


def _free_time_ocp(
    ocp_nlp: NLP, x: Any, c: Any, p_ocp: Any
) -> tuple[Any, Any, np.ndarray, np.ndarray]:
    """Cost, rows and row bounds of the OCP for physical values ``x`` at step ``c·dt``: its
    equality rows (dynamics, coordination) evaluated on the grid of step ``dt``
    (:func:`_time_scale`), its inequality rows (drive motor, command limits: algebraic in
    one node's physical values) and its cost at the physical values."""
    lay = ocp_nlp.layout
    eq = np.flatnonzero(lay.lbg == lay.ubg)
    ineq = np.flatnonzero(lay.lbg != lay.ubg)
    f_phys, g_phys = ocp_nlp.evaluate(x, p_ocp)
    _, g_grid = ocp_nlp.evaluate(x * c ** ca.DM(_time_scale(lay)), p_ocp)
    g = ca.vertcat(g_grid[eq.tolist()], g_phys[ineq.tolist()])
    lbg = np.concatenate([lay.lbg[eq], lay.lbg[ineq]])
    ubg = np.concatenate([lay.ubg[eq], lay.ubg[ineq]])
    return f_phys, g, lbg, ubg


class PoseNLP:
    """The OCP over ``n`` nodes extended with world poses, obstacles, elastic pose targets and
    free start angles; with ``free_time``, also a free step length.

    Decision vector ``z = [x_ocp; vec(pose) (3 per node); e⁺; e⁻ (3 per target); s_init (W, if
    free); c (if free_time)]``; parameters ``[start pose (3); per target: pose (3) and a
    one-hot node selector (n); slack weight; s_init (W, if given)]``. The targets are the via
    poses and the goal; each is met at its selected node up to the slack ``e⁺ − e⁻ ≥ 0``,
    priced at ``slack_weight`` per m (heading × d_max): an exact penalty, so a plan that can
    reach its targets has zero slack and one that cannot gets as close as it can, and the solve
    converges either way instead of IPOPT's slow proof of infeasibility. The plan with
    ``N ≤ n`` steps selects node ``N − 1`` for the goal and pins it at rest by bounds (steering
    rates, speeds and rho zero; its wheels keep the ICM of the node before, whose angles they
    have, so its coordination rows are left free); with jerk rows every node after it is a
    constant at rest, else those are left free (they settle at rest at zero cost). See
    :meth:`_rest_bounds` for why. One build serves the whole search.

    **Jerk** (``jerk=True``, the default): linear rows keep the steering and drive jerk within
    the platform's limits (:func:`_jerk_rows`), from rest at the start and back to rest after
    the goal (the rest nodes after it make the last acceleration ramp down too).

    **Free time** (``free_time=True``): the step is ``c·dt`` with ``c`` a decision variable in
    ``c_bounds``, the goal at the last node, and the cost adds ``time_weight`` per second of
    plan. ``x_ocp`` then holds the *physical* values at step ``c·dt``, within the OCP's bounds
    and inequality rows as they are; the OCP's equalities (dynamics with its fixed ``dt``,
    coordination) and the pose integration see them mapped onto the grid of step ``dt``
    (:func:`_time_scale`: rates and speeds × c, normalised accelerations × c²), which is the
    same motion on the same path, ``c`` times faster. Exact for every ``c``: no approximation
    of the limits.
    """

    def __init__(
        self,
        platform: Platform,
        n: int,
        task: PoseTask,
        free_start: bool,
        weights: Weights,
        options: Mapping[str, Any],
        *,
        free_time: bool = False,
        c_bounds: tuple[float, float] = (0.5, 4.0),
        time_weight: float = 10.0,
        jerk: bool = True,
        cache: SolverCache | None = None,
    ) -> None:
        t0 = time.perf_counter()
        self.platform = platform
        self.n = n
        self.free_start = free_start
        self.free_time = free_time
        self.jerk = jerk
        self.n_targets = len(task.via) + 1
        self.s_given = np.zeros(platform.n_wheels)
        ipopt = {**IPOPT_DEFAULTS, **_PLAN_IPOPT, **options}
        self.options = dict(options)  # the caller's, named when IPOPT refuses one (solve)
        key = SolverCache.key(
            "pose",
            {
                "platform": platform.to_dict(),
                "n": n,
                "obstacles": [[ob.kind, list(ob.values)] for ob in task.obstacles],
                "clearance": task.clearance,
                "targets": self.n_targets,
                "free_start": free_start,
                "weights": asdict(weights),
                "ipopt": ipopt,
                "free_time": [free_time, list(c_bounds), time_weight],
                "jerk": jerk,
            },
        )
        hit = cache.load(key) if cache is not None else None
        if hit is not None:
            self.solver, arrays = hit
        else:
            self.solver, arrays = self._build(
                task, weights, ipopt, free_time, c_bounds, time_weight, jerk
            )
            if cache is not None:
                cache.store(key, self.solver, arrays)
        self.lay = _Index(**{k: arrays[k] for k in _Index.__dataclass_fields__})
        self.i_q, self.i_ep, self.i_em = arrays["i_q"], arrays["i_ep"], arrays["i_em"]
        self.i_s0, self.i_c = arrays["i_s0"], arrays["i_c"]
        self.lbz, self.ubz = arrays["lbz"], arrays["ubz"]
        self.lbg, self.ubg = arrays["lbg"], arrays["ubg"]
        self.g_node, self.g_kind = arrays["g_node"], arrays["g_kind"]
        self.n_z = len(self.lbz)
        self.cached = hit is not None
        self.build_s = time.perf_counter() - t0

    def _build(
        self,
        task: PoseTask,
        weights: Weights,
        ipopt: Mapping[str, Any],
        free_time: bool,
        c_bounds: tuple[float, float],
        time_weight: float,
        jerk: bool,
    ) -> tuple[ca.Function, dict[str, np.ndarray]]:
        """Build the solver; return it with the index and bound arrays (see the class)."""
        p, n, m, free_start = self.platform, self.n, self.n_targets, self.free_start
        w = p.n_wheels
        # Only the OCP's NLP is used: solver=False skips building its own nlpsol (~3.5 s of
        # CPU of a cold p2p_park plan, 18.0 -> 14.4 s; notes/planner.md).
        ocp = OCP(
            OCPSpec(p, horizon=n, weights=weights, parametrisation="unit", track_floor=1.0),
            solver=False,
        )
        lay = ocp.layout
        x = ca.SX.sym("x", lay.n_x)
        q = ca.SX.sym("pose", 3, n)
        ep = ca.SX.sym("e_plus", 3, m)
        em = ca.SX.sym("e_minus", 3, m)
        start = ca.SX.sym("start", 3)
        tgt = ca.SX.sym("target", 3, m)
        sel = ca.SX.sym("select", n, m)
        wslack = ca.SX.sym("slack_weight")
        s_init = ca.SX.sym("s_init", w)
        c = ca.SX.sym("c", 1 if free_time else 0)
        p_ocp = _ocp_params(ocp, s_init)
        node_ocp, kind_ocp = _ocp_row_kinds(lay)
        if free_time:
            f_ocp, g_ocp, lbg_ocp, ubg_ocp = _free_time_ocp(ocp.nlp(), x, c, p_ocp)
            order = np.concatenate(
                [np.flatnonzero(lay.lbg == lay.ubg), np.flatnonzero(lay.lbg != lay.ubg)]
            )
            node_ocp, kind_ocp = node_ocp[order], kind_ocp[order]
            x_grid = x * c ** ca.DM(_time_scale(lay))
            f_ocp = f_ocp + time_weight * n * p.dt * c
        else:
            f_ocp, g_ocp = ocp.nlp().evaluate(x, p_ocp)
            lbg_ocp, ubg_ocp = lay.lbg, lay.ubg
            x_grid = x
        g_pose = _pose_rows(x_grid, lay, q, start, p.d_max, p.dt)
        g_obs = _obstacle_rows(q[0, :].T, q[1, :].T, task)
        g_pin = ca.vec(ca.mtimes(q, sel) - tgt - ep + em)
        scale = ca.DM([1.0, 1.0, p.d_max])
        f = f_ocp + wslack * ca.sum1(ca.mtimes(ca.diag(scale), ca.vec(ca.sum2(ep + em))))
        parts = [x, ca.vec(q), ca.vec(ep), ca.vec(em)] + ([s_init] if free_start else []) + [c]
        z = ca.vertcat(*parts)
        par = [start, ca.vec(tgt), ca.vec(sel), wslack] + ([] if free_start else [s_init])
        g_jerk = _jerk_rows(x, lay, p) if jerk else ca.SX(0, 1)
        g = ca.vertcat(g_ocp, g_jerk, g_pose, *g_obs, g_pin)
        nlp = {"x": z, "p": ca.vertcat(*par), "f": f, "g": g}
        solver = ca.nlpsol(
            "icmplan_plan",
            "ipopt",
            nlp,
            {"print_time": False, "error_on_fail": False, "ipopt": dict(ipopt)},
        )
        nx = lay.n_x
        n_s0 = w if free_start else 0
        n_c = c.numel()
        i_ep = nx + 3 * n + np.arange(3 * m).reshape(m, 3)
        base = nx + 3 * n + 6 * m
        lo_c, hi_c = np.full(n_c, c_bounds[0]), np.full(n_c, c_bounds[1])
        n_obs = sum(int(gi.numel()) for gi in g_obs)
        n_jerk = int(g_jerk.numel())
        arrays = {
            "i_q": nx + np.arange(3 * n).reshape(n, 3),
            "i_ep": i_ep,
            "i_em": i_ep + 3 * m,
            "i_s0": base + np.arange(n_s0),
            "i_c": base + n_s0 + np.arange(n_c),
            "lbz": np.concatenate(
                [lay.lbx, np.full(3 * n, -np.inf), np.zeros(6 * m), np.full(n_s0, -1e4), lo_c]
            ),
            "ubz": np.concatenate(
                [lay.ubx, np.full(3 * n, np.inf), np.full(6 * m, np.inf), np.full(n_s0, 1e4), hi_c]
            ),
            "lbg": np.concatenate(
                [lbg_ocp, -np.ones(n_jerk), np.zeros(3 * n), np.zeros(n_obs), np.zeros(3 * m)]
            ),
            "ubg": np.concatenate(
                [ubg_ocp, np.ones(n_jerk), np.zeros(3 * n), np.full(n_obs, np.inf), np.zeros(3 * m)]
            ),
        }
        arrays["g_node"] = np.concatenate(  # the jerk rows: per wheel, a_k − a_{k−1}, k = 0..n
            [
                node_ocp,
                np.tile(np.arange(n + 1), n_jerk // (n + 1)),
                np.tile(np.arange(n), 3 + len(g_obs)),
                np.full(3 * m, -1),
            ]
        )
        arrays["g_kind"] = np.concatenate(
            [
                kind_ocp,
                np.full(n_jerk, _JERK),
                np.full(3 * n, _POSE),
                np.full(n_obs, _OBST),
                np.full(3 * m, _PIN),
            ]
        )
        for name in _Index.__dataclass_fields__:
            arrays[name] = np.asarray(getattr(lay, name))
        return solver, arrays

    def pack(
        self,
        traj: Mapping[str, np.ndarray],
        nodes: Sequence[int],
        targets: np.ndarray,
        c: float = 1.0,
    ) -> Any:
        """Decision vector of a trajectory over all ``n`` nodes at step ``c·dt`` (rates from
        finite differences; slacks from its misses of the targets at ``nodes``)."""
        p, lay = self.platform, self.lay
        dt = p.dt * c
        lim = p.limits
        s_init = np.asarray(traj["s_init"], float)
        steer, speed = traj["steer"], traj["speed"]
        z = np.zeros(self.n_z)
        rate = np.diff(np.vstack([s_init[None], steer]), axis=0) / dt
        zero = np.zeros((1, p.n_wheels))
        z[lay.alpha] = np.diff(np.vstack([zero, rate]), axis=0) / (dt * lim.steer_accel)
        z[lay.beta] = np.diff(np.vstack([zero, speed]), axis=0) / (dt * lim.drive_accel)
        z[lay.rho] = traj["rho"]
        z[lay.direction] = traj["u"]
        z[lay.steer] = steer
        z[lay.rate] = rate
        z[lay.speed] = speed
        z[self.i_q] = traj["pose"]
        miss = traj["pose"][list(nodes)] - targets
        z[self.i_ep] = np.maximum(miss, 0.0) + 1e-6
        z[self.i_em] = np.maximum(-miss, 0.0) + 1e-6
        if self.free_start:
            z[self.i_s0] = s_init
        z[self.i_c] = c
        return z

    def unpack(self, z: np.ndarray, steps: int) -> dict[str, np.ndarray]:
        """The first ``steps`` nodes of the solution ``z`` (free time: physical values at
        step ``c·dt``, see :meth:`step_factor`)."""
        lay = self.lay
        u = z[lay.direction][:steps]
        u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        return {
            "steer": z[lay.steer][:steps],
            "speed": z[lay.speed][:steps],
            "rho": z[lay.rho][:steps],
            "u": u,
            "pose": z[self.i_q][:steps],
            "s_init": z[self.i_s0] if self.free_start else self.s_given.copy(),
        }

    def step_factor(self, z: np.ndarray) -> float:
        """``c`` of the solution ``z``: its step is ``c·dt`` (1 without free time)."""
        return float(z[self.i_c][0]) if self.free_time else 1.0

    def slack(self, z: np.ndarray) -> float:
        """Largest miss of a target in the solution ``z``: m, or rad × d_max."""
        e = np.abs(z[self.i_ep] - z[self.i_em]) * np.array([1.0, 1.0, self.platform.d_max])
        return float(e.max())

    def _rest_bounds(
        self, steps: int, z0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Bounds of ``z`` and of the rows, and the start ``z0``, of the plan with ``steps``
        nodes: at rest at the goal node ``g = steps − 1``; with jerk rows, every node after it
        held at rest too, so that the jerk rows bring the goal's accelerations to zero.

        At rest the wheel rows repeat what is known. The goal node's angles are the node
        before's (zero rate), already on one ICM, so its coordination rows repeat that node's,
        and its speed rows, all proportional to ``rho`` there, say ``rho = 0`` W times; a node
        held at rest after it repeats them all once more. On p2p_park's held tail that made
        45 linearly dependent rows, and IPOPT regularised the Hessian in every iteration from
        the 24th on (notes/planner.md, twentieth session). So the goal node has ``rho = 0``
        and a given direction (:meth:`solve` then sets the node before's) with its
        coordination rows free, and the nodes after it are constants at rest whose rows, the
        jerk rows aside, are free (infinite bounds: the row constrains nothing)."""
        lb, ub = self.lbz.copy(), self.ubz.copy()
        lbg, ubg = self.lbg.copy(), self.ubg.copy()
        z0 = np.clip(z0, lb, ub)
        lay, g = self.lay, steps - 1

        def hold(idx: np.ndarray, value: float | np.ndarray | None) -> None:
            idx = np.asarray(idx).ravel()
            if value is not None:
                z0[idx] = value
            lb[idx] = z0[idx]
            ub[idx] = z0[idx]

        if steps < 2:  # the goal is the first node: no node before it to take the ICM from
            rest = slice(0, None if self.jerk else 1)
            for idx in (lay.rate[rest], lay.speed[rest]):
                hold(idx, 0.0)
            return lb, ub, lbg, ubg, z0
        for idx in (lay.rate[g], lay.speed[g]):
            hold(idx, 0.0)
        u = z0[lay.direction[g]]
        hold(lay.direction[g], u / max(float(np.linalg.norm(u)), 1e-12))
        hold(lay.rho[g], 0.0)
        free = (self.g_node == g) & (self.g_kind == _COORD)
        # Without jerk rows the nodes after the goal are left free: started at rest, they stay
        # there at zero cost (as constants, p2p_park took the same iterations on both
        # platforms; held by the old bounds, 93 instead of 44).
        if self.jerk:
            for name in ("alpha", "beta", "rate", "speed", "rho"):
                hold(getattr(lay, name)[steps:], 0.0)
            for idx in (lay.steer[steps:], lay.direction[steps:], self.i_q[steps:]):
                hold(idx, None)
            free |= (self.g_node > g) & (self.g_kind != _JERK)
        lbg[free] = -np.inf
        ubg[free] = np.inf
        return lb, ub, lbg, ubg, z0

    def params(
        self, nodes: Sequence[int], targets: np.ndarray, start: np.ndarray, slack_weight: float
    ) -> np.ndarray:
        """The parameter vector (see the class) for targets met at ``nodes``; the start
        angles are the last ones given to :meth:`solve` (unless free)."""
        sel = np.zeros((self.n, self.n_targets))
        sel[list(nodes), np.arange(self.n_targets)] = 1.0
        par = [start, targets.reshape(-1), sel.T.reshape(-1), [slack_weight]]
        if not self.free_start:
            par.append(self.s_given)
        return np.concatenate([np.asarray(v, float).ravel() for v in par])

    def solve(
        self,
        steps: int,
        nodes: Sequence[int],
        targets: np.ndarray,
        z0: np.ndarray,
        start: np.ndarray,
        s_init: np.ndarray | None,
        slack_weight: float,
    ) -> tuple[bool, str, np.ndarray, int, float]:
        """Solve the plan with ``steps`` nodes; ``nodes`` (one per target, the last
        ``steps − 1``) select where the targets (rows of ``targets``) are met."""
        lb, ub, lbg, ubg, z0 = self._rest_bounds(steps, z0)
        if s_init is not None:
            self.s_given = np.asarray(s_init, float).copy()
        t0 = time.perf_counter()
        with SOLVE_LOCK:
            sol = self.solver(
                x0=z0,
                p=self.params(nodes, targets, start, slack_weight),
                lbx=lb,
                ubx=ub,
                lbg=lbg,
                ubg=ubg,
            )
            st = self.solver.stats()
        elapsed = time.perf_counter() - t0
        try:
            check_options_taken(str(st.get("return_status", "")), self.options)
        except InputError as exc:
            raise InputError(f"planner: {exc}; options given: {self.options}") from None
        z = np.asarray(sol["x"]).ravel()
        if steps >= 2:  # the goal node's ICM: the one its wheels were on a step before
            z[self.lay.direction[steps - 1]] = z[self.lay.direction[steps - 2]]
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(z)))
        return ok, str(st.get("return_status", "unknown")), z, int(st.get("iter_count", 0)), elapsed


def retime(traj: Mapping[str, np.ndarray], steps: int, n: int) -> dict[str, Any]:
    """A trajectory of ``m`` nodes stretched or squeezed to ``steps`` nodes and padded at rest
    to ``n`` nodes: a warm start (not feasible when squeezed)."""
    m = len(traj["rho"])
    f = m / steps
    src = np.clip((np.arange(steps) + 1) * f - 1, 0, m - 1)
    base = np.arange(m)

    def interp(a: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(src, base, a[:, j]) for j in range(a.shape[1])], axis=1)

    steer = interp(traj["steer"])
    pose = interp(traj["pose"])
    u = interp(traj["u"])
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    rho = np.interp(src, base, traj["rho"]) * f
    speed = interp(traj["speed"]) * f
    pad = n - steps
    return {
        "steer": np.vstack([steer, np.repeat(steer[-1:], pad, 0)]),
        "speed": np.vstack([speed, np.zeros((pad, speed.shape[1]))]),
        "rho": np.concatenate([rho, np.zeros(pad)]),
        "u": np.vstack([u, np.repeat(u[-1:], pad, 0)]),
        "pose": np.vstack([pose, np.repeat(pose[-1:], pad, 0)]),
        "s_init": traj["s_init"],
    }
