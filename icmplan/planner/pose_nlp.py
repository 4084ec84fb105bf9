"""The pose-to-pose NLP: the OCP of :mod:`icmplan.ocp` over ``n`` nodes, taken over through its
NLP and extended with the world pose per node, obstacles, elastic pose targets and free start
angles; and the retiming of a trajectory to another number of nodes (a warm start).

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
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from icmplan.ocp import IPOPT_DEFAULTS, OCP, OCPSpec, Weights
from icmplan.platform import Platform
from icmplan.scenario import PoseTask
from icmplan.state import WheelState

__all__ = ["BOX_EPS", "POSE_WEIGHTS", "SLACK_WEIGHT", "PoseNLP", "retime"]

#: Obstacle constraint of a box with zero clearance: keep this far outside, m.
BOX_EPS = 1e-3
#: Price of missing a pose target in the elastic solves, per m (heading × d_max): far above
#: what reaching it costs in the OCP's cost, so the penalty is exact (zero miss when reachable).
SLACK_WEIGHT = 1e3
#: Cost weights of pose tasks: the motion term is only a regulariser here.
POSE_WEIGHTS = Weights(
    track=1e-3, steer_accel=1e-6, drive_accel=1e-6, steer_rate=1e-4, lateral=1e-4
)

_PLAN_IPOPT: Mapping[str, Any] = {
    "warm_start_init_point": "no",
    "max_iter": 150,
    "print_level": 0,
}


@dataclass(frozen=True)
class _Layout:
    """Bounds and variable indices of an OCP's NLP (see :class:`icmplan.ocp.OCP`)."""

    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    i_alpha: np.ndarray
    i_beta: np.ndarray
    i_rho: np.ndarray
    i_dir: np.ndarray
    i_s: np.ndarray
    i_r: np.ndarray
    i_v: np.ndarray


def _layout(ocp: OCP) -> _Layout:
    # ocp.py has no public accessor for its NLP's bounds and index arrays yet (a hook has been
    # asked for: OCP.bounds() and OCP.index); read them here, in this one place only.
    o: Any = ocp
    lay = _Layout(
        np.array(o._lbx, float),
        np.array(o._ubx, float),
        np.array(o._lbg, float),
        np.array(o._ubg, float),
        np.asarray(o._i_alpha),
        np.asarray(o._i_beta),
        np.asarray(o._i_rho),
        np.asarray(o._i_dir),
        np.asarray(o._i_s),
        np.asarray(o._i_r),
        np.asarray(o._i_v),
    )
    if lay.lbx.shape != (ocp.n_x,) or lay.lbg.shape != (ocp.n_g,) or lay.i_dir.shape[1] != 3:
        raise RuntimeError("planner: the OCP's layout is not the one the planner expects")
    return lay


def _ocp_params(ocp: OCP, steer: Any) -> Any:
    """The OCP's parameter vector for a start at rest at the (symbolic) angles ``steer`` and a
    zero command, via :meth:`OCP.params`: the positions of the angles are found by changing
    them, so this does not depend on the layout of the parameter vector."""
    w = ocp.n_wheels
    zero = np.zeros((ocp.horizon, 3))
    p0 = ocp.params(WheelState.at_rest(ocp.spec.platform, np.zeros(w)), zero)
    probe = 1.0 + np.arange(w)
    p1 = ocp.params(WheelState.at_rest(ocp.spec.platform, probe), zero)
    idx = np.flatnonzero(p1 != p0)
    if len(idx) != w or not np.allclose(p1[idx], probe):
        raise RuntimeError("planner: cannot find the start angles in the OCP's parameters")
    out = ca.SX(ca.DM(p0))
    for i, j in enumerate(idx):
        out[int(j)] = steer[i]
    return out


def _pose_series(a: Any) -> tuple[Any, Any]:
    """``sin(a)/a`` and ``(1 − cos a)/a`` by their series (|a| = |omega·dt| ≪ 1), error
    < a⁸/9! ≈ 1e-13 at |a| = 0.1 (a base with 3 rad/s at 50 Hz has |a| ≤ 0.06)."""
    a2 = a * a
    sa = 1 - a2 / 6 * (1 - a2 / 20 * (1 - a2 / 42 * (1 - a2 / 72)))
    ca_ = a / 2 * (1 - a2 / 12 * (1 - a2 / 30 * (1 - a2 / 56 * (1 - a2 / 90))))
    return sa, ca_


def _pose_rows(x: Any, lay: _Layout, q: Any, start: Any, d_max: float, dt: float) -> Any:
    """Equalities ``pose_k = pose_{k−1} ⊕ exp(twist_k·dt)`` (``pose_{−1}`` = ``start``) of the
    OCP's variables ``x`` and the poses ``q`` (3, n): x rows, then y, then heading."""
    n = q.shape[1]
    rho = x[lay.i_rho.tolist()]
    u0 = x[lay.i_dir[:, 0].tolist()]
    u1 = x[lay.i_dir[:, 1].tolist()]
    u2 = x[lay.i_dir[:, 2].tolist()]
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


class PoseNLP:
    """The OCP over ``n`` nodes extended with world poses, obstacles, elastic pose targets and
    free start angles.

    Decision vector ``z = [x_ocp; vec(pose) (3 per node); e⁺; e⁻ (3 per target); s_init (W, if
    free)]``; parameters ``[start pose (3); per target: pose (3) and a one-hot node selector
    (n); slack weight; s_init (W, if given)]``. The targets are the via poses and the goal; each
    is met at its selected node up to the slack ``e⁺ − e⁻ ≥ 0``, priced at ``slack_weight`` per
    m (heading × d_max): an exact penalty, so a plan that can reach its targets has zero slack
    and one that cannot gets as close as it can, and the solve converges either way instead of
    IPOPT's slow proof of infeasibility. The plan with ``N ≤ n`` steps selects node ``N − 1``
    for the goal and pins it at rest by bounds (steering rates and speeds zero); the nodes after
    it are left free (they settle at rest at zero cost). One build serves the whole search.
    """

    def __init__(
        self,
        platform: Platform,
        n: int,
        task: PoseTask,
        free_start: bool,
        weights: Weights,
        options: Mapping[str, Any],
    ) -> None:
        t0 = time.perf_counter()
        self.platform = p = platform
        self.n = n
        self.free_start = free_start
        self.n_targets = m = len(task.via) + 1
        w = p.n_wheels
        dt = p.dt
        self.s_given = np.zeros(w)
        self.ocp = OCP(
            OCPSpec(p, horizon=n, weights=weights, parametrisation="unit", track_floor=1.0)
        )
        lay = self.lay = _layout(self.ocp)
        x = ca.SX.sym("x", self.ocp.n_x)
        q = ca.SX.sym("pose", 3, n)
        ep = ca.SX.sym("e_plus", 3, m)
        em = ca.SX.sym("e_minus", 3, m)
        start = ca.SX.sym("start", 3)
        tgt = ca.SX.sym("target", 3, m)
        sel = ca.SX.sym("select", n, m)
        wslack = ca.SX.sym("slack_weight")
        s_init = ca.SX.sym("s_init", w)
        f_ocp, g_ocp = self.ocp.solver.oracle()(x, _ocp_params(self.ocp, s_init))
        g_pose = _pose_rows(x, lay, q, start, p.d_max, dt)
        qx, qy = q[0, :].T, q[1, :].T
        g_obs = _obstacle_rows(qx, qy, task)
        g_pin = ca.vec(ca.mtimes(q, sel) - tgt - ep + em)
        scale = ca.DM([1.0, 1.0, p.d_max])
        f = f_ocp + wslack * ca.sum1(ca.mtimes(ca.diag(scale), ca.vec(ca.sum2(ep + em))))
        parts = [x, ca.vec(q), ca.vec(ep), ca.vec(em)] + ([s_init] if free_start else [])
        z = ca.vertcat(*parts)
        par = [start, ca.vec(tgt), ca.vec(sel), wslack] + ([] if free_start else [s_init])
        g = ca.vertcat(g_ocp, g_pose, *g_obs, g_pin)
        nlp = {"x": z, "p": ca.vertcat(*par), "f": f, "g": g}
        ipopt = {**IPOPT_DEFAULTS, **_PLAN_IPOPT, **options}
        self.solver = ca.nlpsol(
            "icmplan_plan",
            "ipopt",
            nlp,
            {"print_time": False, "error_on_fail": False, "ipopt": ipopt},
        )
        nx = self.ocp.n_x
        self.i_q = nx + np.arange(3 * n).reshape(n, 3)
        self.i_ep = nx + 3 * n + np.arange(3 * m).reshape(m, 3)
        self.i_em = self.i_ep + 3 * m
        base = nx + 3 * n + 6 * m
        self.i_s0 = base + np.arange(w) if free_start else np.zeros(0, int)
        self.n_z = z.numel()
        n_s0 = len(self.i_s0)
        self.lbz = np.concatenate(
            [lay.lbx, np.full(3 * n, -np.inf), np.zeros(6 * m), np.full(n_s0, -1e4)]
        )
        self.ubz = np.concatenate(
            [lay.ubx, np.full(3 * n, np.inf), np.full(6 * m, np.inf), np.full(n_s0, 1e4)]
        )
        n_obs = sum(int(gi.numel()) for gi in g_obs)
        self.lbg = np.concatenate([lay.lbg, np.zeros(3 * n), np.zeros(n_obs), np.zeros(3 * m)])
        self.ubg = np.concatenate(
            [lay.ubg, np.zeros(3 * n), np.full(n_obs, np.inf), np.zeros(3 * m)]
        )
        self.build_s = time.perf_counter() - t0

    def pack(
        self, traj: Mapping[str, np.ndarray], nodes: Sequence[int], targets: np.ndarray
    ) -> Any:
        """Decision vector of a trajectory over all ``n`` nodes (rates from finite differences;
        slacks from its misses of the targets at ``nodes``)."""
        p, dt, lay = self.platform, self.platform.dt, self.lay
        lim = p.limits
        s_init = np.asarray(traj["s_init"], float)
        steer, speed = traj["steer"], traj["speed"]
        z = np.zeros(self.n_z)
        rate = np.diff(np.vstack([s_init[None], steer]), axis=0) / dt
        zero = np.zeros((1, p.n_wheels))
        z[lay.i_alpha] = np.diff(np.vstack([zero, rate]), axis=0) / (dt * lim.steer_accel)
        z[lay.i_beta] = np.diff(np.vstack([zero, speed]), axis=0) / (dt * lim.drive_accel)
        z[lay.i_rho] = traj["rho"]
        z[lay.i_dir] = traj["u"]
        z[lay.i_s] = steer
        z[lay.i_r] = rate
        z[lay.i_v] = speed
        z[self.i_q] = traj["pose"]
        miss = traj["pose"][list(nodes)] - targets
        z[self.i_ep] = np.maximum(miss, 0.0) + 1e-6
        z[self.i_em] = np.maximum(-miss, 0.0) + 1e-6
        if self.free_start:
            z[self.i_s0] = s_init
        return z

    def unpack(self, z: np.ndarray, steps: int) -> dict[str, np.ndarray]:
        lay = self.lay
        u = z[lay.i_dir][:steps]
        u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        return {
            "steer": z[lay.i_s][:steps],
            "speed": z[lay.i_v][:steps],
            "rho": z[lay.i_rho][:steps],
            "u": u,
            "pose": z[self.i_q][:steps],
            "s_init": z[self.i_s0] if self.free_start else self.s_given.copy(),
        }

    def slack(self, z: np.ndarray) -> float:
        """Largest miss of a target in the solution ``z``: m, or rad × d_max."""
        e = np.abs(z[self.i_ep] - z[self.i_em]) * np.array([1.0, 1.0, self.platform.d_max])
        return float(e.max())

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
        lb, ub = self.lbz.copy(), self.ubz.copy()
        k = steps - 1
        for idx in (self.lay.i_r[k], self.lay.i_v[k]):
            lb[idx] = 0.0
            ub[idx] = 0.0
        sel = np.zeros((self.n, self.n_targets))
        sel[list(nodes), np.arange(self.n_targets)] = 1.0
        if s_init is not None:
            self.s_given = np.asarray(s_init, float).copy()
        par = [start, targets.reshape(-1), sel.T.reshape(-1), [slack_weight]]
        if not self.free_start:
            par.append(self.s_given)
        t0 = time.perf_counter()
        sol = self.solver(
            x0=np.clip(z0, lb, ub),
            p=np.concatenate([np.asarray(v, float).ravel() for v in par]),
            lbx=lb,
            ubx=ub,
            lbg=self.lbg,
            ubg=self.ubg,
        )
        elapsed = time.perf_counter() - t0
        st = self.solver.stats()
        z = np.asarray(sol["x"]).ravel()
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
