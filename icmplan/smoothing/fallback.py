"""Braking-aware helpers and :func:`jerk_limited_step`, the smoother's own fallback step."""

from __future__ import annotations

import math

import numpy as np

from icmplan.smoothing.settings import INSIDE


def consistent_accel(v: float, a: float, vmax: float, jmax: float) -> float:
    """``a`` clipped so that braking it to zero at ``jmax`` keeps ``|v|`` within ``vmax``.

    Either way in time: Ruckig checks a target state backwards (how it was reached) and our
    invariant forwards (the state after it), so ``|a| ≤ sqrt(2·jmax·(vmax − |v|))``.
    """
    room = vmax - abs(v)
    lim = math.sqrt(2.0 * jmax * room) * INSIDE if room > 0.0 else 0.0
    return min(max(a, -lim), lim)


def clip_abs(x: float, lim: float) -> float:
    return min(max(x, -lim), lim)


# --------------------------------------------------------------------------- own fallback
def jerk_limited_step(
    p: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    target_p: np.ndarray,
    target_v: np.ndarray,
    position: np.ndarray,
    vmax: np.ndarray,
    amax: np.ndarray,
    jmax: np.ndarray,
    dt: float,
    n_candidates: int = 41,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One period of bounded jerk per DoF towards a target, within velocity/accel/jerk limits.

    The fallback when Ruckig fails. Each DoF picks the constant jerk, among ``n_candidates``
    values in ``[−jmax, jmax]``, closest to a braking-aware wish (position DoFs approach
    ``target_p`` at the largest speed from which they can still stop, plus ``target_v``;
    velocity DoFs approach ``target_v``) such that after the period ``|a| ≤ amax`` and the
    velocity reached when braking the acceleration to zero at ``jmax`` stays within ``vmax``,
    and ``|v| ≤ vmax`` within the period. Where none qualifies, it brakes the acceleration to
    zero at full jerk and holds it: from a state that satisfies the conditions (a *safe*
    state) that always stays within the limits, so safe states stay safe; from an unsafe one
    the least-violating candidate is taken. Never NaN for finite input; a non-finite target is
    treated as "stop" (target velocity 0, no position).

    Parameters
    ----------
    p, v, a : ndarray, shape (n,)
        Current position, velocity, acceleration per DoF.
    target_p, target_v : ndarray, shape (n,)
        Target position (used where ``position``) and velocity.
    position : ndarray of bool, shape (n,)
        True for DoFs that track ``target_p`` (steering); False for velocity DoFs (drive).
    vmax, amax, jmax : ndarray, shape (n,)
        Limits (> 0).
    dt : float
        Period, s.

    Returns
    -------
    (p, v, a) : ndarrays, shape (n,), the state one period later.
    """
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    a = np.asarray(a, dtype=float)
    ok_t = np.isfinite(target_p) & np.isfinite(target_v)
    tp = np.where(ok_t, target_p, p)
    tv = np.where(ok_t, np.clip(target_v, -vmax, vmax), 0.0)
    pos = np.asarray(position, dtype=bool) & ok_t

    # Wished velocity: for position DoFs the target's velocity plus an approach speed from
    # which a stop within the error is possible with margin: at amax/2 where the acceleration
    # limit binds (v = sqrt(amax·|e|)), on a jerk ramp where the jerk binds (a stop from v
    # on a triangular acceleration profile needs v^1.5/sqrt(jmax), so v = (jmax·e²)^(1/3),
    # halved), and linear near the target so that it does not chatter.
    e = tp - p
    ae = np.abs(e)
    approach = np.minimum.reduce(
        [np.sqrt(amax * ae), 0.5 * np.cbrt(jmax * ae * ae), ae / (4.0 * dt)]
    )
    v_wish = np.where(pos, np.clip(tv + np.sign(e) * approach, -vmax, vmax), tv)
    # Braking-aware acceleration wish towards v_wish, then the jerk that gets there.
    v_brake = v + a * np.abs(a) / (2.0 * jmax)
    ev = v_wish - v_brake
    a_wish = np.sign(ev) * np.minimum(amax, np.sqrt(2.0 * jmax * np.abs(ev)))
    j_wish = np.clip((a_wish - a) / dt, -jmax, jmax)

    frac = np.linspace(-1.0, 1.0, n_candidates)
    j = np.concatenate([j_wish[:, None], jmax[:, None] * frac[None, :]], axis=1)  # (n, m)
    a0, v0, p0 = a[:, None], v[:, None], p[:, None]
    vm, am, jm = vmax[:, None], amax[:, None], jmax[:, None]
    a1 = a0 + j * dt
    v1 = v0 + a0 * dt + 0.5 * j * dt * dt
    p1 = p0 + v0 * dt + 0.5 * a0 * dt * dt + j * dt**3 / 6.0
    # Velocity extremum inside the period, where the acceleration crosses zero.
    with np.errstate(divide="ignore", invalid="ignore"):
        tz = np.where(j != 0.0, -a0 / j, -1.0)
    inside = (tz > 0.0) & (tz < dt)
    v_ext = np.where(inside, v0 + a0 * tz + 0.5 * j * tz * tz, v1)
    excess = np.maximum.reduce(
        [
            np.abs(a1) - am,
            v1 + np.maximum(a1, 0.0) ** 2 / (2.0 * jm) - vm,
            -vm - (v1 - np.minimum(a1, 0.0) ** 2 / (2.0 * jm)),
            np.abs(v_ext) - vm,
            np.abs(v1) - vm,
        ]
    )
    tol = 1e-12 * (vm + am)
    feasible = excess <= tol
    dist = np.abs(j - j_wish[:, None])
    score = np.where(feasible, dist, np.inf)
    best = np.argmin(score, axis=1)
    none_ok = ~np.any(feasible, axis=1)
    best = np.where(none_ok, np.argmin(excess, axis=1), best)
    rows = np.arange(len(p))
    p_out, v_out, a_out = p1[rows, best], v1[rows, best], a1[rows, best]

    # Where no constant jerk qualifies (full braking for a whole period would overshoot the
    # acceleration bound the other way), brake the acceleration to zero at full jerk and hold
    # it there: the velocity then ends at v + a·|a|/(2·jmax), within vmax from a safe state.
    jb = -np.sign(a) * jmax
    tau = np.minimum(np.abs(a) / jmax, dt)
    rest = dt - tau
    a_b = a + jb * tau
    v_b = v + a * tau + 0.5 * jb * tau * tau
    p_b = p + v * tau + 0.5 * a * tau * tau + jb * tau**3 / 6.0
    p_b, v_b, a_b = p_b + v_b * rest + 0.5 * a_b * rest * rest, v_b + a_b * rest, a_b
    brake_ok = (np.abs(v_b) <= vmax * (1 + 1e-12)) & (np.abs(a_b) <= amax * (1 + 1e-12))
    use_brake = none_ok & brake_ok
    return (
        np.where(use_brake, p_b, p_out),
        np.where(use_brake, v_b, v_out),
        np.where(use_brake, a_b, a_out),
    )
