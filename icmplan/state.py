"""The values that cross the controller interface: the wheel state in, the setpoint out.

The bottom layer beside :mod:`icmplan.platform`: the optimiser, the smoother, the simulator
and every controller use these types, so they live below all of them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from icmplan.platform import Platform

__all__ = ["WITHIN_LIMITS", "Mode", "Setpoint", "WheelState"]

#: ``Setpoint.info`` key: True when the controller planned the setpoint from the measured state
#: within every limit the smoother knows, jerk included (the MPC with its jerk rows); the
#: smoother then passes it on unchanged if its finite differences check out.
WITHIN_LIMITS = "within_limits"


class Mode(enum.IntEnum):
    """Which path produced a step's setpoints (run-file key ``mode``, SPEC §7)."""

    OPTIMISER = 0
    FALLBACK = 1
    OTHER = 2


@dataclass(frozen=True)
class WheelState:
    """Measured state of the wheel modules at the start of a control step.

    Attributes
    ----------
    steer : ndarray, shape (W,)
        Steering angles, rad, continuous (not wrapped).
    steer_rate : ndarray, shape (W,)
        Steering rates, rad/s.
    speed : ndarray, shape (W,)
        Drive speeds at the contact point, m/s.
    speed_rate : ndarray, shape (W,)
        Drive accelerations, m/s².
    """

    steer: np.ndarray
    steer_rate: np.ndarray
    speed: np.ndarray
    speed_rate: np.ndarray

    @classmethod
    def at_rest(cls, platform: Platform, steer: Any = None) -> WheelState:
        """Standing still; every wheel at ``steer`` (default 0: rolling along +x)."""
        w = platform.n_wheels
        s = np.zeros(w) if steer is None else np.broadcast_to(np.asarray(steer, float), (w,))
        z = np.zeros(w)
        return cls(s.copy(), z, z.copy(), z.copy())


@dataclass(frozen=True)
class Setpoint:
    """A controller's output for one control step.

    Attributes
    ----------
    steer : ndarray, shape (W,)
        Steering-angle setpoints, rad, continuous (not wrapped).
    speed : ndarray, shape (W,)
        Drive-speed setpoints at the contact point, m/s.
    icm : ndarray, shape (3,)
        Spherical ICM ``(rho, phi, theta)`` of the output motion (rho may be signed).
    mode : Mode
    solve_ms : float
        Compute time of this step, ms (the simulator measures it if the controller leaves 0).
    info : dict
        Free-form diagnostics (solver status, iterations, ...), not stored in the run file;
        :data:`WITHIN_LIMITS` is the one key another module reads.
    """

    steer: np.ndarray
    speed: np.ndarray
    icm: np.ndarray
    mode: Mode = Mode.OTHER
    solve_ms: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
