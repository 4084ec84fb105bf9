"""The final clip: wheel setpoints made to satisfy every actuator limit (SPEC §8).

One function, :func:`clip_setpoints`, owns the question "is this setpoint executable from the
measured state?". The MPC (optimiser step and PID fallback) and the smoother call it on their
way out, so whatever the platform geometry, what leaves them satisfies, per wheel, relative to
the measured state ``(s0, r0, v0)`` and with ``rate = (steer − s0)/dt``:

* steering rate ``|rate| ≤ steer_rate`` and acceleration ``|rate − r0| ≤ steer_accel·dt``;
* drive speed ``|speed| ≤ drive_speed`` and acceleration ``|speed − v0| ≤ drive_accel·dt``;
* the drive motor with its compensation (SPEC §2, :func:`icmplan.kinematics.drive_command`):
  ``|speed + R·(d/R − kappa)·rate| ≤ drive_speed``.

The last couples steering and drive: a wheel turning fast cannot also drive at full speed. The
speeds that satisfy both drive bounds form an interval that moves with the steering rate, so the
rate is clipped first to the rates for which that interval is not empty, and the speed then to
the interval. (Clipping the speed to the motor bound after its acceleration clip, as the MPC's
fallback once did, can jump the speed by far more than ``drive_accel·dt``.) From a measured
state that satisfies the limits (what a wheel module that executed the last setpoint is in) the
result satisfies every bound; from one that does not, magnitudes win over accelerations (the
rate and speed are brought within their bounds, by more than one acceleration step if need be).

Only numpy and the platform are used: this is the bottom layer, below every controller.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from icmplan.platform import Platform
from icmplan.state import WheelState

__all__ = ["clip_setpoints", "limit_excess"]


def _window(x0: np.ndarray, step: float, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """``[x0 − step, x0 + step] ∩ [−bound, bound]``; where empty, the nearest end of the bound."""
    lo = np.clip(x0 - step, -bound, bound)
    hi = np.clip(x0 + step, -bound, bound)
    return lo, hi


def _accel_window(
    x0: np.ndarray, a0: Any, dt: float, accel: float, jerk: float, bound: float
) -> tuple[np.ndarray, np.ndarray]:
    """Values reachable in one period from ``x0``: acceleration within ``±accel`` and, where
    ``a0`` (the current acceleration) is given, within ``a0 ± jerk·dt`` (the acceleration's
    window wins where the two miss) and no further toward ``±bound`` than leaves room to
    bring the acceleration to zero at the jerk limit before passing it (the jerk window wins
    where that misses: a state without that room already); then within ``±bound``."""
    if a0 is None:
        return _window(x0, accel * dt, bound)
    a0 = np.asarray(a0, dtype=float)
    a_lo = np.clip(a0 - jerk * dt, -accel, accel)
    a_hi = np.clip(a0 + jerk * dt, -accel, accel)

    # Room to brake: from x1 = x0 + a·dt the acceleration falls by at most jerk·dt a step, so
    # x overshoots to x1 + dt·sum_k (a - k·jerk·dt) <= x1 + a²/(2·jerk) - a·dt/2 + jerk·dt²/8,
    # which must stay within the bound (else no later setpoint is within every limit).
    def room(gap: np.ndarray) -> np.ndarray:
        g = np.maximum(gap - jerk * dt * dt / 8.0, 0.0)
        return jerk * (-dt / 2.0 + np.sqrt(dt * dt / 4.0 + 2.0 * g / jerk))

    a_hi = np.maximum(np.minimum(a_hi, room(bound - x0)), a_lo)
    a_lo = np.minimum(np.maximum(a_lo, -room(bound + x0)), a_hi)
    return np.clip(x0 + a_lo * dt, -bound, bound), np.clip(x0 + a_hi * dt, -bound, bound)


def clip_setpoints(
    platform: Platform,
    state: WheelState,
    steer: Any,
    speed: Any,
    rtol: float = 0.0,
    *,
    steer_accel: Any = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Setpoints nearest the candidate that satisfy every limit from the measured ``state``.

    Parameters
    ----------
    platform : Platform
        Limits, wheel radii and compensation factors, control period ``dt``.
    state : WheelState
        Measured steering angles (rad), rates (rad/s) and drive speeds (m/s), each (W,).
    steer : array_like, shape (W,)
        Candidate steering-angle setpoints, rad, continuous. A non-finite entry is taken as
        "hold the angle" (rate 0, as far as the acceleration allows).
    speed : array_like, shape (W,)
        Candidate drive-speed setpoints at the contact point, m/s. A non-finite entry is
        taken as 0 (brake).
    rtol : float
        Every bound is widened by this relative amount (default 0: exact). A stream planned
        at a limit lands a few ulps either side of it; ``rtol = 1e-9`` lets it pass unchanged.
    steer_accel : array_like, shape (W,), optional
        The wheels' current steering accelerations, rad/s². When given, the jerk limits hold
        too: the steering acceleration stays within ``steer_accel ± steer_jerk·dt`` and the
        drive acceleration within ``state.speed_rate ± drive_jerk·dt`` (where that misses the
        acceleration limit, the acceleration limit wins; where it leaves no setpoint within the
        motor bound, the jerk bound gives way for that wheel).

    Returns
    -------
    steer, speed : ndarray, shape (W,)
        Always finite for a finite state. Equal to the candidate where it was within limits.
    """
    lim = platform.limits
    dt = platform.dt
    f = 1.0 + rtol
    s0 = np.asarray(state.steer, dtype=float)
    r0 = np.asarray(state.steer_rate, dtype=float)
    v0 = np.asarray(state.speed, dtype=float)
    s = np.asarray(steer, dtype=float)
    v = np.asarray(speed, dtype=float)
    rate = (s - s0) / dt
    rate = np.where(np.isfinite(rate), rate, 0.0)
    v = np.where(np.isfinite(v), v, 0.0)

    vmax = lim.drive_speed * f
    rr = platform.radii * platform.comp_factors  # m per steering rad, contact-point equivalent

    def clip(jerky: bool) -> tuple[np.ndarray, np.ndarray]:
        r_lo, r_hi = _accel_window(
            r0,
            steer_accel if jerky else None,
            dt,
            lim.steer_accel * f,
            lim.steer_jerk * f,
            lim.steer_rate * f,
        )
        v_lo, v_hi = _accel_window(
            v0,
            state.speed_rate if jerky else None,
            dt,
            lim.drive_accel * f,
            lim.drive_jerk * f,
            lim.drive_speed * f,
        )
        # The rates c for which some speed in [v_lo, v_hi] keeps |v + rr·c| ≤ vmax:
        # rr·c ∈ [−vmax − v_hi, vmax − v_lo].
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (-vmax - v_hi) / rr
            b = (vmax - v_lo) / rr
        c_lo = np.where(rr > 0.0, a, np.where(rr < 0.0, b, -np.inf))
        c_hi = np.where(rr > 0.0, b, np.where(rr < 0.0, a, np.inf))
        # Intersect with the rate window; where they miss (an infeasible state), the window's
        # end nearest the coupled interval.
        lo = np.clip(c_lo, r_lo, r_hi)
        hi = np.clip(c_hi, r_lo, r_hi)
        r = np.clip(rate, lo, hi)
        comp = rr * r
        sv_lo = np.clip(-vmax - comp, v_lo, v_hi)
        sv_hi = np.clip(vmax - comp, v_lo, v_hi)
        return r, np.clip(v, sv_lo, sv_hi)

    new_rate, new_speed = clip(steer_accel is not None)
    if steer_accel is not None:
        # Where the jerk windows leave no rate and speed within the motor bound (a wheel
        # that must brake its steering faster than the jerk allows), the hard limits win.
        over = np.abs(new_speed + rr * new_rate) > vmax * (1.0 + 1e-12)
        if np.any(over):
            r2, v2 = clip(False)
            new_rate, new_speed = np.where(over, r2, new_rate), np.where(over, v2, new_speed)
    new_steer = np.where(new_rate == (s - s0) / dt, s, s0 + new_rate * dt)
    return new_steer, new_speed


def limit_excess(platform: Platform, state: WheelState, steer: Any, speed: Any) -> dict[str, float]:
    """Largest relative excess of each limit by a setpoint from ``state`` (0: within).

    Keys ``steer_rate``, ``steer_accel``, ``drive_speed``, ``drive_accel``, ``drive_motor``;
    each value is ``max(0, |x|/bound − 1)`` over the wheels. For tests and diagnostics.
    """
    lim = platform.limits
    dt = platform.dt
    rate = (np.asarray(steer, float) - state.steer) / dt
    acc = (rate - state.steer_rate) / dt
    v = np.asarray(speed, float)
    dacc = (v - state.speed) / dt
    motor = v + platform.radii * platform.comp_factors * rate
    out = {}
    for key, x, bound in (
        ("steer_rate", rate, lim.steer_rate),
        ("steer_accel", acc, lim.steer_accel),
        ("drive_speed", v, lim.drive_speed),
        ("drive_accel", dacc, lim.drive_accel),
        ("drive_motor", motor, lim.drive_speed),
    ):
        m = float(np.max(np.abs(x))) if np.size(x) else 0.0
        out[key] = max(0.0, m / bound - 1.0) if np.isfinite(m) else float("inf")
    return out
