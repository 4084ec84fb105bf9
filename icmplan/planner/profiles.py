"""One-dimensional rest-to-rest profiles: the continuous bang-bang time and its discrete
counterpart on the output grid (rates held over each period, accelerations as finite
differences), jerk-limited by a moving average, used by the baseline and for the planner's
bounds."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "bang_bang_steps",
    "bang_bang_time",
    "jerk_limited",
    "max_profile",
    "ramp",
    "rest_to_rest_jerk",
]


def bang_bang_time(distance: float, speed: float, accel: float) -> float:
    """Least time to move ``distance`` from rest to rest with |velocity| ≤ ``speed`` and
    |acceleration| ≤ ``accel`` (continuous time): ``d/v + v/a`` if the speed limit is reached
    (``d ≥ v²/a``), else the triangular ``2·sqrt(d/a)``. s."""
    d = abs(float(distance))
    if d >= speed * speed / accel:
        return d / speed + speed / accel
    return 2.0 * math.sqrt(d / accel)


def max_profile(n: int, speed: float, accel: float, dt: float) -> np.ndarray:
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
    while dt * float(np.sum(max_profile(n, speed, accel, dt))) < d:
        n += 1
    while n > 2 and dt * float(np.sum(max_profile(n - 1, speed, accel, dt))) >= d:
        n -= 1
    return n


def ramp(
    distance: float,
    speed: float,
    accel: float,
    dt: float,
    n: int | None = None,
    *,
    jerk: float | None = None,
) -> Any:
    """Rates of a rest-to-rest move of ``distance`` (signed) on ``n`` nodes (default: fewest);
    with ``jerk``, that profile averaged over a window of ``m`` nodes (:func:`jerk_limited`):
    ``n + m − 1`` nodes."""
    if n is None:
        n = bang_bang_steps(distance, speed, accel, dt)
    if n == 0:
        return np.zeros(0)
    prof = max_profile(n, speed, accel, dt)
    rates = prof * (distance / (dt * float(np.sum(prof))))
    return rates if jerk is None else jerk_limited(rates, jerk, dt)


def jerk_limited(rates: np.ndarray, jerk: float, dt: float) -> np.ndarray:
    """Rest-to-rest ``rates`` (rest before the first and at the last node) averaged over the
    fewest ``m`` nodes that keep the jerk (second difference of the rates over ``dt²``, from
    and to rest at zero acceleration) within ``jerk``: the same distance, no higher rate or
    acceleration, ``m − 1`` nodes longer. A trapezoid of accelerations averaged over
    ``accel/jerk`` is the continuous jerk-limited profile (an S-curve); on the grid the
    window is rounded up to whole periods."""
    r = np.asarray(rates, float)
    if r.size == 0:
        return r
    acc_max = float(np.abs(np.diff(np.concatenate([[0.0], r]))).max()) / dt
    m = 1  # a profile within the jerk already is returned as it is
    while True:
        out = np.convolve(r, np.full(m, 1.0 / m)) if m > 1 else r
        if float(np.abs(rest_to_rest_jerk(out, dt)).max()) <= jerk * (1 - 1e-9):
            return out
        # the window of a ramp of the acceleration at the jerk limit, then one more a time
        m = max(m + 1, math.ceil(acc_max / (jerk * dt) - 1e-9))


def rest_to_rest_jerk(rates: np.ndarray, dt: float) -> np.ndarray:
    """Jerk of ``rates`` (rows in time, any columns) as finite differences, from rest (zero
    rate and acceleration before the first row) and back to rest (zero acceleration after
    the last): second differences over ``dt²``, one row more than ``rates``."""
    r = np.asarray(rates, float)
    zero = np.zeros((1, *r.shape[1:]))
    acc = np.diff(np.concatenate([zero, r]), axis=0) / dt
    return np.diff(np.concatenate([zero, acc, zero]), axis=0) / dt
