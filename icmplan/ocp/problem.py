"""The :class:`OCP`: an :class:`~icmplan.ocp.OCPSpec` built once (:mod:`icmplan.ocp.build`),
then solved per step from a guess (cold, held, or the previous solution shifted)."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, Literal

import casadi as ca
import numpy as np

from icmplan.kinematics import (
    axis_velocities,
    icm_to_twist,
    nearest_branch,
    slerp,
    wheel_direction,
)
from icmplan.ocp.build import SOLVE_LOCK, Symbolic, build_nlp, make_solver
from icmplan.ocp.layout import NLP, Guess, OCPResult, SolveStatus, StageDims, make_layout
from icmplan.ocp.spec import RTI_TOL, OCPSpec, check_options_taken
from icmplan.platform import Platform
from icmplan.state import WheelState

__all__ = ["OCP", "ShiftTail"]

#: How :meth:`OCP.shift` fills the freed stages: continue at constant accelerations on one
#: ICM (the MPC's one-step shift) or brake each wheel's steering (long shifts).
ShiftTail = Literal["continue", "brake"]

#: Samples of the great-circle path of :meth:`OCP.guess_turn` (its wheel angles are
#: interpolated between them).
_TURN_SAMPLES = 129
#: Ratio of consecutive candidate durations of that turn.
_TURN_RATIO = 1.03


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
        self.n_wheels = p.n_wheels
        self.horizon = n = spec.horizon
        self._dims = dims = StageDims.of(spec)
        self.nd, self.n_slack, self.nu, self.nx = dims.nd, dims.n_slack, dims.nu, dims.nx
        self._acc_states = dims.acc_states
        self.n_stage = dims.n_stage
        t0 = time.perf_counter()
        self.solver: ca.Function | None = None
        self._nlp: NLP | None = None
        self._sym: Symbolic | None = None
        if bounds is not None and isinstance(solver, ca.Function):
            b = {k: np.asarray(bounds[k], float) for k in ("lbx", "ubx", "lbg", "ubg")}
            self.n_x, self.n_g = len(b["lbx"]), len(b["lbg"])
            ng_stage = [int(v) for v in np.asarray(bounds["ng_stage"])]
            if len(ng_stage) != n + 1:  # N stages and the terminal rows
                raise ValueError(f"bounds of another horizon: {len(ng_stage) - 1} ≠ {n}")
            self.layout = make_layout(
                dims,
                list(b["lbx"]),
                list(b["ubx"]),
                list(b["lbg"]),
                list(b["ubg"]),
                ng_stage,
                int(np.asarray(bounds["n_p"]).ravel()[0]),
            )
        else:
            self._sym = sym = build_nlp(spec, dims)
            self._nlp = sym.nlp
            self.layout = sym.nlp.layout
            self.n_x, self.n_g = self.layout.n_x, self.layout.n_g
            if solver is True:
                self.attach(make_solver(spec, dims, sym))
        if isinstance(solver, ca.Function):
            self.attach(solver)
        self.build_s = time.perf_counter() - t0
        del n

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
        # numpy inputs to DM and the outputs back was a large part of an RTI step
        # (notes/ocp.md).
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

    def with_options(self, options: Mapping[str, Any]) -> OCP:
        """The same problem solved with ``options`` over this one's solver options (e.g.
        another time limit): only the ``nlpsol`` is built (~0.12 s at N = 20 against 0.3 s
        with the symbolic build). Guesses and results of the two are interchangeable."""
        if self._sym is None:
            raise RuntimeError("OCP made from a solver and bounds: no symbolic NLP")
        spec = replace(self.spec, options={**self.spec.options, **options})
        return OCP(spec, make_solver(spec, self._dims, self._sym), self.bounds())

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

    def guess_from_wheels(
        self,
        state: WheelState,
        steer: np.ndarray,
        speed: np.ndarray,
        direction: np.ndarray,
        like: Guess | None = None,
    ) -> Guess:
        """A guess whose nodes are the given wheel setpoints executed from ``state``.

        ``steer``, ``speed`` (N, W) are the nodes' angles and speeds (rates and normalised
        accelerations by finite differences, as the modules execute them), ``direction``
        (N, 3) their scaled twists: each node's ICM direction is the twist's (rho its norm);
        a zero twist keeps the previous node's direction (at rest, the wheels'). The
        multipliers are ``like``'s (a solved plan near these setpoints), else none. The MPC
        warm-starts from such a guess after sending the setpoints of exact following, which
        its last plan's nodes are not."""
        p = self.spec.platform
        lim, dt, lay = p.limits, self.spec.step, self.layout
        n = self.horizon
        s = np.asarray(steer, float).reshape(n, -1)
        v = np.asarray(speed, float).reshape(n, -1)
        r = np.diff(np.vstack([state.steer, s]), axis=0) / dt
        alpha = np.diff(np.vstack([state.steer_rate, r]), axis=0) / dt
        beta = np.diff(np.vstack([state.speed, v]), axis=0) / dt
        alpha = np.clip(alpha / lim.steer_accel, -1.0, 1.0)
        beta = np.clip(beta / lim.drive_accel, -1.0, 1.0)
        d = np.asarray(direction, float).reshape(n, 3)
        rho = np.linalg.norm(d, axis=1)
        u = np.empty_like(d)
        u_prev = _direction_of_wheels(p, np.asarray(state.steer, float))
        for k in range(n):  # a zero twist keeps the direction before it
            u_prev = d[k] / rho[k] if rho[k] > 1e-12 else u_prev
            u[k] = u_prev
        x = np.zeros(self.n_x)
        x[lay.alpha], x[lay.beta] = alpha, beta
        if self._acc_states:
            x[lay.steer_accel] = lim.steer_accel * alpha
            x[lay.drive_accel] = lim.drive_accel * beta
        x[lay.rho] = rho
        x[lay.direction] = u if self.nd == 3 else self._dir_angles(u)
        x[lay.steer], x[lay.rate], x[lay.speed] = s, r, v
        if like is None:
            return Guess(x)
        return Guess(x, like.lam_x, like.lam_g)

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

    def guess_turn(self, state: WheelState, commands: np.ndarray) -> Guess | None:
        """A coordinated guess for a start from rest toward the commands' ICM: the ICM
        direction moved along the great circle from the one the wheels agree on to the last
        non-zero command's, on the smoothstep ``s = 10x³ − 15x⁴ + 6x⁵`` of ``x = t/T``, with
        ``T`` the shortest (of a grid 3 % apart) that keeps every wheel's angle within its
        steering rate, acceleration and jerk limits from ``state`` (at rest: zero
        acceleration); each node's wheels exactly on its ICM, and rho the command's component
        along the direction, rising at most at half the drive acceleration (per unit rho).
        None when every command is zero.

        :meth:`guess_hold` keeps the wheels where they are, at the saddle the cost has in the
        ICM direction at rho = 0; from there IPOPT needed 9-35 iterations (175 on eight
        captured starts from rest), from this guess 7-12 (74) with its own initial multipliers
        (``warm_start_init_point`` "no"), to the same optima (notes/mpc.md, fourteenth
        session).
        """
        p = self.spec.platform
        lim = p.limits
        n, dt = self.horizon, self.spec.step
        scale = np.array([1.0, 1.0, p.d_max])
        c = np.asarray(commands, dtype=float).reshape(n, 3) * scale
        nz = np.flatnonzero(np.linalg.norm(c, axis=1) > 1e-9)
        if not len(nz):
            return None
        target = c[nz[-1]] / np.linalg.norm(c[nz[-1]])
        steer0 = np.asarray(state.steer, float)
        u0 = _direction_of_wheels(p, steer0)
        if float(u0 @ target) < 0.0:
            u0 = -u0
        # The path: wheel angles along the great circle, sampled in s and unwrapped (mod pi).
        path_u = slerp(u0, target, np.linspace(0.0, 1.0, _TURN_SAMPLES))
        ax, ay = _axis_dir(p, path_u)
        raw = np.arctan2(ay, ax)
        path = np.unwrap(raw, period=np.pi, axis=0)
        path += nearest_branch(raw[0], np.hypot(ax[0], ay[0]), steer0) - path[0]
        # Every candidate T at once (a geometric grid, 3 % apart, up to 100 s); the shortest
        # whose profile keeps every wheel within its rate, acceleration and jerk limits.
        T = dt * _TURN_RATIO ** np.arange(int(math.log(100.0 / dt) / math.log(_TURN_RATIO)) + 1)
        x = np.minimum(dt * np.arange(1, n + 1)[None] / T[:, None], 1.0)  # (T, N)
        s_all = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
        pos = s_all * (_TURN_SAMPLES - 1)
        i = np.minimum(pos.astype(int), _TURN_SAMPLES - 2)
        w = (pos - i)[..., None]
        steer_all = (1.0 - w) * path[i] + w * path[i + 1]  # (T, N, W)
        before = np.broadcast_to(steer0, (len(T), 1, len(steer0)))
        rate = np.diff(np.concatenate([before, steer_all], axis=1), axis=1) / dt
        r0 = np.broadcast_to(np.asarray(state.steer_rate, float), before.shape)
        acc = np.diff(np.concatenate([r0, rate], axis=1), axis=1) / dt
        jerk = np.diff(np.concatenate([np.zeros_like(before), acc], axis=1), axis=1) / dt
        ok = (
            np.all(np.abs(rate) <= lim.steer_rate, axis=(1, 2))
            & np.all(np.abs(acc) <= lim.steer_accel, axis=(1, 2))
            & np.all(np.abs(jerk) <= lim.steer_jerk, axis=(1, 2))
        )
        best = int(np.argmax(ok)) if ok.any() else len(T) - 1
        s, near = s_all[best], steer_all[best]
        u = slerp(u0, target, s)
        ax, ay = _axis_dir(p, u)
        steer = nearest_branch(np.arctan2(ay, ax), np.hypot(ax, ay), near)
        factor = _speed_factor(p, u, steer)
        want = np.maximum(np.sum(u * c, axis=1), 0.0)
        rise = 0.5 * lim.drive_accel * dt / np.maximum(np.max(np.abs(factor), axis=1), 1e-9)
        rho = np.zeros(n)
        for k in range(n):
            rho[k] = min(want[k], (rho[k - 1] if k else 0.0) + rise[k])
        # A node at rho = 0 keeps its own direction (guess_from_wheels takes the twist's).
        direction = u * np.maximum(rho, 1e-9)[:, None]
        return self.guess_from_wheels(state, steer, rho[:, None] * factor, direction)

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
        return self._dir_angles(np.asarray(u, float)[None])[0]

    @staticmethod
    def _dir_angles(u: np.ndarray) -> np.ndarray:
        """Rows of unit directions as the spherical parametrisation's (phi, theta)."""
        return np.stack([np.arctan2(u[:, 1], u[:, 0]), np.arcsin(np.clip(u[:, 2], -1, 1))], 1)

    def shift(self, guess: Guess, steps: int = 1, tail: ShiftTail = "continue") -> Guess:
        """The guess advanced by ``steps`` nodes (receding horizon).

        The freed stages at the end continue the last one consistently with the dynamics.
        ``tail="continue"`` (the MPC's one-step shift): at constant accelerations on the ICM
        the wheels agree on best (:meth:`_coordinated_stage`; the per-wheel braking below
        where that does not apply). ``tail="brake"`` (long shifts, e.g. the planner's windows
        of hundreds of nodes, where constant accelerations would run the wheels to their rate
        bounds and keep them turning: a 60 s plan took 2702 IPOPT iterations from such guesses
        against 258): the steering brakes toward rest at the acceleration limit (zero rate
        within one step when it can, so the angles and with them the parallel constraints are
        held), the drive speed, rho and the ICM direction are held. Repeating the last stage
        verbatim instead would leave a dynamics gap of ``dt·steer_accel·alpha`` when the plan
        ends in a turn, which IPOPT needs many iterations to close (notes/ocp.md).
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
            if tail == "continue" and self._coordinated_stage(x, j, dj, djv):
                continue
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

    def _coordinated_stage(self, x: np.ndarray, j: int, dj: float, djv: float) -> bool:
        """Write stage ``j`` of a shifted guess as the continuation of stage ``j−1`` at
        constant accelerations (``alpha``, ``beta`` repeated, within the rate and speed
        bounds and the jerk rows' ``dj``, ``djv``), the ICM direction and rho those wheels
        agree on best (least squares): the dynamics and jerk rows hold exactly, and the
        coordination rows miss by the coordinated motion's curvature over one period.

        Braking each wheel's steering on its own (the fallback below) leaves the wheels of
        a plan that ends in a turn on no ICM: the last stage's coordination rows then miss by
        0.03-0.7 (fig10's rotation), and IPOPT needs ~8 iterations from that guess where 3-4
        suffice from this one (notes/mpc.md, eighth session). False (nothing written) for the
        spherical parametrisation or without a stage before ``j``."""
        lay = self.layout
        if self.nd != 3 or j < 1:
            return False
        p = self.spec.platform
        lim, dt = p.limits, self.spec.step
        s1, r1, v1 = x[lay.steer[j - 1]], x[lay.rate[j - 1]], x[lay.speed[j - 1]]
        a1, b1 = x[lay.alpha[j - 1]], x[lay.beta[j - 1]]
        da, dv = lim.steer_accel * dt, lim.drive_accel * dt
        # Constant acceleration, as far as the rate and speed bounds let it (within the jerk).
        alpha = np.clip(a1, (-lim.steer_rate - r1) / da, (lim.steer_rate - r1) / da)
        alpha = np.clip(alpha, a1 - dj, a1 + dj)
        beta = np.clip(b1, (-lim.drive_speed - v1) / dv, (lim.drive_speed - v1) / dv)
        beta = np.clip(beta, b1 - djv, b1 + djv)
        rate = r1 + da * alpha
        steer = s1 + dt * rate
        speed = v1 + dv * beta
        u1 = x[lay.direction[j - 1]]
        u, _ = wheel_direction(p, steer)
        if not np.all(np.isfinite(u)):
            return False
        u = u if float(u @ u1) >= 0.0 else -u
        f = _speed_factor(p, u, steer)
        ff = float(f @ f)
        rho = float(f @ speed) / ff if ff > 1e-12 else float(x[lay.rho[j - 1]])
        self._set_stage(x, j, (r1, v1), (steer, rate, speed), rho, u)
        return True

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
        from it). The time budget is the caller's: it measures ``solve_ms``. An option value
        the solver refused as it started is an :class:`~icmplan.errors.InputError`
        (:func:`~icmplan.ocp.spec.check_options_taken`), not a failed solve.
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
                with SOLVE_LOCK:
                    self._trigger()
                steps += 1
                stats = self._buf.stats()
                ok = bool(stats.get("success", False))
                status = str(stats.get("return_status", "unknown"))
                check_options_taken(status, self.spec.options)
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


# ---------------------------------------------------------------------- numpy helpers
def _axis_dir(platform: Platform, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis velocities (ax, ay) of the scaled-twist direction(s) ``u``, shape (3,) or (m, 3)."""
    return axis_velocities(platform, u / np.array([1.0, 1.0, platform.d_max]))


def _unbranched(platform: Platform, u: np.ndarray) -> np.ndarray:
    ax, ay = _axis_dir(platform, u)
    return np.arctan2(ay, ax)


def _branch_nearest(platform: Platform, u: np.ndarray, steer: np.ndarray) -> np.ndarray:
    ax, ay = _axis_dir(platform, u)
    return nearest_branch(np.arctan2(ay, ax), np.hypot(ax, ay), steer)


def _speed_factor(platform: Platform, u: np.ndarray, steer: np.ndarray) -> np.ndarray:
    """Each wheel's speed per unit rho along ``u`` at angles ``steer`` (one row or rows)."""
    ax, ay = _axis_dir(platform, u)
    return ax * np.cos(steer) + ay * np.sin(steer) + u[..., 2:3] / platform.d_max * platform.offsets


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
