"""The baseline: a simple pose-to-pose motion, feasible by construction, that bounds the
minimum-time plan from above and is its first warm start.

Per leg (to each via pose, then the goal): turn the wheels at rest to the direction of travel,
drive straight with the discrete bang-bang profile of the drive limits (around obstacles along
a shortest polyline of a small visibility graph), turn the wheels at rest to tangential, rotate
in place with the bang-bang profile; at rest at every via pose. Every profile is jerk-limited
(:func:`~icmplan.planner.profiles.jerk_limited`): the steering and drive jerk stay within the
platform's limits, from rest and back to rest.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from icmplan.errors import InputError
from icmplan.kinematics import integrate_poses, wheel_direction, wheel_setpoints
from icmplan.planner.geometry import icm_rows, pose_targets, slerp, wheels_for
from icmplan.planner.profiles import bang_bang_steps, ramp, rest_to_rest_jerk
from icmplan.platform import Platform
from icmplan.scenario import Obstacle, PoseTask
from icmplan.sim import initial_angles

__all__ = ["DETOUR_MARGIN", "Baseline", "Unreachable", "baseline", "initial_direction"]

#: Extra distance kept from obstacles by the baseline's detours, m (the plan keeps clearance).
DETOUR_MARGIN = 0.02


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

    def __init__(self, platform: Platform, steer0: np.ndarray, u0: np.ndarray, jerk: bool) -> None:
        self.p = platform
        self.dt = platform.dt
        self.jerk = jerk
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
        faster than it), by the jerk-limited bang-bang profile of the steering limits, slowed
        until every wheel's finite-difference rate, acceleration and jerk are within them.
        """
        lim = self.p.limits
        m = 600
        sig = np.linspace(0.0, 1.0, m + 1)
        path = slerp(self.u, tgt, sig)
        w = self.p.n_wheels
        # Branch-continuous angles along the path: unwrap modulo pi (the two branches), then
        # shift onto the wheels' present angles.
        raw = np.asarray(wheel_setpoints(self.p, icm_rows(np.ones(m + 1), path), np.zeros(w))[0])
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
        j = lim.steer_jerk * (1 - 1e-9) if self.jerk else None
        zero = np.zeros((1, w))
        for _ in range(120):
            n0 = max(2, bang_bang_steps(total, v, a, self.dt))
            rates = ramp(total, v, a, self.dt, n0, jerk=j)
            n = len(rates)
            lam_k = np.minimum(np.cumsum(rates) * self.dt, total)
            lam_k[-1] = total
            sig_k = np.interp(lam_k, lam, sig)
            us = slerp(self.u, tgt, sig_k)
            ref = np.stack([np.interp(sig_k, sig, dense[:, i]) for i in range(w)], axis=1)
            ss = np.asarray(wheel_setpoints(self.p, icm_rows(np.ones(n), us), ref)[0], float)
            r = np.diff(np.vstack([self.s[None], ss]), axis=0) / self.dt
            acc = np.diff(np.vstack([zero, r]), axis=0) / self.dt
            r_ok = np.abs(r).max() <= self.steer_rate * (1 - 1e-10)
            a_ok = np.abs(acc).max() <= lim.steer_accel * (1 - 1e-10)
            # the jerk back to rest too: the next phase starts at zero acceleration
            j_ok = not self.jerk or (
                np.abs(rest_to_rest_jerk(r, self.dt)).max() <= lim.steer_jerk * (1 - 1e-10)
            )
            if r_ok and a_ok and j_ok and np.abs(r[-1]).max() < 1e-12:
                return ss, us
            if not a_ok:
                a *= 0.85
            if not r_ok:
                v *= 0.95
            if not j_ok and j is not None:
                j *= 0.85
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
        the jerk-limited bang-bang profile of rho; the wheels stay put."""
        if abs(amount) < 1e-12:
            return
        lim = self.p.limits
        _s, f = wheels_for(self.p, self.u, self.s)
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
        jerk = lim.drive_jerk / fmax * (1 - 1e-9) if self.jerk else None
        rates = ramp(dist, speed * (1 - 1e-9), accel * (1 - 1e-9), self.dt, jerk=jerk)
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
            _, f = wheels_for(p, u[k], steer[k])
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


def initial_direction(
    platform: Platform, initial_steer: Any
) -> tuple[np.ndarray | None, np.ndarray | None]:
    if initial_steer is None:
        return None, None
    s0 = initial_angles(platform, initial_steer, "plan")
    # Signed so that the wheels roll forward (the kinematics' convention); the baseline is
    # the same motion from -u (rho and u change sign together).
    u, resid = wheel_direction(platform, s0)
    if resid > 1e-6:
        raise InputError(
            f"initial_steer {np.round(s0, 4).tolist()} do not agree on one ICM (disagreement "
            f"{resid:.3g}); the planner keeps every wheel on one ICM, also at rest"
        )
    return s0, u


def baseline(
    platform: Platform, task: PoseTask, initial_steer: Any = None, *, jerk: bool = True
) -> Baseline:
    """The simple feasible motion for ``task``: per leg (to each via pose, then the goal) turn
    the wheels at rest to the direction of travel, drive each segment of the shortest clear
    polyline with the bang-bang drive profile (turning the wheels at rest between segments),
    turn the wheels at rest to tangential and rotate in place to the leg's heading.

    Wheel turns at rest follow the great circle between the two ICM directions, so the wheels
    agree on one ICM throughout (as the OCP requires); they are timed by a bang-bang profile of
    the path parameter, slowed until every wheel's finite-difference rate and acceleration are
    within the limits. Every node satisfies the OCP's constraints; the duration is the sum of the
    phases' discrete bang-bang times. With ``jerk`` (the default) every profile is also
    jerk-limited, from rest to rest; without, the motion is shorter but its accelerations jump
    (the planner's first guess for its coarse solve, which has no jerk rows).

    Raises
    ------
    InputError
        Bad initial angles (see :func:`plan_poses`).
    Unreachable
        No collision-free polyline to a via pose or the goal.
    """
    start = np.asarray(task.start, float)
    s0, u0 = initial_direction(platform, initial_steer)
    targets = pose_targets(task)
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
        s0, _ = wheels_for(platform, u0, np.zeros(platform.n_wheels))
    b = _Builder(platform, s0, u0, jerk)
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
