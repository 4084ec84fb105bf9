"""Offline plans: a whole command profile tracked with the future known, or a minimum-time
motion from one pose to another, both on the optimal-control problem of :mod:`icmplan.ocp`.

:func:`plan` takes a platform and a :class:`~icmplan.scenario.Scenario` and returns a
:class:`PlanResult` whose ``run`` is a run file (SPEC §7) of the ideal execution of the plan: the
plan's wheel setpoints fed to the simulator's wheel modules (:class:`icmplan.sim.WheelModules`),
which follow a feasible sequence exactly, the achieved twist fitted from their motion
(:func:`~icmplan.kinematics.estimate_twist`) and the pose integrated from it
(:func:`~icmplan.kinematics.integrate_poses`); its metrics come from
:func:`icmplan.runfile.summarize`, as for a simulated run. Every row has mode 0 (optimiser).

Command tracking
----------------
The scenario's command, sampled on the control grid and clamped to the command limits as the
simulator does, is the command profile of one :class:`~icmplan.ocp.OCP` over the whole scenario
(horizon = number of steps), solved once from rest at the scenario's initial steering angles.
The cost is the OCP's tracking term weighted so that it is the run's tracking error
(:data:`TRACK_WEIGHTS`: absolute, not relative to the command; the wheel-motion terms tiny), so
the plan minimises the metric it is judged by. The warm start is :meth:`OCP.guess_hold` (wheels
held, a small rho along their ICM: nearly feasible, which IPOPT handles far better over a long
horizon), then :meth:`OCP.guess_from_command` if that fails; a solution in which a wheel's
speed changes sign (a swing of the wheel through pi: usually a poor local optimum) is solved
again from the other seeds and the cheapest solution kept. Knowing the whole future, the plan
starts turning the wheels before a change of command. Scenarios longer than ``window`` steps
are solved in overlapping windows (receding horizon with a long lookahead): each window of
``window`` nodes keeps its first ``window − lookahead`` nodes and starts the next from the state
there, warm-started from the shifted solution. The defaults (600 steps = 12 s, lookahead 250 =
5 s) were the fastest of those measured on 300 s (``scripts/bench_planner.py``); one solve over
thousands of nodes is slower (its build alone takes about 20 ms per node) and no better (the
problem is not convex: one long solve lands in poorer local optima more often). The kept part of
a window looks 5 s ahead; that is not the one full-horizon optimum, and is said so here.

Pose to pose (minimum time)
---------------------------
The output grid stays the control period, so the limits are exactly the ones the modules see.
The decision variables of one :class:`~icmplan.ocp.OCP` over ``N_max`` nodes (wheel angles,
rates and speeds as discrete integrators; the scaled twist ``rho·u``; the parallel constraint per
wheel; built by the OCP and taken over through its NLP, ``OCP.solver.oracle()``) are extended
with the world pose per node, integrated from the planned twist with the SE(2) exponential of a
twist held over one period: the same formula as ``integrate_poses`` (``sin(a)/a`` and
``(1 − cos a)/a`` as series, exact to rounding for the ``|omega·dt|`` a base reaches), so the
run's pose, integrated from the fitted twist, ends where the plan does. Every node's position
keeps ``clearance`` from the obstacles (circle: squared distance; box: the C¹ exterior distance
``|max(q, 0)|``).

The plan with ``N`` steps pins node ``N − 1`` at rest (steering rates and speeds zero, by
bounds) and asks for the goal there and for each via pose at its node, **elastically**: the
pose may miss its target by a slack priced at :data:`SLACK_WEIGHT` per m, an exact penalty
(zero miss whenever the target is reachable). So every solve has a solution, and an ``N`` that
is too short shows as a converged solve that misses, instead of IPOPT's slow and unreliable
proof of infeasibility. The nodes after ``N − 1`` are free (they settle at rest at zero cost);
one build serves every ``N ≤ N_max``. The rest of the cost is the OCP's with small weights
(:data:`POSE_WEIGHTS`): a regulariser.

Feasibility is monotone in ``N`` (a plan can always wait at rest at the goal), so the minimum
time is found by bisection on ``N``. The upper end is a **baseline** built here, feasible by
construction and checked (:func:`baseline`: turn the wheels at rest to the direction of travel,
drive straight with the discrete bang-bang profile of the drive limits, around obstacles along a
shortest polyline of a small visibility graph, turn the wheels at rest to tangential, rotate in
place with the bang-bang profile; along every via pose, at rest there); its length is
``N_max`` and it is the first warm start. Each further solve is warm-started from the best plan
so far (or the closest approach of the last solve), retimed to the new ``N``. The lower end is
0.8 × a bound from the limits (the bang-bang time of the straight-line distance, the rotation
at the command limit). A probe is feasible when its plan passes the independent check
(:func:`check_plan`: limits with zero violations (SPEC §7), exact execution by the wheel
modules, goal within 1 mm and 1 mrad, at rest, vias, obstacle clearance at every node), and
infeasible when its solve converged with a miss; a solve that did not converge proves nothing
and is retried once after a probe closer to the feasible end. The result is the shortest plan
that passed the check, so it is never longer than the baseline (which is the plan itself when no
shorter one is found: ``info["source"] == "baseline"``).

Via poses are met at nodes placed in proportion to the baseline's arrival times at them (the
baseline is at rest at each via; the plan passes through them moving). Given that placement the
plan is minimum time; a free placement would need a combinatorial search and is not done.
Headings are angles: a goal or via heading is reached modulo 2·pi, by the shorter turn.

Steering angles at the start: ``scenario.initial_steer`` None leaves them free (the optimiser
chooses them; the run records them as ``steer_init``), a value fixes them. The OCP keeps every
wheel on one ICM also at standstill, so given angles must agree on one ICM (a pure translation
or rotation pattern does); otherwise :class:`~icmplan.errors.InputError`.

Bad input
---------
A pose inside an obstacle, via poses that coincide with the start, the goal or the preceding via
(within 1 mm and 1 mrad: nothing to pass through, almost surely a mistake), non-finite poses or
commands, inconsistent given angles: :class:`~icmplan.errors.InputError`. A goal or via that no
collision-free polyline reaches (enclosed by obstacles), or a ``max_duration`` shorter than any
plan found: ``success=False`` with the reason, and no run.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

import icmplan
from icmplan.errors import InputError
from icmplan.kinematics import clamp_command, estimate_twist, integrate_poses, wheel_setpoints
from icmplan.ocp import IPOPT_DEFAULTS, OCP, Guess, OCPResult, OCPSpec, Weights
from icmplan.platform import Platform
from icmplan.runfile import Run, count_flips, summarize
from icmplan.scenario import Obstacle, PoseTask, Scenario
from icmplan.sim import WheelModules, initial_angles
from icmplan.state import WheelState

__all__ = [
    "Baseline",
    "PlanMode",
    "PlanResult",
    "bang_bang_steps",
    "bang_bang_time",
    "baseline",
    "check_plan",
    "plan",
    "plan_commands",
    "plan_poses",
    "reference",
    "wheel_direction",
]

PlanMode = Literal["track", "pose"]
#: ``progress(done, total)``: solves (or windows) done and the expected total.
Progress = Callable[[int, int], None]

#: The goal is reached when the final pose is within these of it: m and rad.
GOAL_TOL_XY = 1e-3
GOAL_TOL_HEADING = 1e-3
#: At rest: |speed setpoint| (m/s) and |steering rate| (rad/s) of the last row below these.
REST_TOL = 1e-6
#: The wheel modules execute a plan exactly when they land within this of every setpoint.
EXEC_TOL = 1e-6
#: Extra distance kept from obstacles by the baseline's detours, m (the plan keeps clearance).
DETOUR_MARGIN = 0.02
#: Obstacle constraint of a box with zero clearance: keep this far outside, m.
BOX_EPS = 1e-3

#: Price of missing a pose target in the elastic solves, per m (heading × d_max): far above
#: what reaching it costs in the OCP's cost, so the penalty is exact (zero miss when reachable).
SLACK_WEIGHT = 1e3
#: The pose NLP is rebuilt for the shortest feasible N once that is below this fraction of its
#: nodes (a build costs about as much as a few dozen iterations of the longer NLP).
REBUILD_FRACTION = 0.75
REBUILD_MIN_NODES = 60
#: Cost weights of pose tasks: the motion term is only a regulariser here.
POSE_WEIGHTS = Weights(
    track=1e-3, steer_accel=1e-6, drive_accel=1e-6, steer_rate=1e-4, lateral=1e-4
)

#: Cost of command tracking. The OCP weights node k's error by ``track/(|t*_cmd,k|² +
#: (floor·drive_speed)²)``; with floor 10 and track = floor² that is ``‖err‖²/drive_speed²``
#: within 0.3 %, the run's tracking RMS (squared) it is judged by, and the wheel-motion terms are
#: tiny regularisers. The MPC weights its error relative to the command and damps the steering
#: more: right for a controller that does not know what comes after its horizon.
TRACK_FLOOR = 10.0
TRACK_WEIGHTS = Weights(
    track=TRACK_FLOOR**2, steer_accel=1e-7, drive_accel=1e-7, steer_rate=1e-6, lateral=1e-6
)

#: IPOPT options of command tracking (offline: no time budget; cold starts).
_TRACK_IPOPT: Mapping[str, Any] = {"max_iter": 1000, "warm_start_init_point": "no"}

_PLAN_IPOPT: Mapping[str, Any] = {
    "warm_start_init_point": "no",
    "max_iter": 150,
    "print_level": 0,
}


# --------------------------------------------------------------------------- 1D profiles
def bang_bang_time(distance: float, speed: float, accel: float) -> float:
    """Least time to move ``distance`` from rest to rest with |velocity| ≤ ``speed`` and
    |acceleration| ≤ ``accel`` (continuous time): ``d/v + v/a`` if the speed limit is reached
    (``d ≥ v²/a``), else the triangular ``2·sqrt(d/a)``. s."""
    d = abs(float(distance))
    if d >= speed * speed / accel:
        return d / speed + speed / accel
    return 2.0 * math.sqrt(d / accel)


def _max_profile(n: int, speed: float, accel: float, dt: float) -> np.ndarray:
    """Fastest rest-to-rest rates on ``n`` nodes of the output grid: ``r_{−1} = r_{n−1} = 0``,
    ``|r| ≤ speed``, ``|Δr| ≤ accel·dt`` (the OCP's discrete integrator), shape (n,)."""
    k = np.arange(n)
    return np.minimum(speed, accel * dt * np.minimum(k + 1, n - 1 - k))


def bang_bang_steps(distance: float, speed: float, accel: float, dt: float) -> int:
    """Fewest nodes ``n`` of the output grid that move ``distance`` from rest to rest (the last
    node at rest) with rates held over each period, |rate| ≤ ``speed``, |Δrate| ≤ ``accel·dt``:
    the discrete bang-bang profile. ``n·dt`` is within a period or so of :func:`bang_bang_time`."""
    d = abs(float(distance))
    if d == 0.0:
        return 0
    # Start from the continuous time and walk to the exact discrete count.
    n = max(2, int(bang_bang_time(d, speed, accel) / dt) - 2)
    while dt * float(np.sum(_max_profile(n, speed, accel, dt))) < d:
        n += 1
    while n > 2 and dt * float(np.sum(_max_profile(n - 1, speed, accel, dt))) >= d:
        n -= 1
    return n


def _ramp(distance: float, speed: float, accel: float, dt: float, n: int | None = None) -> Any:
    """Rates of a rest-to-rest move of ``distance`` (signed) on ``n`` nodes (default: fewest)."""
    if n is None:
        n = bang_bang_steps(distance, speed, accel, dt)
    if n == 0:
        return np.zeros(0)
    prof = _max_profile(n, speed, accel, dt)
    return prof * (distance / (dt * float(np.sum(prof))))


# --------------------------------------------------------------------------- geometry helpers
def _wrap(a: float) -> float:
    return float((a + math.pi) % (2.0 * math.pi) - math.pi)


def _icm_of(u: np.ndarray) -> np.ndarray:
    """Unit-rho spherical ICM of a unit scaled-twist direction ``u``."""
    return np.array([1.0, math.atan2(u[1], u[0]), math.asin(float(np.clip(u[2], -1.0, 1.0)))])


def _wheels_for(platform: Platform, u: np.ndarray, steer: np.ndarray) -> tuple[Any, Any]:
    """Steering angles (branch nearest ``steer``) and speeds per unit rho for direction ``u``."""
    s, f = wheel_setpoints(platform, _icm_of(u), steer)
    return np.asarray(s, float), np.asarray(f, float)


def _slerp(a: np.ndarray, b: np.ndarray, t: Any) -> np.ndarray:
    t = np.asarray(t, float)
    dot = float(np.clip(np.dot(a, b), -1.0, 1.0))
    om = math.acos(dot)
    if om < 1e-12:
        out = np.outer(1 - t, a) + np.outer(t, b)
    else:
        out = (np.outer(np.sin((1 - t) * om), a) + np.outer(np.sin(t * om), b)) / math.sin(om)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def wheel_direction(platform: Platform, steer: Any) -> tuple[np.ndarray, float]:
    """Unit scaled-twist direction that the steering angles agree on, and the disagreement.

    The parallel condition ``ax·sin s − ay·cos s = 0`` of each wheel is linear in the direction
    ``u`` (``ax = u_x − y·u_z/d_max``, ``ay = u_y + x·u_z/d_max``); the direction is the right
    singular vector of the smallest singular value, which measures the disagreement (0: one ICM).
    """
    s = np.asarray(steer, float)
    xy = platform.axes
    sn, cs = np.sin(s), np.cos(s)
    a = np.stack([sn, -cs, -(xy[:, 1] * sn + xy[:, 0] * cs) / platform.d_max], axis=1)
    _, sv, vt = np.linalg.svd(a)
    u = vt[-1] / np.linalg.norm(vt[-1])
    resid = float(sv[-1]) if len(sv) == 3 else 0.0
    return u, resid


# --------------------------------------------------------------------------- baseline
@dataclass(frozen=True)
class Baseline:
    """A simple feasible pose-to-pose motion (the planner's upper bound and first guess).

    Attributes
    ----------
    duration : float
        ``n·dt``, s.
    steer, steer_rate, speed : ndarray, shape (n, W)
        Wheel setpoints per node: rad, rad/s, m/s at the contact point.
    rho : ndarray, shape (n,)
        Signed magnitude of the scaled twist, m/s.
    direction : ndarray, shape (n, 3)
        Unit direction of the scaled twist.
    twist : ndarray, shape (n, 3)
        ``(vx, vy, omega)``, robot frame.
    pose : ndarray, shape (n, 3)
        World pose at the end of each step (``integrate_poses`` from the start pose).
    steer_init : ndarray, shape (W,)
        Steering angles before node 0.
    via_nodes : tuple of int
        Node at which each via pose is reached (at rest).
    path : ndarray, shape (m, 2)
        Waypoints of the driven polyline, world frame, m.
    phases : tuple of (str, int)
        ``("steer", n)``, ``("drive", n)``, ``("rotate", n)`` in order.
    """

    duration: float
    steer: np.ndarray
    steer_rate: np.ndarray
    speed: np.ndarray
    rho: np.ndarray
    direction: np.ndarray
    twist: np.ndarray
    pose: np.ndarray
    steer_init: np.ndarray
    via_nodes: tuple[int, ...]
    path: np.ndarray
    phases: tuple[tuple[str, int], ...]

    @property
    def n(self) -> int:
        return int(self.rho.shape[0])

    def __repr__(self) -> str:
        kinds = ", ".join(f"{k} {m}" for k, m in self.phases)
        return f"Baseline(duration={self.duration:.3f} s, n={self.n}, phases=[{kinds}])"


class _Builder:
    """Accumulates baseline nodes: every node satisfies the OCP's constraints exactly."""

    def __init__(self, platform: Platform, steer0: np.ndarray, u0: np.ndarray) -> None:
        self.p = platform
        self.dt = platform.dt
        self.s = steer0.astype(float).copy()
        self.u = u0 / np.linalg.norm(u0)
        self.steer: list[np.ndarray] = []
        self.rho: list[float] = []
        self.dirs: list[np.ndarray] = []
        self.phases: list[tuple[str, int]] = []
        lim = platform.limits
        rr = np.abs(platform.radii * platform.comp_factors)
        # At rest the drive motor still turns with the compensation term (SPEC §2).
        rr_max = float(rr.max())
        self.steer_rate = lim.steer_rate
        if rr_max > 0:
            self.steer_rate = min(self.steer_rate, lim.drive_speed / rr_max)

    def _push(self, s: np.ndarray, rho: float, u: np.ndarray) -> None:
        self.steer.append(s.copy())
        self.rho.append(rho)
        self.dirs.append(u.copy())

    def _steer_path(self, tgt: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Wheel angles and ICM directions (n, W), (n, 3) turning the wheels at rest from
        ``self.u`` to ``tgt`` along the great circle; None if some wheel cannot follow it.

        The path is timed in the travel of the fastest-turning wheel (so that no wheel turns
        faster than it), by the bang-bang profile of the steering limits, slowed until every
        wheel's finite-difference rate and acceleration are within them.
        """
        lim = self.p.limits
        m = 600
        sig = np.linspace(0.0, 1.0, m + 1)
        path = _slerp(self.u, tgt, sig)
        w = self.p.n_wheels
        # Branch-continuous angles along the path: unwrap modulo pi (the two branches), then
        # shift onto the wheels' present angles.
        raw = np.asarray(wheel_setpoints(self.p, _icm_rows(np.ones(m + 1), path), np.zeros(w))[0])
        dense = np.unwrap(raw, period=np.pi, axis=0)
        dense += np.round((self.s - dense[0]) / np.pi) * np.pi
        if np.abs(dense[0] - self.s).max() > 1e-6:
            return None
        step = np.abs(np.diff(dense, axis=0)).max(axis=1)
        if step.max() > 0.5:  # a wheel's angle jumps: the path crosses its steering axis
            return None
        lam = np.concatenate([[0.0], np.cumsum(step)]) + 1e-12 * np.arange(m + 1)
        total = float(lam[-1])
        v, a = self.steer_rate * (1 - 1e-9), lim.steer_accel * (1 - 1e-9)
        for _ in range(80):
            n = max(2, bang_bang_steps(total, v, a, self.dt))
            lam_k = np.minimum(np.cumsum(_ramp(total, v, a, self.dt, n)) * self.dt, total)
            lam_k[-1] = total
            sig_k = np.interp(lam_k, lam, sig)
            us = _slerp(self.u, tgt, sig_k)
            ref = np.stack([np.interp(sig_k, sig, dense[:, i]) for i in range(w)], axis=1)
            ss = np.asarray(wheel_setpoints(self.p, _icm_rows(np.ones(n), us), ref)[0], float)
            r = np.diff(np.vstack([self.s[None], ss]), axis=0) / self.dt
            acc = np.diff(np.vstack([np.zeros((1, w)), r]), axis=0) / self.dt
            r_ok = np.abs(r).max() <= self.steer_rate * (1 - 1e-10)
            a_ok = np.abs(acc).max() <= lim.steer_accel * (1 - 1e-10)
            if r_ok and a_ok and np.abs(r[-1]).max() < 1e-12:
                return ss, us
            if not a_ok:
                a *= 0.85
            if not r_ok:
                v *= 0.95
        return None

    def steer_to(self, target: np.ndarray) -> None:
        """Turn the wheels at rest so they agree on ``±target``.

        Along the great circle of ICM directions, or, from or to a rotation-like direction,
        through the intermediate translation direction (every 15°) that is fastest: the great
        circle's ICM can pass close to a steering axis, which swings that wheel fast; at
        translations the wheels turn together, which is cheap.
        """
        tgt = target / np.linalg.norm(target)
        if np.dot(tgt, self.u) < 0:
            tgt = -tgt
        if math.acos(float(np.clip(np.dot(tgt, self.u), -1, 1))) < 1e-12:
            return
        s0, u0 = self.s.copy(), self.u.copy()
        plans: list[list[tuple[np.ndarray, np.ndarray]]] = []
        direct = self._steer_path(tgt)
        if direct is not None:
            plans.append([direct])
        equatorial = abs(u0[2]) < 1e-12 and abs(tgt[2]) < 1e-12
        if not equatorial:
            for k in range(24):
                th = math.pi * k / 12
                mid = np.array([math.cos(th), math.sin(th), 0.0])
                legs = []
                for end in (mid, tgt):
                    e = end if np.dot(end, self.u) >= 0 else -end
                    leg = self._steer_path(e)
                    if leg is None:
                        break
                    legs.append(leg)
                    self.s, self.u = leg[0][-1].copy(), leg[1][-1].copy()
                self.s, self.u = s0.copy(), u0.copy()
                if len(legs) == 2:
                    plans.append(legs)
        if not plans:
            raise RuntimeError("baseline: no way to turn the wheels at rest was found")
        best = min(plans, key=lambda legs: sum(len(leg[0]) for leg in legs))
        n = 0
        for ss, us in best:
            for k in range(len(ss)):
                self._push(ss[k], 0.0, us[k])
            self.s, self.u = ss[-1].copy(), us[-1].copy()
            n += len(ss)
        self.phases.append(("steer", n))

    def move(self, amount: float, kind: str) -> None:
        """Drive (``u`` a translation, amount in m) or rotate (``u`` = ±z, amount in rad) with
        the bang-bang profile of rho; the wheels stay put."""
        if abs(amount) < 1e-12:
            return
        lim = self.p.limits
        _s, f = _wheels_for(self.p, self.u, self.s)
        fmax = float(np.max(np.abs(f)))
        speed = lim.drive_speed / fmax
        accel = lim.drive_accel / fmax
        if kind == "drive":
            if lim.max_translation is not None:
                speed = min(speed, lim.max_translation)
            scale = float(np.hypot(self.u[0], self.u[1]))  # 1 for a pure translation
            dist = amount / scale
        else:
            if lim.max_rotation is not None:
                speed = min(speed, lim.max_rotation * self.p.d_max)
            dist = amount * self.p.d_max / self.u[2]
        rates = _ramp(dist, speed * (1 - 1e-9), accel * (1 - 1e-9), self.dt)
        for rho in rates:
            self._push(self.s, float(rho), self.u)
        self.phases.append((kind, len(rates)))

    def result(
        self, start: np.ndarray, steer_init: np.ndarray, via_nodes: list[int], path: np.ndarray
    ) -> Baseline:
        p, dt = self.p, self.dt
        n = len(self.rho)
        w = p.n_wheels
        steer = np.array(self.steer).reshape(n, w)
        rho = np.array(self.rho)
        u = np.array(self.dirs).reshape(n, 3)
        speed = np.zeros((n, w))
        for k in range(n):
            _, f = _wheels_for(p, u[k], steer[k])
            speed[k] = rho[k] * f
        rate = np.diff(np.vstack([steer_init[None], steer]), axis=0) / dt
        twist = np.stack([rho * u[:, 0], rho * u[:, 1], rho * u[:, 2] / p.d_max], axis=1)
        pose = integrate_poses(twist, dt, start) if n else np.zeros((0, 3))
        return Baseline(
            duration=n * dt,
            steer=steer,
            steer_rate=rate,
            speed=speed,
            rho=rho,
            direction=u,
            twist=twist,
            pose=pose,
            steer_init=steer_init.copy(),
            via_nodes=tuple(via_nodes),
            path=path,
            phases=tuple(self.phases),
        )


def _clear(a: np.ndarray, b: np.ndarray, obstacles: Sequence[Obstacle], clearance: float) -> bool:
    """The segment a–b keeps ``clearance`` from every obstacle (checked every 5 mm)."""
    if not obstacles:
        return True
    m = max(2, math.ceil(np.hypot(*(b - a)) / 0.005) + 1)
    pts = a[None] + np.linspace(0, 1, m)[:, None] * (b - a)[None]
    return all(bool(np.all(ob.distance(pts) >= clearance + 1e-4)) for ob in obstacles)


def _polyline(
    a: np.ndarray, b: np.ndarray, obstacles: Sequence[Obstacle], clearance: float
) -> np.ndarray | None:
    """Shortest polyline a → b keeping ``clearance`` from the obstacles, over a visibility graph
    of the vertices of polygons around the inflated obstacles; None if b is not reachable."""
    if _clear(a, b, obstacles, clearance):
        return np.stack([a, b])
    c = clearance + DETOUR_MARGIN
    cand: list[np.ndarray] = []
    for ob in obstacles:
        if ob.kind == "circle":
            cx, cy, r = ob.values
            m = 16
            rad = (r + c) / math.cos(math.pi / m)
            for j in range(m):
                ang = 2 * math.pi * (j + 0.5) / m
                cand.append(np.array([cx + rad * math.cos(ang), cy + rad * math.sin(ang)]))
        else:
            x0, y0, x1, y1 = ob.values
            for x in (x0 - c, x1 + c):
                for y in (y0 - c, y1 + c):
                    cand.append(np.array([x, y]))
    nodes = [a, b] + [
        q for q in cand if all(float(ob.distance(q)) >= clearance + 1e-3 for ob in obstacles)
    ]
    n = len(nodes)
    dist = [math.inf] * n
    prev = [-1] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    done = [False] * n
    while heap:
        d, i = heapq.heappop(heap)
        if done[i]:
            continue
        done[i] = True
        if i == 1:
            break
        for j in range(n):
            if done[j] or j == i:
                continue
            length = float(np.hypot(*(nodes[j] - nodes[i])))
            if d + length < dist[j] and _clear(nodes[i], nodes[j], obstacles, clearance):
                dist[j] = d + length
                prev[j] = i
                heapq.heappush(heap, (dist[j], j))
    if not math.isfinite(dist[1]):
        return None
    out = [1]
    while out[-1] != 0:
        out.append(prev[out[-1]])
    return np.stack([nodes[i] for i in reversed(out)])


class Unreachable(Exception):
    """No collision-free polyline reaches a via pose or the goal (raised by :func:`baseline`)."""


def _targets(task: PoseTask) -> list[np.ndarray]:
    """Via poses and goal with headings unwrapped along the shorter turns from the start."""
    out = []
    h = float(task.start[2])
    for pose in [*task.via, task.goal]:
        h = h + _wrap(float(pose[2]) - h)
        out.append(np.array([float(pose[0]), float(pose[1]), h]))
    return out


def _initial_direction(
    platform: Platform, initial_steer: Any
) -> tuple[np.ndarray | None, np.ndarray | None]:
    if initial_steer is None:
        return None, None
    s0 = initial_angles(platform, initial_steer, "plan")
    u, resid = wheel_direction(platform, s0)
    if resid > 1e-6:
        raise InputError(
            f"initial_steer {np.round(s0, 4).tolist()} do not agree on one ICM (disagreement "
            f"{resid:.3g}); the planner keeps every wheel on one ICM, also at rest"
        )
    return s0, u


def baseline(platform: Platform, task: PoseTask, initial_steer: Any = None) -> Baseline:
    """The simple feasible motion for ``task``: per leg (to each via pose, then the goal) turn
    the wheels at rest to the direction of travel, drive each segment of the shortest clear
    polyline with the bang-bang drive profile (turning the wheels at rest between segments),
    turn the wheels at rest to tangential and rotate in place to the leg's heading.

    Wheel turns at rest follow the great circle between the two ICM directions, so the wheels
    agree on one ICM throughout (as the OCP requires); they are timed by a bang-bang profile of
    the path parameter, slowed until every wheel's finite-difference rate and acceleration are
    within the limits. Every node satisfies the OCP's constraints; the duration is the sum of the
    phases' discrete bang-bang times.

    Raises
    ------
    InputError
        Bad initial angles (see :func:`plan_poses`).
    Unreachable
        No collision-free polyline to a via pose or the goal.
    """
    start = np.asarray(task.start, float)
    s0, u0 = _initial_direction(platform, initial_steer)
    targets = _targets(task)
    legs: list[np.ndarray] = []
    a = start[:2]
    for j, tgt in enumerate(targets):
        line = _polyline(a, tgt[:2], task.obstacles, task.clearance)
        if line is None:
            what = "the goal" if j == len(targets) - 1 else f"via pose {j}"
            raise Unreachable(
                f"no collision-free path reaches {what} at {np.round(tgt[:2], 3).tolist()} "
                f"(clearance {task.clearance:g} m)"
            )
        legs.append(line)
        a = tgt[:2]
    # The first direction the wheels need, for free initial angles.
    first = np.array([0.0, 0.0, 1.0])
    for line in legs:
        seg = np.diff(line, axis=0)
        seg = seg[np.hypot(seg[:, 0], seg[:, 1]) > 1e-12]
        if len(seg):
            th = math.atan2(seg[0, 1], seg[0, 0]) - start[2]
            first = np.array([math.cos(th), math.sin(th), 0.0])
            break
    if s0 is None or u0 is None:
        u0 = first
        s0, _ = _wheels_for(platform, u0, np.zeros(platform.n_wheels))
    b = _Builder(platform, s0, u0)
    heading = float(start[2])
    via_nodes: list[int] = []
    for line, tgt in zip(legs, targets, strict=True):
        for p0, p1 in itertools.pairwise(line):
            d = float(np.hypot(*(p1 - p0)))
            if d < 1e-12:
                continue
            th = math.atan2(p1[1] - p0[1], p1[0] - p0[0]) - heading
            b.steer_to(np.array([math.cos(th), math.sin(th), 0.0]))
            sign = float(np.sign(np.dot(b.u[:2], [math.cos(th), math.sin(th)])))
            b.move(sign * d, "drive")
        dh = float(tgt[2]) - heading
        if abs(dh) > 1e-12:
            b.steer_to(np.array([0.0, 0.0, 1.0]))
            b.move(dh, "rotate")
        heading = float(tgt[2])
        via_nodes.append(len(b.rho) - 1)
    path = np.vstack([legs[0][:1], *[line[1:] for line in legs]])
    return b.result(start, s0, via_nodes[:-1], path)


# --------------------------------------------------------------------------- result
@dataclass(frozen=True)
class PlanResult:
    """An offline plan. A planner that finds no valid plan returns this with ``success=False``.

    Attributes
    ----------
    success : bool
        A plan was found and passed :func:`check_plan`.
    status : str
        ``"optimal"`` (pose: the shortest N found feasible, N − 1 not; track: solved),
        ``"unreachable"`` (pose: no collision-free path to a via pose or the goal),
        ``"infeasible"`` (pose: nothing within ``max_duration``), ``"solver_failed"`` (track),
        ``"check_failed"`` (track: the solution failed :func:`check_plan`).
    message : str
    mode : "track" | "pose"
    solve_time : float
        Wall time of all NLP solves, s.
    build_time : float
        Wall time of building the NLPs, s.
    iterations : int
        Solver iterations, summed over all solves.
    solves : int
        Number of NLP solves (bisection steps or windows).
    duration : float
        Duration of the plan ``n·dt``, s (0 without a plan).
    run : Run or None
        The ideal execution of the plan (SPEC §7), None without a plan.
    baseline_duration : float or None
        Pose mode: duration of the baseline, s.
    info : dict
        Diagnostics: per-solve log, goal errors, windows, options.
    """

    success: bool
    status: str
    message: str
    mode: PlanMode
    solve_time: float
    build_time: float
    iterations: int
    solves: int
    duration: float
    run: Run | None = field(repr=False)
    baseline_duration: float | None = None
    info: dict[str, Any] = field(default_factory=dict, repr=False)

    def summary(self) -> dict[str, Any]:
        """The run's metrics (:func:`icmplan.runfile.summarize`) with the plan's duration, the
        solver statistics and the checks; JSON-serialisable. Without a run only the latter."""
        out: dict[str, Any] = summarize(self.run) if self.run is not None else {}
        out.update(
            {
                "plan_mode": self.mode,
                "plan_success": self.success,
                "plan_status": self.status,
                "plan_message": self.message,
                "plan_duration": self.duration,
                "plan_solve_s": self.solve_time,
                "plan_build_s": self.build_time,
                "plan_iterations": self.iterations,
                "plan_solves": self.solves,
            }
        )
        if self.baseline_duration is not None:
            out["baseline_duration"] = self.baseline_duration
        for key in (
            "goal_error_m",
            "goal_error_rad",
            "via_error_m",
            "via_error_rad",
            "min_clearance_m",
            "execution_error",
            "windows",
        ):
            if key in self.info:
                out[key] = self.info[key]
        return out

    def __repr__(self) -> str:
        base = (
            f", baseline={self.baseline_duration:.3f} s"
            if self.baseline_duration is not None
            else ""
        )
        return (
            f"PlanResult(success={self.success}, status={self.status!r}, mode={self.mode!r}, "
            f"duration={self.duration:.3f} s{base}, solves={self.solves}, "
            f"solve_time={self.solve_time:.2f} s, iterations={self.iterations})"
        )


@dataclass(frozen=True)
class Reference:
    """What a closed-loop execution of a plan needs (``icmplan sim --reference PLAN.npz``).

    Attributes
    ----------
    commands : ndarray, shape (n, 3)
        The plan's twist per control step, robot frame: the command (and preview) for the MPC.
    initial_steer : ndarray, shape (W,)
        Steering angles before the first step (the plan may have chosen them), rad.
    start_pose : ndarray, shape (3,)
        World pose the plan starts from (the simulator starts at the origin), m, m, rad.
    """

    commands: np.ndarray
    initial_steer: np.ndarray
    start_pose: np.ndarray


def reference(run: Run) -> Reference:
    """The command profile, initial angles and start pose of a planned run (from :func:`plan`
    or a plan file read by :func:`icmplan.runfile.load_run`)."""
    start = run.meta.get("start_pose", [0.0, 0.0, 0.0])
    return Reference(
        np.asarray(run.twist, float).copy(),
        np.asarray(run.initial_steer, float).copy(),
        np.asarray(start, float).reshape(3),
    )


# --------------------------------------------------------------------------- run building
def _plan_run(
    platform: Platform,
    steer: np.ndarray,
    speed: np.ndarray,
    icm: np.ndarray,
    steer0: np.ndarray,
    *,
    cmd: np.ndarray | None,
    cmd_raw: np.ndarray | None,
    pose0: np.ndarray,
    scenario: str,
    settings: dict[str, Any],
    extra_meta: dict[str, Any],
) -> tuple[Run, float]:
    """The run of the ideal execution of a plan, and the execution error (max |actual −
    setpoint| of the wheel modules, rad or m/s)."""
    dt = platform.dt
    n, w = steer.shape
    modules = WheelModules.at_rest(platform, steer0)
    act_s = np.zeros((n, w))
    act_v = np.zeros((n, w))
    for k in range(n):
        modules.step(steer[k], speed[k])
        act_s[k] = modules.steer
        act_v[k] = modules.speed
    err = float(max(np.abs(act_s - steer).max(), np.abs(act_v - speed).max())) if n else 0.0
    twist, slip = estimate_twist(platform, act_s, act_v)
    pose = integrate_poses(twist, dt, pose0)
    rate = np.diff(np.vstack([steer0[None], steer]), axis=0) / dt
    accel = np.diff(np.vstack([np.zeros((1, w)), rate]), axis=0) / dt
    waccel = np.diff(np.vstack([np.zeros((1, w)), speed]), axis=0) / dt
    if cmd is None:
        cmd = twist.copy()
    scaled = 0
    if cmd_raw is not None:
        _, sc = clamp_command(platform, cmd_raw)
        scaled = int(np.count_nonzero(sc))
    meta: dict[str, Any] = {
        "platform": platform.to_dict(),
        "limits": asdict(platform.limits),
        "controller": {"name": "plan", "settings": settings},
        "smoother": None,
        "scenario": scenario,
        "icmplan": icmplan.__version__,
        "dt": dt,
        "n_steps": n,
        "nan_steps": 0,
        "scaled_steps": scaled,
        "start_pose": [float(v) for v in pose0],
        "initial_steer": steer0.tolist(),
        **extra_meta,
    }
    run = Run(
        t=np.arange(n) * dt,
        cmd=cmd,
        twist=twist,
        icm=icm,
        steer=steer,
        steer_rate=rate,
        steer_accel=accel,
        wheel_speed=speed,
        wheel_accel=waccel,
        pose=pose,
        slip=slip,
        mode=np.zeros(n, dtype=np.int64),
        solve_ms=np.zeros(n),
        meta=meta,
        cmd_raw=cmd_raw,
        steer_init=steer0,
        steer_actual=act_s,
        speed_actual=act_v,
    )
    return run, err


def _icm_rows(rho: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.stack([rho, np.arctan2(u[:, 1], u[:, 0]), np.arcsin(np.clip(u[:, 2], -1, 1))], 1)


def check_plan(
    platform: Platform,
    run: Run,
    *,
    task: PoseTask | None = None,
    via_nodes: Sequence[int] = (),
    execution_error: float = 0.0,
) -> tuple[list[str], dict[str, Any]]:
    """Independent check of a planned run; returns (problems, measured values).

    Always: finite arrays, zero limit violations (:func:`summarize`), the drive-motor limit
    with the compensation term, exact execution by the wheel modules. Pose tasks also: the final
    pose within 1 mm and 1 mrad of the goal (heading modulo 2·pi), at rest in the last row,
    the via poses at ``via_nodes``, every node's position ``clearance`` from each obstacle.
    """
    problems: list[str] = []
    vals: dict[str, Any] = {"execution_error": execution_error}
    for key, arr in run.arrays().items():
        if not np.all(np.isfinite(arr)):
            problems.append(f"non-finite values in '{key}'")
    s = summarize(run)
    if s["violations"]:
        kinds = [k[len("violations_") :] for k in s if k.startswith("violations_") and s[k] > 0]
        problems.append(f"{s['violations']} limit violations ({', '.join(kinds)})")
    lim = platform.limits
    motor = np.abs(run.wheel_speed + platform.radii * platform.comp_factors * run.steer_rate)
    if motor.size and motor.max() > lim.drive_speed * (1 + 1e-6):
        problems.append(f"drive motor limit exceeded ({motor.max():.4g} m/s)")
    if execution_error > EXEC_TOL:
        problems.append(f"wheel modules do not execute the plan exactly ({execution_error:.3g})")
    if task is not None and run.n:
        goal = _targets(task)[-1]
        end = run.pose[-1]
        e_xy = float(np.hypot(*(end[:2] - goal[:2])))
        e_h = abs(_wrap(float(end[2] - goal[2])))
        vals["goal_error_m"] = e_xy
        vals["goal_error_rad"] = e_h
        if e_xy > GOAL_TOL_XY or e_h > GOAL_TOL_HEADING:
            problems.append(f"goal missed by {e_xy * 1e3:.3g} mm and {e_h * 1e3:.3g} mrad")
        if np.abs(run.wheel_speed[-1]).max() > REST_TOL or (
            np.abs(run.steer_rate[-1]).max() > REST_TOL
        ):
            problems.append("not at rest at the end")
        vias = _targets(task)[:-1]
        if vias:
            ev = [
                float(np.hypot(*(run.pose[k, :2] - v[:2])))
                for k, v in zip(via_nodes, vias, strict=True)
            ]
            eh = [
                abs(_wrap(float(run.pose[k, 2] - v[2])))
                for k, v in zip(via_nodes, vias, strict=True)
            ]
            vals["via_error_m"] = max(ev)
            vals["via_error_rad"] = max(eh)
            if max(ev) > GOAL_TOL_XY or max(eh) > GOAL_TOL_HEADING:
                problems.append(
                    f"via pose missed by {max(ev) * 1e3:.3g} mm / {max(eh) * 1e3:.3g} mrad"
                )
        if task.obstacles:
            pts = np.vstack([np.asarray(task.start[:2])[None], run.pose[:, :2]])
            dmin = min(float(ob.distance(pts).min()) for ob in task.obstacles)
            vals["min_clearance_m"] = dmin
            if dmin < task.clearance - 1e-6:
                problems.append(
                    f"comes within {dmin:.4g} m of an obstacle (clearance {task.clearance:g} m)"
                )
    return problems, vals


# --------------------------------------------------------------------------- the OCP's NLP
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


class _PoseNLP:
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
        rho = x[lay.i_rho.tolist()]
        u0 = x[lay.i_dir[:, 0].tolist()]
        u1 = x[lay.i_dir[:, 1].tolist()]
        u2 = x[lay.i_dir[:, 2].tolist()]
        vx, vy, om = rho * u0, rho * u1, rho * u2 / p.d_max
        a = om * dt
        sa, cb = _pose_series(a)
        dxb = (vx * sa - vy * cb) * dt
        dyb = (vx * cb + vy * sa) * dt
        qx, qy, qh = q[0, :].T, q[1, :].T, q[2, :].T
        px = ca.vertcat(start[0], qx[: n - 1])
        py = ca.vertcat(start[1], qy[: n - 1])
        ph = ca.vertcat(start[2], qh[: n - 1])
        ch, sh = ca.cos(ph), ca.sin(ph)
        g_pose = ca.vertcat(
            qx - (px + ch * dxb - sh * dyb), qy - (py + sh * dxb + ch * dyb), qh - (ph + a)
        )
        g_obs = []
        c = task.clearance
        for ob in task.obstacles:
            if ob.kind == "circle":
                cx, cy, r = ob.values
                g_obs.append(((qx - cx) ** 2 + (qy - cy) ** 2) - (r + c) ** 2)
            else:
                x0, y0, x1, y1 = ob.values
                ex = ca.fmax(ca.fabs(qx - (x0 + x1) / 2) - (x1 - x0) / 2, 0)
                ey = ca.fmax(ca.fabs(qy - (y0 + y1) / 2) - (y1 - y0) / 2, 0)
                g_obs.append(ex * ex + ey * ey - max(c, BOX_EPS) ** 2)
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


def _retime(traj: Mapping[str, np.ndarray], steps: int, n: int) -> dict[str, Any]:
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


# --------------------------------------------------------------------------- pose planning
def _validate_task(task: PoseTask) -> None:
    poses = [("start", task.start), *[(f"via[{i}]", v) for i, v in enumerate(task.via)]]
    poses.append(("goal", task.goal))
    for label, pose in poses:
        if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
            raise InputError(f"poses.{label} must be 3 finite numbers (x, y, heading)")
        for j, ob in enumerate(task.obstacles):
            if float(ob.distance(np.array(pose[:2], float))) < task.clearance:
                raise InputError(
                    f"poses.{label} lies inside obstacles[{j}] (clearance {task.clearance:g} m)"
                )
    if not math.isfinite(task.clearance) or task.clearance < 0:
        raise InputError("poses.clearance must be non-negative")

    def same(a: Sequence[float], b: Sequence[float]) -> bool:
        return bool(
            math.hypot(a[0] - b[0], a[1] - b[1]) <= GOAL_TOL_XY
            and abs(_wrap(a[2] - b[2])) <= GOAL_TOL_HEADING
        )

    for i, v in enumerate(task.via):
        prev = ("the start pose", task.start) if i == 0 else (f"via[{i - 1}]", task.via[i - 1])
        if same(v, prev[1]):
            raise InputError(f"poses.via[{i}] coincides with {prev[0]}: nothing to pass through")
        if same(v, task.goal):
            raise InputError(f"poses.via[{i}] coincides with the goal: nothing to pass through")


def _lower_bound(platform: Platform, task: PoseTask, dt: float) -> int:
    """Nodes below which no plan is expected (0.8 × simple bounds from the limits)."""
    lim = platform.limits
    pts = [np.asarray(task.start[:2])] + [np.asarray(t[:2]) for t in _targets(task)]
    dist = sum(float(np.hypot(*(b - a))) for a, b in itertools.pairwise(pts))
    speed = (
        lim.drive_speed
        if lim.max_translation is None
        else min(lim.drive_speed, lim.max_translation)
    )
    nt = bang_bang_steps(dist, speed, lim.drive_accel, dt)
    turn = abs(float(_targets(task)[-1][2] - task.start[2]))
    wmax = lim.max_rotation if lim.max_rotation is not None else lim.drive_speed / platform.d_max
    nr = int(turn / (wmax * dt))
    return max(0, int(0.8 * max(nt, nr)) - 1)


def plan_poses(
    platform: Platform,
    task: PoseTask,
    *,
    initial_steer: Any = None,
    scenario: str = "",
    progress: Progress | None = None,
    max_duration: float | None = None,
    weights: Weights | None = None,
    options: Mapping[str, Any] | None = None,
    slack_weight: float = SLACK_WEIGHT,
) -> PlanResult:
    """Minimum-time motion from ``task.start`` through ``task.via`` to ``task.goal``, at rest at
    both ends, within the wheel limits (see the module docstring for the formulation).

    Parameters
    ----------
    platform : Platform
    task : PoseTask
        Poses ``(x, y, heading)``, m, m, rad, world frame; obstacles and clearance, m.
    initial_steer : None, float or array_like (W,)
        Steering angles at the start, rad; None = free (chosen by the planner).
    scenario : str
        Name recorded in the run's meta.
    progress : callable(done, total), optional
        Called after each solve with the solves done and the expected total.
    max_duration : float, optional
        Longest plan considered, s (default and at most: the baseline's duration).
    weights : Weights, optional
        Cost weights of the OCP (default :data:`POSE_WEIGHTS`).
    options : mapping, optional
        IPOPT options for the solves.
    slack_weight : float
        Price of missing a target, per m (heading × d_max), in the elastic solves.

    Returns
    -------
    PlanResult
        ``mode="pose"``, ``baseline_duration`` set; ``info["source"]`` says whether the plan
        came from the optimiser or is the baseline itself.

    Raises
    ------
    InputError
        A pose inside an obstacle, non-finite poses, via poses coinciding with their neighbour
        or the goal, initial angles that do not agree on one ICM, a non-positive max_duration.
    """
    _validate_task(task)
    if max_duration is not None and not (math.isfinite(max_duration) and max_duration > 0):
        raise InputError(f"max_duration must be positive, got {max_duration!r}")
    dt = platform.dt
    weights = weights or POSE_WEIGHTS
    options = dict(options or {})
    start = np.asarray(task.start, float)
    targets = np.array(_targets(task))
    goal = targets[-1]
    free = initial_steer is None
    settings = {
        "mode": "pose",
        "max_duration": max_duration,
        "weights": asdict(weights),
        "options": options,
        "slack_weight": slack_weight,
        "initial_steer": "free" if free else "given",
    }
    try:
        base = baseline(platform, task, initial_steer)
    except Unreachable as exc:
        return PlanResult(False, "unreachable", str(exc), "pose", 0.0, 0.0, 0, 0, 0.0, None)
    n_base = max(base.n, 1)
    frac = [(k + 1) / n_base for k in base.via_nodes]

    def nodes_for(steps: int) -> list[int]:
        """Nodes of the via poses (in proportion to the baseline's) and of the goal."""
        out: list[int] = []
        for j, fr in enumerate(frac):
            lo_k = out[-1] + 1 if out else 0
            hi_k = steps - 2 - (len(frac) - 1 - j)
            out.append(min(max(lo_k, round(fr * steps) - 1), hi_k))
        return [*out, steps - 1]

    def verify(traj: Mapping[str, np.ndarray], steps: int) -> tuple[Run, list[str], dict[str, Any]]:
        run, err = _plan_run(
            platform,
            traj["steer"][:steps],
            traj["speed"][:steps],
            _icm_rows(traj["rho"][:steps], traj["u"][:steps]),
            np.asarray(traj["s_init"], float),
            cmd=None,
            cmd_raw=None,
            pose0=start,
            scenario=scenario,
            settings=settings,
            extra_meta={},
        )
        probs, vals = check_plan(
            platform, run, task=task, via_nodes=nodes_for(steps)[:-1], execution_error=err
        )
        return run, probs, vals

    base_traj = {
        "steer": base.steer,
        "speed": base.speed,
        "rho": base.rho,
        "u": base.direction,
        "pose": base.pose,
        "s_init": base.steer_init,
    }
    if base.n == 0:  # already there: one row at rest
        w = platform.n_wheels
        base_traj = {
            "steer": base.steer_init[None],
            "speed": np.zeros((1, w)),
            "rho": np.zeros(1),
            "u": np.array([[1.0, 0.0, 0.0]]),
            "pose": start[None],
            "s_init": base.steer_init,
        }
    _, probs_b, _ = verify(base_traj, n_base)
    if probs_b:  # a bug in the baseline, not bad input: say so loudly
        raise RuntimeError(f"planner: the baseline fails its own check: {'; '.join(probs_b)}")
    n_max = n_base
    if max_duration is not None:
        n_max = min(n_base, math.floor(max_duration / dt + 1e-9))
    log: list[dict[str, Any]] = []
    best: tuple[int, Mapping[str, np.ndarray], str] | None = None
    if n_max == n_base:
        best = (n_base, base_traj, "baseline")
    lo = min(_lower_bound(platform, task, dt), n_max - 1)
    hi = n_max if best is not None else n_max + 1
    solve_s = build_s = 0.0
    iters = solves = 0
    if n_max >= 2 and hi - lo > 1:
        t_build = time.perf_counter()
        nlp = _PoseNLP(platform, n_max, task, free, weights, options)
        build_s = time.perf_counter() - t_build
        total = max(1, math.ceil(math.log2(hi - lo)))
        ref: Mapping[str, np.ndarray] = base_traj
        # Bisection on N. A probe is feasible when its plan passes the check, infeasible when
        # the elastic solve converged with a miss; a solve that did not converge proves
        # nothing: the next probe goes halfway to the feasible end (a closer warm start) and
        # the undecided N is tried once more later, then counted infeasible.
        undecided: dict[int, int] = {}
        pending: int | None = None
        while hi - lo > 1:
            if best is None:
                mid = n_max
            elif pending is not None:
                mid, pending = pending, None
            else:
                mid = (lo + hi) // 2
            nodes = nodes_for(mid)
            z0 = nlp.pack(_retime(ref, mid, nlp.n), nodes, targets)
            ok, status, z, it, el = nlp.solve(
                mid, nodes, targets, z0, start, None if free else base.steer_init, slack_weight
            )
            solve_s += el
            iters += it
            solves += 1
            miss = nlp.slack(z)
            entry: dict[str, Any] = {
                "steps": mid,
                "status": status,
                "iterations": it,
                "solve_s": el,
                "miss": miss,
            }
            traj = nlp.unpack(z, mid)
            good = False
            # The independent check decides, not the solver's status: a solve stopped at its
            # iteration limit a few microns short of the goal is a valid plan, a "successful"
            # one with a miss is not.
            if np.all(np.isfinite(z)) and miss <= GOAL_TOL_XY:
                _, probs, _ = verify(traj, mid)
                entry["check"] = probs
                good = not probs
            if good:
                entry["verdict"] = "feasible"
                hi = mid
                best = (mid, traj, "optimiser")
                ref = traj
                if hi < REBUILD_FRACTION * nlp.n and nlp.n - hi >= REBUILD_MIN_NODES:
                    # Every node costs in every iteration: drop the idle tail.
                    t_build = time.perf_counter()
                    nlp = _PoseNLP(platform, hi, task, free, weights, options)
                    build_s += time.perf_counter() - t_build
                    entry["rebuilt"] = hi
            elif ok or best is None:
                entry["verdict"] = "infeasible"
                lo = mid
                if best is None:
                    log.append(entry)
                    break
                if ok:  # the closest approach in mid steps: a fair guess for the next N too
                    ref = traj
            else:
                undecided[mid] = undecided.get(mid, 0) + 1
                closer = (mid + hi) // 2
                if undecided[mid] >= 2 or closer <= mid:
                    entry["verdict"] = "infeasible (solver did not converge twice)"
                    lo = mid
                else:
                    entry["verdict"] = "undecided"
                    pending = closer
            log.append(entry)
            if progress is not None:
                progress(min(solves, total), total)
    if progress is not None:
        progress(1, 1)
    if best is None:
        last = log[-1] if log else {"status": "none", "miss": math.nan}
        return PlanResult(
            False,
            "infeasible",
            f"no plan within max_duration={max_duration:g} s reaches the goal (closest "
            f"miss {last['miss']:.3g} m, solver status {last['status']}; the baseline "
            f"takes {base.duration:.3f} s)",
            "pose",
            solve_s,
            build_s,
            iters,
            solves,
            0.0,
            None,
            base.duration,
            {"log": log},
        )
    steps, best_traj, source = best
    run, probs, vals = verify(best_traj, steps)
    assert not probs
    plan_meta = {
        "mode": "pose",
        "source": source,
        "baseline_duration": base.duration,
        "via_nodes": nodes_for(steps)[:-1],
        "solves": log,
        "obstacles": [{ob.kind: list(ob.values)} for ob in task.obstacles],
        "clearance": task.clearance,
        "goal": goal.tolist(),
    }
    run = Run(**{**run.arrays(), "meta": {**run.meta, "plan": plan_meta}})  # type: ignore[arg-type]
    proven = "; one step less found infeasible" if lo == steps - 1 and log else ""
    if source == "baseline":
        msg = f"the baseline ({base.duration:.3f} s, {steps} steps) is the plan{proven}"
    else:
        msg = (
            f"minimum time {steps * dt:.3f} s ({steps} steps; baseline {base.duration:.3f} s)"
            f"{proven}"
        )
    info = {**vals, "source": source, "log": log, "via_nodes": nodes_for(steps)[:-1]}
    info["lower_bound"] = lo
    return PlanResult(
        True,
        "optimal",
        msg,
        "pose",
        solve_s,
        build_s,
        iters,
        solves,
        steps * dt,
        run,
        base.duration,
        info,
    )


# --------------------------------------------------------------------------- command tracking
def plan_commands(
    platform: Platform,
    commands: Any,
    *,
    initial_steer: Any = None,
    scenario: str = "",
    progress: Progress | None = None,
    window: int = 600,
    lookahead: int = 250,
    weights: Weights | None = None,
    options: Mapping[str, Any] | None = None,
) -> PlanResult:
    """Track a whole command profile with the future known (see the module docstring).

    Parameters
    ----------
    commands : array_like, shape (n, 3)
        Commanded twists ``(vx, vy, omega)`` at ``t = k·dt`` (robot frame), clamped to the
        command limits as the simulator does; must be finite.
    initial_steer : None, float or array_like (W,)
        Steering angles at the start, rad (None: 0, SPEC §7).
    window, lookahead : int
        Scenarios of more than ``window`` steps are solved in windows of ``window`` nodes that
        keep their first ``window − lookahead`` nodes.
    weights, options
        Cost weights (default :data:`TRACK_WEIGHTS`, with the OCP's ``track_floor`` =
        :data:`TRACK_FLOOR`) and IPOPT options of the :class:`~icmplan.ocp.OCPSpec`.

    Returns
    -------
    PlanResult
        ``mode="track"``.
    """
    cmd_raw = np.asarray(commands, dtype=float)
    if cmd_raw.ndim != 2 or cmd_raw.shape[1] != 3 or cmd_raw.shape[0] < 1:
        raise InputError(f"plan: commands must have shape (n, 3), got {cmd_raw.shape}")
    if not np.all(np.isfinite(cmd_raw)):
        k = int(np.argmax(~np.all(np.isfinite(cmd_raw), axis=1)))
        raise InputError(f"plan: command row {k} (t = {k * platform.dt:g} s) is not finite")
    if window < 2 or not (0 <= lookahead < window):
        raise InputError(
            f"plan: need window ≥ 2 and 0 ≤ lookahead < window, got {window}, {lookahead}"
        )
    n = cmd_raw.shape[0]
    w = platform.n_wheels
    cmd, _ = clamp_command(platform, cmd_raw)
    weights = weights or TRACK_WEIGHTS
    options = dict(options or {})
    steer0 = (
        np.zeros(w)
        if initial_steer is None
        else np.broadcast_to(np.asarray(initial_steer, float), (w,)).copy()
    )
    if not np.all(np.isfinite(steer0)):
        raise InputError("plan: initial_steer must be finite")
    horizon = min(n, window)
    keep = horizon if n <= window else window - lookahead
    n_windows = 1 if n <= window else math.ceil((n - window) / keep) + 1
    settings = {
        "mode": "track",
        "window": window,
        "lookahead": lookahead,
        "track_floor": TRACK_FLOOR,
        "weights": asdict(weights),
        "options": options,
    }
    t0 = time.perf_counter()
    ocp = OCP(
        OCPSpec(
            platform,
            horizon=horizon,
            weights=weights,
            options={**_TRACK_IPOPT, **options},
            track_floor=TRACK_FLOOR,
        )
    )
    build_s = time.perf_counter() - t0
    state = WheelState.at_rest(platform, steer0)
    chunks: list[OCPResult] = []
    taken: list[int] = []
    guess: Guess | None = None
    solve_s, iters, tries = 0.0, 0, 0
    log: list[dict[str, Any]] = []
    k0 = 0
    j = 0
    while k0 < n:
        seg = cmd[k0 : k0 + horizon]
        if len(seg) < horizon:
            seg = np.vstack([seg, np.repeat(seg[-1:], horizon - len(seg), 0)])
        # Warm start: the previous window shifted; else (and when that fails) the wheels held
        # with a small rho along their ICM, nearly feasible, which IPOPT handles far better
        # over a long horizon than the command-seeded guess; that one is the last resort.
        seeds = ["hold", "command"] if guess is None else ["shifted", "hold", "command"]
        last = k0 + horizon >= n
        m = n - k0 if last else keep
        best_res: OCPResult | None = None
        window_tries = 0
        for seed in seeds:
            if seed == "hold":
                g = ocp.guess_hold(state, seg)
            elif seed == "command":
                g = ocp.guess_from_command(state, seg)
            else:
                assert guess is not None
                g = guess
            res = ocp.solve(state, seg, g)
            solve_s += res.solve_ms / 1e3
            iters += max(res.iterations, 0)
            tries += 1
            window_tries += 1
            if res.success and (best_res is None or res.cost < best_res.cost):
                best_res = res
            # A wheel that reverses while the command does not ask for it is the mark of a
            # poor local optimum (the wheels swing through pi): try the other seeds too.
            if best_res is not None and not np.any(count_flips(best_res.speed[:m])):
                break
        if best_res is not None:
            res = best_res
        log.append(
            {
                "window": j,
                "t0": k0 * platform.dt,
                "status": res.status,
                "iterations": res.iterations,
                "solve_s": res.solve_ms / 1e3,
                "tries": window_tries,
            }
        )
        j += 1
        if progress is not None:
            progress(j, n_windows)
        if not res.success:
            return PlanResult(
                False,
                "solver_failed",
                f"window {j} of {n_windows} (t = {k0 * platform.dt:g} s): solver "
                f"status {res.status}",
                "track",
                solve_s,
                build_s,
                iters,
                tries,
                0.0,
                None,
                None,
                {"log": log},
            )
        chunks.append(res)
        taken.append(m)
        if last:
            break
        i = m - 1
        state = WheelState(
            res.steer[i].copy(),
            res.steer_rate[i].copy(),
            res.speed[i].copy(),
            res.speed_rate[i].copy(),
        )
        guess = ocp.shift(res.guess, m)
        k0 += m
    steer = np.vstack([c.steer[:m] for c, m in zip(chunks, taken, strict=True)])
    speed = np.vstack([c.speed[:m] for c, m in zip(chunks, taken, strict=True)])
    icm = np.vstack([c.icm[:m] for c, m in zip(chunks, taken, strict=True)])
    run, err = _plan_run(
        platform,
        steer,
        speed,
        icm,
        steer0,
        cmd=cmd,
        cmd_raw=cmd_raw,
        pose0=np.zeros(3),
        scenario=scenario,
        settings=settings,
        extra_meta={"plan": {"mode": "track", "windows": len(chunks), "solves": log}},
    )
    probs, vals = check_plan(platform, run, execution_error=err)
    info = {**vals, "log": log, "windows": len(chunks)}
    if probs:
        return PlanResult(
            False,
            "check_failed",
            "; ".join(probs),
            "track",
            solve_s,
            build_s,
            iters,
            tries,
            0.0,
            None,
            None,
            info,
        )
    how = "one solve" if len(chunks) == 1 else f"{len(chunks)} windows of {window} steps"
    return PlanResult(
        True,
        "optimal",
        f"tracked {n} steps in {how}",
        "track",
        solve_s,
        build_s,
        iters,
        tries,
        n * platform.dt,
        run,
        None,
        info,
    )


def plan(
    platform: Platform,
    scenario: Scenario,
    *,
    progress: Progress | None = None,
    window: int = 600,
    lookahead: int = 250,
    max_duration: float | None = None,
    weights: Weights | None = None,
    options: Mapping[str, Any] | None = None,
) -> PlanResult:
    """Plan a scenario offline: a ``[poses]`` task by :func:`plan_poses` (minimum time), a
    command profile by :func:`plan_commands` (tracked with the future known).

    ``window`` and ``lookahead`` apply to command tracking, ``max_duration`` to pose tasks;
    ``progress(done, total)`` is called as solves finish. Bad input raises
    :class:`~icmplan.errors.InputError`; a plan that cannot be found is a result with
    ``success=False``.
    """
    if scenario.poses is not None:
        return plan_poses(
            platform,
            scenario.poses,
            initial_steer=scenario.initial_steer,
            scenario=scenario.name,
            progress=progress,
            max_duration=max_duration,
            weights=weights,
            options=options,
        )
    _, commands = scenario.sample(platform.dt)
    return plan_commands(
        platform,
        commands,
        initial_steer=scenario.initial_steer,
        scenario=scenario.name,
        progress=progress,
        window=window,
        lookahead=lookahead,
        weights=weights,
        options=options,
    )
