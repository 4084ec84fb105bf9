"""Limit checks: the one test of "is this over its limit", shared by the run file's metrics, the
MPC's check of its solution and the planner's independent check.

A value violates a limit when its magnitude exceeds the limit by more than a relative tolerance,
``|x| > limit·(1 + rtol)``; the tolerance is the caller's (:data:`VIOLATION_RTOL` for what the
run file counts, SPEC §7; a solver's own tolerance for an optimiser's output). Clipping to
limits is not here: it changes values, this only looks at them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["VIOLATION_RTOL", "motor_speed", "over_limit"]

#: A setpoint violates its limit when it exceeds it by more than this, relative (SPEC §7).
VIOLATION_RTOL = 1e-6


def over_limit(values: Any, limit: float, rtol: float = VIOLATION_RTOL) -> np.ndarray:
    """Where a row holds a value whose magnitude exceeds ``limit·(1 + rtol)``.

    Parameters
    ----------
    values : array_like, shape (..., W)
        E.g. one row per control step, one column per wheel.
    limit : float
        The bound on ``|values|``, in their unit.
    rtol : float
        Relative tolerance (default :data:`VIOLATION_RTOL`).

    Returns
    -------
    ndarray of bool, shape (...)
        True for a row with at least one value over the limit (0-d for a 1-D ``values``). A NaN
        is never over the limit: test finiteness separately where it matters.
    """
    a = np.abs(np.asarray(values, dtype=float))
    return np.any(a > limit * (1.0 + rtol), axis=-1)


def motor_speed(radii: Any, comp_factors: Any, speed: Any, steer_rate: Any) -> np.ndarray:
    """Speed the drive motor must turn at, expressed at the wheel's rim, m/s (SPEC §2).

    ``speed + R·(d/R − kappa)·steer_rate``: the wheel speed plus the compensation of the
    steering rate (:func:`icmplan.kinematics.drive_command` times the radius); this, not the
    wheel speed alone, is what ``drive_speed`` bounds for the motor.

    Parameters
    ----------
    radii, comp_factors : array_like, shape (W,)
        ``Platform.radii`` (m) and ``Platform.comp_factors``.
    speed, steer_rate : array_like, shape (..., W)
        m/s and rad/s.
    """
    r = np.asarray(radii, dtype=float)
    return np.asarray(speed, dtype=float) + r * np.asarray(comp_factors) * np.asarray(steer_rate)
