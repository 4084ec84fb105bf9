"""The one interface every controller implements.

A controller turns the current command and the measured wheel state into wheel setpoints, once
per control period. The simulator calls ``reset`` once and ``step`` every period; it never knows
which controller it runs, and a controller never reads files. The values that cross the
interface (:class:`~icmplan.state.WheelState`, :class:`~icmplan.state.Setpoint`,
:class:`~icmplan.state.Mode`) live one layer down, in :mod:`icmplan.state`.
"""

from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import numpy as np

from icmplan.errors import InputError
from icmplan.state import Mode, Setpoint, WheelState

__all__ = ["Controller", "Mode", "Setpoint", "WheelState", "setting_number"]


def setting_number(
    where: str,
    value: Any,
    *,
    positive: bool = False,
    allow_none: bool = False,
    maximum: float | None = None,
) -> Any:
    """A controller setting ``where`` checked to be a finite number ≥ 0 (> 0 if ``positive``,
    ≤ ``maximum`` if given), as a float (None passes with ``allow_none``); otherwise a one-line
    :class:`~icmplan.errors.InputError` naming the setting. The settings dataclasses call it in
    ``__post_init__``."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"controller settings: '{where}' must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0.0 or (positive and v == 0.0):
        kind = "positive" if positive else "non-negative"
        raise InputError(f"controller settings: '{where}' must be {kind} and finite, got {value!r}")
    if maximum is not None and v > maximum:
        raise InputError(
            f"controller settings: '{where}' must be at most {maximum:g}, got {value!r}"
        )
    return v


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
