"""The non-optimising baselines the paper compares against (paper §V-B, Figs. 10–11).

* :class:`RawController` (``"raw"``): the command mapped straight to wheel setpoints by
  superposition (the paper's ref. [9]). Steering jumps whenever the ratio of the command's
  components jumps, e.g. when translation or rotation passes through zero.
* :class:`CartesianController` (``"cartesian"``): a first-order low-pass of the command twist,
  then the same mapping. Smooths the magnitudes, not the ratios that set the steering angles.
* :class:`SphericalController` (``"spherical"``): the same low-pass applied to the spherical ICM
  ``(rho, phi, theta)`` of the command (phi's wrap-around handled, undefined angles held), so
  the ratios change continuously: the paper's point.

Every controller here maps its output ICM to wheel setpoints with
:func:`~icmplan.kinematics.wheel_setpoints` against the measured steering angles, so a wheel
never turns by more than pi/2 for a direction it can reach by reversing its drive.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from icmplan.errors import InputError
from icmplan.kinematics import (
    estimate_twist,
    twist_to_icm,
    wheel_direction,
    wheel_setpoints,
    wrap_angle,
)
from icmplan.platform import Platform
from icmplan.state import Mode, Setpoint, WheelState

__all__ = [
    "ICM_SPEED_EPS",
    "CartesianController",
    "FilterSettings",
    "RawController",
    "SphericalController",
    "icm_from_state",
    "wrap_angle",
]

#: Below this speed, m/s, a command's spherical angles are undefined: rho below it is a
#: standstill (phi and theta undefined), a translation below it is a pure rotation (phi
#: undefined). Held, never followed.
ICM_SPEED_EPS = 1e-6


def setpoint_from_icm(
    platform: Platform, icm: np.ndarray, state: WheelState, mode: Mode = Mode.OTHER, **info: Any
) -> Setpoint:
    """Wheel setpoints of ``icm`` (branch chosen against ``state.steer``) as a Setpoint."""
    icm = np.asarray(icm, dtype=float).reshape(3)
    steer, speed = wheel_setpoints(platform, icm, state.steer)
    return Setpoint(np.asarray(steer), np.asarray(speed), icm.copy(), mode, 0.0, dict(info))


def icm_from_state(platform: Platform, state: WheelState) -> np.ndarray:
    """The spherical ICM the wheels are set to, shape (3,): ``(rho, phi, theta)``.

    Moving: the ICM of the least-squares twist of the measured wheel motion. At rest: rho = 0,
    and (phi, theta) is the direction of motion the steering angles allow: the unit scaled twist
    that best satisfies every wheel's no-side-slip constraint
    (:func:`~icmplan.kinematics.wheel_direction`, signed so the wheels roll forward). Seeds
    filter states so that a controller starting from steered wheels does not first steer them
    back to 0.
    """
    twist, _ = estimate_twist(platform, state.steer, state.speed)
    icm = np.asarray(twist_to_icm(twist, platform.d_max), dtype=float)
    if icm[0] > ICM_SPEED_EPS:
        return icm
    u, _ = wheel_direction(platform, state.steer)
    direction = np.asarray(twist_to_icm(u, 1.0), dtype=float)
    return np.array([0.0, direction[1], direction[2]])


@dataclass(frozen=True)
class FilterSettings:
    """Settings of the low-pass baselines.

    Attributes
    ----------
    tau : float
        Time constant of the first-order low-pass, s (default 1.0). Discretised exactly for a
        command held over each period: ``y += (1 − exp(−dt/tau))·(u − y)``. The paper does not
        state its filter constant; 1.0 s is the value that reproduces its Fig. 10 headline
        (peak steering rate of the spherical filter far below the raw command's) on the
        Care-O-bot 3 at 50 Hz. The measured ratios are in ``notes/baselines.md``.
    hold_speed : float
        spherical only: at or below this command speed, m/s, the command's angles are held
        rather than followed (theta below it in rho, phi below it in translation). Default
        1e-6: where they are undefined, as in the paper, whose filter therefore follows the
        angles of any small noise around a zero command (wheels chatter); 0.01 stops that.
    """

    tau: float = 1.0
    hold_speed: float = ICM_SPEED_EPS

    def __post_init__(self) -> None:
        if isinstance(self.tau, bool) or not isinstance(self.tau, int | float):
            raise InputError(f"controller settings: 'tau' must be a number, got {self.tau!r}")
        if not math.isfinite(self.tau) or self.tau <= 0.0:
            raise InputError(f"controller settings: 'tau' must be positive, got {self.tau!r}")
        object.__setattr__(self, "tau", float(self.tau))
        h = self.hold_speed
        if isinstance(h, bool) or not isinstance(h, int | float) or not 0.0 <= h < math.inf:
            raise InputError(f"controller settings: 'hold_speed' must be ≥ 0, got {h!r}")
        object.__setattr__(self, "hold_speed", float(h))

    def alpha(self, dt: float) -> float:
        """Filter gain per period ``dt``."""
        return 1.0 - math.exp(-dt / self.tau)


class RawController:
    """The command mapped straight to wheel setpoints (superposition, paper ref. [9]).

    No state; mode OTHER.
    """

    name = "raw"
    preview_steps = 0

    def __init__(self, platform: Platform) -> None:
        self.platform = platform

    def reset(self, state: WheelState) -> None:
        pass

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        icm = np.asarray(twist_to_icm(np.asarray(command, dtype=float), self.platform.d_max))
        return setpoint_from_icm(self.platform, icm, state)

    def settings(self) -> dict[str, Any]:
        return {}

    def __repr__(self) -> str:
        return f"RawController(platform={self.platform.name!r})"


class CartesianController:
    """First-order low-pass of the command twist ``(vx, vy, omega)``, then wheel setpoints.

    The filter starts from the twist the wheels are moving with at ``reset`` (zero at rest).
    """

    name = "cartesian"
    preview_steps = 0

    def __init__(self, platform: Platform, settings: FilterSettings | None = None) -> None:
        self.platform = platform
        self.config = settings or FilterSettings()
        self._alpha = self.config.alpha(platform.dt)
        self._twist = np.zeros(3)

    def reset(self, state: WheelState) -> None:
        twist, _ = estimate_twist(self.platform, state.steer, state.speed)
        self._twist = np.asarray(twist, dtype=float).copy()

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        self._twist = self._twist + self._alpha * (np.asarray(command, dtype=float) - self._twist)
        icm = np.asarray(twist_to_icm(self._twist, self.platform.d_max))
        return setpoint_from_icm(self.platform, icm, state)

    def settings(self) -> dict[str, Any]:
        return asdict(self.config)

    def __repr__(self) -> str:
        return f"CartesianController(platform={self.platform.name!r}, tau={self.config.tau:g})"


def command_icm(
    command: np.ndarray, d_max: float, hold_speed: float = ICM_SPEED_EPS
) -> tuple[np.ndarray, bool, bool]:
    """Spherical ICM of a command and which of its angles are to be followed.

    Returns ``(icm, phi_defined, theta_defined)``: theta is undefined at standstill (rho at or
    below ``hold_speed``, m/s), phi also at pure rotation (translation at or below it).
    """
    c = np.asarray(command, dtype=float)
    icm = np.asarray(twist_to_icm(c, d_max), dtype=float)
    eps = max(hold_speed, ICM_SPEED_EPS)
    theta_defined = bool(icm[0] > eps)
    phi_defined = bool(math.hypot(c[0], c[1]) > eps)
    return icm, phi_defined, theta_defined


class SphericalController:
    """First-order low-pass of the command's spherical ICM ``(rho, phi, theta)``.

    phi is filtered on the wrapped error, so a command crossing ±pi goes the short way. An
    undefined command angle is held: at a standstill command the filtered phi and theta are kept
    and rho decays; at a pure-rotation command phi is kept. The filter starts from the ICM the
    wheels are set to at ``reset`` (:func:`icm_from_state`).
    """

    name = "spherical"
    preview_steps = 0

    def __init__(self, platform: Platform, settings: FilterSettings | None = None) -> None:
        self.platform = platform
        self.config = settings or FilterSettings()
        self._alpha = self.config.alpha(platform.dt)
        self._icm = np.zeros(3)  # phi continuous (not wrapped)

    def reset(self, state: WheelState) -> None:
        self._icm = icm_from_state(self.platform, state)

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        target, phi_ok, theta_ok = command_icm(command, self.platform.d_max, self.config.hold_speed)
        a = self._alpha
        rho, phi, theta = self._icm
        rho += a * (target[0] - rho)
        if theta_ok:
            theta += a * (target[2] - theta)
        if phi_ok:
            phi += a * wrap_angle(target[1] - phi)
        self._icm = np.array([rho, phi, theta])
        out = np.array([rho, wrap_angle(phi), theta])
        return setpoint_from_icm(self.platform, out, state)

    def settings(self) -> dict[str, Any]:
        return asdict(self.config)

    def __repr__(self) -> str:
        return f"SphericalController(platform={self.platform.name!r}, tau={self.config.tau:g})"
