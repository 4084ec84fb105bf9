"""The one interface every controller implements, and the values that cross it.

A controller turns the current command and the measured wheel state into wheel setpoints, once
per control period. The simulator calls ``reset`` once and ``step`` every period; it never knows
which controller it runs, and a controller never reads files.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from icmplan.platform import Platform

__all__ = ["Controller", "Mode", "Setpoint", "WheelState"]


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
        Free-form diagnostics (solver status, iterations, ...), not stored in the run file.
    """

    steer: np.ndarray
    speed: np.ndarray
    icm: np.ndarray
    mode: Mode = Mode.OTHER
    solve_ms: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """What ``simulate()`` runs.

    Attributes
    ----------
    name : str
        ``"raw"``, ``"cartesian"``, ``"spherical"``, ``"pid"``, ``"mpc"``, ...
    preview_steps : int
        How many future commands ``step`` wants in ``preview`` (0: none).
    """

    name: str
    preview_steps: int

    def reset(self, state: WheelState) -> None:
        """Forget the past; the platform stands in ``state``."""
        ...

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        """Setpoints for the period starting at ``t``.

        Parameters
        ----------
        t : float, s
        command : ndarray, shape (3,)
            Commanded twist ``(vx, vy, omega)``, already clamped to the command limits and finite.
        state : WheelState
            Measured wheel state now.
        preview : ndarray, shape (preview_steps, 3), optional
            Commands at ``t + dt·k`` for k = 0..preview_steps−1 (the first row equals ``command``),
            where the scenario knows the future; otherwise ``command`` repeated.
        """
        ...

    def settings(self) -> dict[str, Any]:
        """The controller's settings, JSON-serialisable (for the run file's ``meta``)."""
        ...
