"""One-dimensional rest-to-rest profiles: the continuous bang-bang time and its discrete
counterpart on the output grid (rates held over each period, accelerations as finite
differences), used by the baseline and for the planner's bounds."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["bang_bang_steps", "bang_bang_time", "max_profile", "ramp"]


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


def ramp(distance: float, speed: float, accel: float, dt: float, n: int | None = None) -> Any:
    """Rates of a rest-to-rest move of ``distance`` (signed) on ``n`` nodes (default: fewest)."""
    if n is None:
        n = bang_bang_steps(distance, speed, accel, dt)
    if n == 0:
        return np.zeros(0)
    prof = max_profile(n, speed, accel, dt)
    return prof * (distance / (dt * float(np.sum(prof))))
