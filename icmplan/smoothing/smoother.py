"""The online smoother :class:`RuckigSmoother` (the design is in :mod:`icmplan.smoothing`)."""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from typing import Any

import numpy as np
import ruckig

from icmplan.kinematics import estimate_twist, flip_icm, twist_to_icm
from icmplan.limits import clip_setpoints
from icmplan.platform import Platform
from icmplan.smoothing.fallback import clip_abs, consistent_accel, jerk_limited_step
from icmplan.smoothing.group import RuckigFailure, RuckigGroup, State
from icmplan.smoothing.settings import (
    INSIDE,
    RTOL,
    STEP_MS_WINDOW,
    SYNC,
    SmoothingSettings,
    SmoothingStats,
)
from icmplan.state import WITHIN_LIMITS, Setpoint, WheelState

#: Working limits (RuckigSmoother._grow_limits): velocity this many times the largest rate
#: asked, acceleration and jerk this many times the previous one per period, and a floor of the
#: velocity limit (rad/s, m/s) before anything moved.
_SCALE_V = 4.0
_SCALE_T = 2.0
_SCALE_FLOOR = 1e-6


class RuckigSmoother:
    """Jerk-limited smoothing of a controller's wheel setpoints (see the module docstring).

    Parameters
    ----------
    platform : Platform
        Limits (``steer_rate/accel/jerk``, ``drive_speed/accel/jerk``) and ``dt``.
    settings : SmoothingSettings, optional

    Notes
    -----
    ``reset(state)`` must be called before the first ``step``; it also clears :attr:`stats`.
    """

    name = "ruckig"

    def __init__(self, platform: Platform, settings: SmoothingSettings | None = None) -> None:
        self.platform = platform
        self.settings_ = settings if settings is not None else SmoothingSettings()
        cfg = self.settings_
        lim = platform.limits
        w = platform.n_wheels
        self._w = w
        self._dt = platform.dt
        # The platform's limits; Ruckig is given the working limits _vmax, _amax, _jmax
        # (_working_limits: never above these, capped to the scale of the setpoints).
        self._limits = (
            (lim.steer_rate, lim.steer_accel, lim.steer_jerk),
            (lim.drive_speed, lim.drive_accel, lim.drive_jerk),
        )
        self._vmax = [lim.steer_rate] * w + [lim.drive_speed] * w
        self._amax = [lim.steer_accel] * w + [lim.drive_accel] * w
        self._jmax = [lim.steer_jerk] * w + [lim.drive_jerk] * w
        self._scale = [0.0, 0.0]  # largest steering rate and |speed| asked since reset
        self._limits_set = False
        self._rr = (platform.radii * platform.comp_factors).tolist()
        self._motor_max = lim.drive_speed * INSIDE
        pos, vel = ruckig.ControlInterface.Position, ruckig.ControlInterface.Velocity
        ifaces = [pos] * w + [vel] * w
        if cfg.synchronize == "none":
            # One instance per DoF, each with "time" (on one DoF that only applies the
            # minimum duration; Synchronization.No would skip it and the DoF arrive early).
            slices = [slice(i, i + 1) for i in range(2 * w)]
            sync = ruckig.Synchronization.Time
        else:
            sync = SYNC[cfg.synchronize]
            slices = (
                [slice(0, 2 * w)] if cfg.grouping == "joint" else [slice(0, w), slice(w, 2 * w)]
            )
        self._groups = [
            RuckigGroup(
                sl, ifaces[sl], self._vmax[sl], self._amax[sl], self._jmax[sl], self._dt, sync
            )
            for sl in slices
        ]
        # Hold: every DoF on the velocity interface towards rest, time-synchronised so that the
        # speeds fall together and the ICM is kept while the base stops.
        self._hold = RuckigGroup(
            slice(0, 2 * w),
            [vel] * (2 * w),
            self._vmax,
            self._amax,
            self._jmax,
            self._dt,
            ruckig.Synchronization.Time,
        )
        self._ready = False
        self._was_holding = False
        zeros = [0.0] * (2 * w)
        self._p, self._v, self._a = list(zeros), list(zeros), list(zeros)
        # Raw setpoints of the last three periods, oldest first.
        self._raw_steer: list[list[float]] = [[0.0] * w] * 3
        self._raw_speed: list[list[float]] = [[0.0] * w] * 3
        self._ms = np.zeros(STEP_MS_WINDOW)
        self._ms_sum = self._ms_max = 0.0
        self._clipped = 0
        self._reset_stats()

    # ------------------------------------------------------------------ interface
    def __repr__(self) -> str:
        return f"RuckigSmoother(platform={self.platform.name!r}, settings={self.settings_!r})"

    def settings(self) -> dict[str, Any]:
        """The settings, JSON-serialisable (for a run file's ``meta``)."""
        return asdict(self.settings_)

    @property
    def stats(self) -> SmoothingStats:
        """Counters and per-step times since the last ``reset``."""
        return SmoothingStats(
            steps=self._steps,
            replans=self._replans,
            ruckig_errors=self._errors,
            unsynchronized=self._unsync,
            fallbacks=self._fallbacks,
            hold_steps=self._holds,
            last_result=self._last_result,
            last_error=self._last_error,
            passed=self._passed,
            clipped=self._clipped,
            step_ms=self._step_ms_window(),
            step_ms_mean=self._ms_sum / self._steps if self._steps else 0.0,
            step_ms_max=self._ms_max,
        )

    def _step_ms_window(self) -> np.ndarray:
        n, k = self._steps, STEP_MS_WINDOW
        if n <= k:
            return self._ms[:n].copy()
        i = n % k
        return np.concatenate([self._ms[i:], self._ms[:i]])

    def reset(self, state: WheelState) -> None:
        """Start from the measured ``state`` (steering acceleration taken as 0).

        Rates beyond their limits are clipped, and the drive acceleration so that the speed can
        still stop within ``drive_speed``. The raw history is taken as the measured motion.
        """
        w = self._w
        steer = _as_list(state.steer, w, "state.steer")
        rate = _as_list(state.steer_rate, w, "state.steer_rate")
        speed = _as_list(state.speed, w, "state.speed")
        accel = _as_list(state.speed_rate, w, "state.speed_rate")
        if not all(map(math.isfinite, steer + rate + speed + accel)):
            raise ValueError("RuckigSmoother.reset: the wheel state must be finite")
        self._scale = [0.0, 0.0]
        self._limits_set = False
        # The drive's acceleration counts as the speed it adds in one period, so that the
        # reset state is one the working limits can brake from.
        self._grow_limits(
            max(map(abs, rate)),
            max(abs(x) + abs(y) * self._dt for x, y in zip(speed, accel, strict=True)),
        )
        vs, vd = self._vmax[0], self._vmax[w]
        p = list(steer) + [0.0] * w
        v = [clip_abs(x, vs) for x in rate] + [clip_abs(x, vd) for x in speed]
        a = [0.0] * w + [
            consistent_accel(v[w + i], clip_abs(accel[i], self._amax[w]), vd, self._jmax[w])
            for i in range(w)
        ]
        self._set_state(p, v, a)
        self._out_steer = np.array(steer)
        self._out_rate = np.array(v[:w])
        self._out_speed = np.array(v[w:])
        self._out_accel = np.zeros(w)  # finite differences of the outputs (pass_within)
        self._out_dspeed = np.array(a[w:])
        dt = self._dt
        self._raw_steer = [
            [s - j * r * dt for s, r in zip(steer, v[:w], strict=True)] for j in (2, 1, 0)
        ]
        self._raw_speed = [
            [x - j * y * dt for x, y in zip(v[w:], a[w:], strict=True)] for j in (2, 1, 0)
        ]
        self._ready = True
        self._reset_stats()

    def step(self, setpoint: Setpoint, state: WheelState) -> Setpoint:
        """The smoothed setpoint for this period (the state one ``dt`` after the previous one).

        Parameters
        ----------
        setpoint : Setpoint
            The controller's output: ``steer`` (W,) rad, ``speed`` (W,) m/s.
        state : WheelState
            Measured state (not used; see the module docstring).

        Returns
        -------
        Setpoint
            ``steer`` and ``speed`` smoothed; ``icm`` per ``settings.icm``; ``mode`` and
            ``solve_ms`` of the controller; ``info`` the controller's plus ``"smoothing"``:
            ``{"result", "duration", "replan", "fallback", "hold", "clipped", "ms"}``
            (``duration``: s until the planned trajectory reaches the target; ``clipped``: the
            final clip changed the output, see :attr:`SmoothingStats.clipped`).
        """
        if not self._ready:
            raise RuntimeError("RuckigSmoother.step called before reset")
        t0 = time.perf_counter()
        w = self._w
        steer = _as_list(setpoint.steer, w, "setpoint.steer")
        speed = _as_list(setpoint.speed, w, "setpoint.speed")
        self._steps += 1
        replan = hold = False
        if all(map(math.isfinite, steer)) and all(map(math.isfinite, speed)):
            if self._was_holding:
                # Fresh history: the raw stream's rates across the hold mean nothing.
                self._raw_steer = [steer] * 3
                self._raw_speed = [speed] * 3
                self._was_holding = False
            last = self._raw_steer[2]
            self._grow_limits(
                max(abs(a - b) for a, b in zip(steer, last, strict=True)) / self._dt,
                max(map(abs, speed)),
            )
            if self.settings_.pass_within and setpoint.info.get(WITHIN_LIMITS, False):
                # Planned within the limits: passed on, or clipped to them exactly (jerk
                # included) where it misses by a little -- never handed over to Ruckig, whose
                # continuous-time restart from a passed stream broke the jerk bound.
                if self._within(steer, speed):
                    result = "passed"
                else:
                    prev = WheelState(
                        self._out_steer, self._out_rate, self._out_speed, self._out_dspeed
                    )
                    cs, cv = clip_setpoints(
                        self.platform, prev, steer, speed, steer_accel=self._out_accel
                    )
                    steer, speed = cs.tolist(), cv.tolist()
                    result = "clipped"
                self._pass(steer, speed)
                duration = 0.0
            else:
                result, duration, replan = self._advance(*self._targets(steer, speed))
                self._no_overshoot(speed)
            rs, rv = self._raw_steer, self._raw_speed
            self._raw_steer = [rs[1], rs[2], steer]
            self._raw_speed = [rv[1], rv[2], speed]
        else:
            hold = True
            self._holds += 1
            self._was_holding = True
            result, duration = self._hold_step()
        self._last_result = result
        clipped = self._clipped
        new_steer, new_speed = self._final_clip(np.array(self._p[:w]), np.array(self._v[w:]))
        clipped = self._clipped > clipped
        icm = np.asarray(setpoint.icm, dtype=float)
        if self.settings_.icm == "estimate":
            icm = _estimate_icm(self.platform, new_steer, new_speed, icm)
        info = dict(setpoint.info)
        ms = (time.perf_counter() - t0) * 1e3
        self._ms[(self._steps - 1) % STEP_MS_WINDOW] = ms
        self._ms_sum += ms
        self._ms_max = max(self._ms_max, ms)
        info["smoothing"] = {
            "result": result,
            "duration": duration,
            "replan": replan,
            "fallback": result == "fallback",
            "hold": hold,
            "clipped": clipped,
            "ms": ms,
        }
        return Setpoint(new_steer, new_speed, icm, setpoint.mode, setpoint.solve_ms, info)

    # ------------------------------------------------------------------ internals
    def _grow_limits(self, rate_scale: float, speed_scale: float) -> None:
        """Raise the working limits to the scale of the setpoints seen (never above the
        platform's): rate ``_SCALE_V`` times the largest steering rate (or speed) asked since
        ``reset``, acceleration ``_SCALE_T/dt`` times that, jerk ``_SCALE_T/dt`` times the
        acceleration.

        Ruckig fails (and our fallback misses by far) when its limits are many orders of
        magnitude beyond the motion it plans in one period: steering rate 1e3, acceleration
        1e6, jerk 1e9 gave 86 errors and 931 m/s wheel speeds for a 0.3 m/s command. The
        working limits stay at least 4× above what any stream within the platform's limits
        needs, so they change nothing where those bind; they only grow, so Ruckig's state
        stays within them.
        """
        grown = False
        for k, x in enumerate((rate_scale, speed_scale)):
            if math.isfinite(x) and x > self._scale[k]:
                self._scale[k] = x
                grown = True
        if not grown and self._limits_set:
            return
        self._limits_set = True
        w, dt = self._w, self._dt
        eff = []
        for (vl, al, jl), x in zip(self._limits, self._scale, strict=True):
            v = min(vl, max(_SCALE_V * x, _SCALE_FLOOR))
            a = min(al, _SCALE_T * v / dt)
            j = min(jl, _SCALE_T * a / dt)
            eff.append((v, a, j))
        (vs, as_, js), (vd, ad, jd) = eff
        self._vmax = [vs] * w + [vd] * w
        self._amax = [as_] * w + [ad] * w
        self._jmax = [js] * w + [jd] * w
        for g in self._groups:
            sl = g.dofs
            g.set_limits(self._vmax[sl], self._amax[sl], self._jmax[sl])
        self._hold.set_limits(self._vmax, self._amax, self._jmax)

    def _reset_stats(self) -> None:
        self._steps = self._replans = self._errors = 0
        self._unsync = self._fallbacks = self._holds = 0
        self._last_result = ""
        self._last_error = ""
        self._ms_sum = self._ms_max = 0.0
        self._clipped = self._passed = 0
        self._was_holding = False

    def _final_clip(self, steer: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The output through :func:`icmplan.limits.clip_setpoints` from the previous output
        (what the wheel modules, executing it exactly, measure); where that changes it, Ruckig
        continues from the clipped state."""
        w, dt = self._w, self._dt
        prev = WheelState(self._out_steer, self._out_rate, self._out_speed, np.zeros(w))
        cs, cv = clip_setpoints(self.platform, prev, steer, speed, RTOL)
        if not (np.array_equal(cs, steer) and np.array_equal(cv, speed)):
            self._clipped += 1
            rate = (cs - self._out_steer) / dt
            acc = np.clip((rate - self._out_rate) / dt, -self._amax[0], self._amax[0])
            dacc = (cv - self._out_speed) / dt
            p = cs.tolist() + self._p[w:]
            v = rate.tolist() + cv.tolist()
            a = [
                consistent_accel(rate[i], float(acc[i]), self._vmax[0], self._jmax[0])
                for i in range(w)
            ] + [
                consistent_accel(
                    cv[i], clip_abs(float(dacc[i]), self._amax[w]), self._vmax[w], self._jmax[w]
                )
                for i in range(w)
            ]
            self._set_state(p, v, a)
        rate = (cs - self._out_steer) / dt
        self._out_accel = (rate - self._out_rate) / dt
        self._out_dspeed = (cv - self._out_speed) / dt
        self._out_rate = rate
        self._out_steer, self._out_speed = cs, cv
        return cs.copy(), cv.copy()

    def _no_overshoot(self, speed: list[float]) -> None:
        """Keep each drive between its previous output and the controller's speed, as far
        as its jerk allows. Synchronised with a steering that is out of reach, a drive plan
        lasts longer than a period and, aiming at the target's rate at its end, passes the
        target on the way (hypothesis found 5.2 mm/s for 2.1 mm/s asked)."""
        w, dt = self._w, self._dt
        _, ad, jd = self._limits[1]
        changed = False
        for i in range(w):
            prev, target, v = float(self._out_speed[i]), speed[i], self._v[w + i]
            lo, hi = min(prev, target), max(prev, target)
            if lo <= v <= hi:
                continue
            a0 = float(self._out_dspeed[i])
            j_lo = prev + min(max(a0 - jd * dt, -ad), ad) * dt
            j_hi = prev + min(max(a0 + jd * dt, -ad), ad) * dt
            new = min(max(min(max(v, lo), hi), j_lo), j_hi)
            if new == v:
                continue
            vs, as_, js = self._vmax[w], self._amax[w], self._jmax[w]
            acc = consistent_accel(new, clip_abs((new - prev) / dt, as_), vs, js)
            self._v[w + i], self._a[w + i] = clip_abs(new, vs), acc
            changed = True
        if changed:
            self._set_state(self._p, self._v, self._a)

    def _within(self, steer: list[float], speed: list[float]) -> bool:
        """The setpoint's finite differences from the previous outputs -- steering rate,
        acceleration and jerk, drive acceleration and jerk, exactly as the wheel modules and
        the run file take them -- and its speeds (with the motor bound) within the
        platform's limits."""
        dt, tol = self._dt, 1.0 + RTOL
        (vs, as_, js), (vd, ad, jd) = self._limits
        s, v = np.asarray(steer), np.asarray(speed)
        rate = (s - self._out_steer) / dt
        acc = (rate - self._out_rate) / dt
        dv = (v - self._out_speed) / dt
        motor = np.abs(v + np.asarray(self._rr) * rate)
        return bool(
            np.all(np.abs(rate) <= vs * tol)
            and np.all(np.abs(acc) <= as_ * tol)
            and np.all(np.abs(acc - self._out_accel) <= js * dt * tol)
            and np.all(np.abs(v) <= vd * tol)
            and np.all(motor <= vd * tol)
            and np.all(np.abs(dv) <= ad * tol)
            and np.all(np.abs(dv - self._out_dspeed) <= jd * dt * tol)
        )

    def _pass(self, steer: list[float], speed: list[float]) -> None:
        """Ruckig's state at a setpoint passed on: the angle, and the rate and acceleration at
        this sample of the parabola through the last three outputs (for the speeds: the line
        through the last two), so that a plan from here continues a trajectory with
        continuous acceleration through the samples and its finite differences keep to the
        limits."""
        w, dt = self._w, self._dt
        self._passed += 1
        rate = (np.asarray(steer) - self._out_steer) / dt
        acc = (rate - self._out_rate) / dt
        dv = (np.asarray(speed) - self._out_speed) / dt
        vs, as_, js = self._vmax[0], self._amax[0], self._jmax[0]
        vd, ad, jd = self._vmax[w], self._amax[w], self._jmax[w]
        vel = [clip_abs(float(r + 0.5 * dt * a), vs) for r, a in zip(rate, acc, strict=True)]
        vel += [clip_abs(x, vd) for x in speed]
        accel = [consistent_accel(vel[i], clip_abs(float(acc[i]), as_), vs, js) for i in range(w)]
        accel += [
            consistent_accel(vel[w + i], clip_abs(float(dv[i]), ad), vd, jd) for i in range(w)
        ]
        self._set_state(list(steer) + self._p[w:], vel, accel)

    def _set_state(self, p: list[float], v: list[float], a: list[float]) -> None:
        self._p, self._v, self._a = p, v, a
        for g in self._groups:
            sl = g.dofs
            g.set_current(p[sl], v[sl], a[sl])

    def _targets(
        self, steer: list[float], speed: list[float]
    ) -> tuple[list[float], list[float], list[float]]:
        """Target position, velocity and acceleration of every DoF for the one-period plan."""
        w, dt = self._w, self._dt
        vs, as_, js = self._vmax[0], self._amax[0], self._jmax[0]
        vd, ad, jd = self._vmax[w], self._amax[w], self._jmax[w]
        sm3, sm2, s1 = self._raw_steer
        vm3, vm2, v1 = self._raw_speed
        cubic = self.settings_.estimate == "cubic"
        vs_in, as_in, vd_in, ad_in = vs * INSIDE, as_ * INSIDE, vd * INSIDE, ad * INSIDE
        tol = 1.0 + RTOL
        vstep, astep, jstep = vs * dt * tol, as_ * dt * dt * tol, js * dt**3 * tol
        dvstep, djstep = ad * dt * tol, jd * dt * dt * tol
        idt, idt2 = 1.0 / dt, 1.0 / (dt * dt)
        p_t = list(steer) + [0.0] * w
        v_t = [0.0] * (2 * w)
        a_t = [0.0] * (2 * w)
        for i in range(w):
            # Differences of the raw angles, newest first: d2 = s_k − s_{k−1}, ...
            d2 = steer[i] - s1[i]
            d1 = s1[i] - sm2[i]
            d0 = sm2[i] - sm3[i]
            ok = -vstep <= d2 <= vstep and -vstep <= d1 <= vstep and -astep <= d2 - d1 <= astep
            if ok and cubic:
                ok = (
                    -vstep <= d0 <= vstep
                    and -astep <= d1 - d0 <= astep
                    and -jstep <= d2 - 2.0 * d1 + d0 <= jstep
                )
            if not ok:
                # Faster than the limits. A step is not a rate (aiming to pass the new angle
                # at full rate would overshoot it, and under synchronisation a DoF that has
                # to wait would back up for a run-up): take only the rate the raw stream has
                # kept over the last two periods, 0 after a single step.
                rate = (d2 if abs(d2) < abs(d1) else d1) * idt if d1 * d2 > 0.0 else 0.0
                acc = 0.0
            elif cubic:  # derivatives at s_k of the cubic through the last four samples
                rate = (11.0 * d2 - 7.0 * d1 + 2.0 * d0) * idt / 6.0
                acc = (2.0 * d2 - 3.0 * d1 + d0) * idt2
            else:  # of the quadratic through the last three
                rate = (3.0 * d2 - d1) * 0.5 * idt
                acc = (d2 - d1) * idt2
            rate = vs_in if rate > vs_in else (-vs_in if rate < -vs_in else rate)
            room = vs - (rate if rate >= 0.0 else -rate)
            lim = math.sqrt(2.0 * js * room) * INSIDE if room > 0.0 else 0.0
            lim = as_in if lim > as_in else lim
            v_t[i] = rate
            a_t[i] = lim if acc > lim else (-lim if acc < -lim else acc)
        for i in range(w):
            e2 = speed[i] - v1[i]
            e1 = v1[i] - vm2[i]
            e0 = vm2[i] - vm3[i]
            ok = (
                -dvstep <= e2 <= dvstep and -dvstep <= e1 <= dvstep and -djstep <= e2 - e1 <= djstep
            )
            if ok and cubic:
                ok = -dvstep <= e0 <= dvstep and -djstep <= e1 - e0 <= djstep
            if not ok:  # as for the steering: only a rate of change that has lasted
                acc = (e2 if abs(e2) < abs(e1) else e1) * idt if e1 * e2 > 0.0 else 0.0
            elif cubic:
                acc = (11.0 * e2 - 7.0 * e1 + 2.0 * e0) * idt / 6.0
            else:
                acc = (3.0 * e2 - e1) * 0.5 * idt
            vel = speed[i]
            vel = vd_in if vel > vd_in else (-vd_in if vel < -vd_in else vel)
            rr = self._rr[i]
            if rr != 0.0:
                # The drive motor's bound with its compensation (SPEC §2), which Ruckig does
                # not know: at the steering rate now and at the target's, so the final clip
                # rarely has to act.
                motor = self._motor_max
                hi = min(motor - rr * self._v[i], motor - rr * v_t[i])
                lo = max(-motor - rr * self._v[i], -motor - rr * v_t[i])
                if lo <= hi:
                    vel = hi if vel > hi else (lo if vel < lo else vel)
            room = vd - (vel if vel >= 0.0 else -vel)
            lim = math.sqrt(2.0 * jd * room) * INSIDE if room > 0.0 else 0.0
            lim = ad_in if lim > ad_in else lim
            v_t[w + i] = vel
            a_t[w + i] = lim if acc > lim else (-lim if acc < -lim else acc)
        return p_t, v_t, a_t

    def _plan_all(
        self,
        p: list[float],
        v: list[float],
        a: list[float],
        horizon: float,
        sync: ruckig.Synchronization | None = None,
    ) -> tuple[str, float, State]:
        """Plan every group from the current state.

        Returns (result, longest duration, state one period ahead); raises RuckigFailure if
        any group fails. ``sync`` overrides the groups' synchronisation (the retry); its
        output is then checked on every DoF.
        """
        strict = sync is not None
        if len(self._groups) == 1:
            g = self._groups[0]
            result, duration = g.plan(p, v, a, horizon, sync)
            return result, duration, g.new_state(strict)
        result, duration = "", 0.0
        np_, nv, na = list(self._p), list(self._v), list(self._a)
        for g in self._groups:
            sl = g.dofs
            result, dur = g.plan(p[sl], v[sl], a[sl], horizon, sync)
            duration = max(duration, dur)
            np_[sl], nv[sl], na[sl] = g.new_state(strict)
        return result, duration, (np_, nv, na)

    def _cost(self, new: State, p_t: list[float], v_t: list[float]) -> float:
        """Distance of a planned state from the raw setpoint, in periods at full rate/accel."""
        w = self._w
        p, v, _ = new
        cs = 1.0 / (self._vmax[0] * self._dt)
        cd = 1.0 / (self._amax[w] * self._dt)
        c = 0.0
        for i in range(w):
            e = (p[i] - p_t[i]) * cs
            f = (v[w + i] - v_t[w + i]) * cd
            c += e * e + f * f
        return c

    def _advance(
        self, p_t: list[float], v_t: list[float], a_t: list[float]
    ) -> tuple[str, float, bool]:
        """One period towards the target; returns (result, duration, replan)."""
        dt = self._dt
        try:
            result, duration, new = self._plan_all(p_t, v_t, a_t, dt)
            replan = False
            if duration > dt * (1.0 + 1e-6) and self.settings_.rest_plan:
                # Out of reach: also try the raw angles at rest, keep the nearer next state.
                w = self._w
                rest_v = [0.0] * w + v_t[w:]
                r2, d2, new2 = self._plan_all(p_t, rest_v, [0.0] * (2 * w), dt)
                if self._cost(new2, p_t, v_t) < self._cost(new, p_t, v_t):
                    result, duration, new, replan = r2, d2, new2, True
                    self._replans += 1
            self._set_state(*new)
            return result, duration, replan
        except RuckigFailure as exc:
            self._errors += 1
            self._last_error = str(exc)
        # Retry unsynchronised: each DoF on its own is Ruckig's most robust case.
        try:
            result, duration, new = self._plan_all(p_t, v_t, a_t, dt, ruckig.Synchronization.No)
            self._set_state(*new)
            self._unsync += 1
            return result, duration, False
        except RuckigFailure as exc:
            self._errors += 1
            self._last_error = str(exc)
        self._fallback(p_t, v_t, position=True)
        return "fallback", dt, False

    def _hold_step(self) -> tuple[str, float]:
        """One period of decelerating every DoF to rest (non-finite setpoint)."""
        g = self._hold
        n = 2 * self._w
        g.set_current(self._p, self._v, self._a)
        try:
            result, duration = g.plan([0.0] * n, [0.0] * n, [0.0] * n, self._dt)
            self._set_state(*g.new_state())
            return result, duration
        except RuckigFailure as exc:
            self._errors += 1
            self._last_error = str(exc)
        self._fallback([0.0] * n, [0.0] * n, position=False)
        return "fallback", self._dt

    def _fallback(self, p_t: list[float], v_t: list[float], *, position: bool) -> None:
        w = self._w
        is_pos = np.zeros(2 * w, dtype=bool)
        is_pos[:w] = position
        p, v, a = jerk_limited_step(
            np.array(self._p),
            np.array(self._v),
            np.array(self._a),
            np.array(p_t),
            np.array(v_t),
            is_pos,
            np.array(self._vmax),
            np.array(self._amax),
            np.array(self._jmax),
            self._dt,
        )
        self._fallbacks += 1
        self._set_state(p.tolist(), v.tolist(), a.tolist())


def _as_list(x: Any, w: int, what: str) -> list[float]:
    a = np.asarray(x, dtype=float)
    if a.shape != (w,):
        raise ValueError(f"{what} must have shape ({w},), got {a.shape}")
    return a.tolist()


def _estimate_icm(
    platform: Platform, steer: np.ndarray, speed: np.ndarray, like: np.ndarray
) -> np.ndarray:
    """ICM of the smoothed wheels, with the sign of rho of the controller's ICM ``like``."""
    twist, _ = estimate_twist(platform, steer, speed)
    icm = np.asarray(twist_to_icm(twist, platform.d_max), dtype=float)
    if like.shape == (3,) and bool(np.all(np.isfinite(like))) and like[0] < 0.0:
        icm = flip_icm(icm)  # the same twist with the controller's sign of rho
    return icm
