"""The paper's controller: independent PID control of rho, phi and theta (paper §IV-C, Fig. 6).

The platform module converts the command into its spherical ICM and controls each coordinate
independently; the output ICM integrates the PID action, and the wheel setpoints follow from the
output ICM (:func:`~icmplan.kinematics.wheel_setpoints`). Since any continuous path of the
spherical ICM is a path in the nullspace of the wheel constraints, the wheels always agree.

Per coordinate ``u`` (the output) with reference ``r`` (the command's coordinate) and error
``e = r − u`` (phi: wrapped to (−pi, pi], so it goes the short way), the PID acts on the output
rate ``a = du/dt`` (ISA form: set-point weight ``b`` on P, derivative on the output, so
``kd·d/dt(−u) = −kd·a``)::

    a = (kp·(b·r − u) + ki·∫e dt) / (1 + kd),

which is integrated in its differentiated, wrap-free form (only differences of angles appear)::

    (1 + kd)·da/dt = ki·e + kp·(b·dr/dt − a),     du/dt = a.

With ``b = 0`` (default) and ``kp² = 4·ki`` (default) a step of the reference gives the
critically damped response ``U/R = ki / (s² + kp·s + ki)``: no overshoot (no wheel turns past
its target) and no jump of the ICM rate at the step (no steering-acceleration spike). The rate
``a`` is the integrator; clamping it to ``rate_limit`` is the anti-windup. rho is kept ≥ 0 and
theta within [−pi/2, pi/2] (the rate is zeroed where a bound holds). Undefined command angles
are held: at a standstill command the reference of phi and theta is the current output (rho
decays to 0), at a pure-rotation command that of phi; "standstill" and "pure rotation" mean
below ``PIDSettings.hold_speed`` (1 cm/s), so noise around a zero command does not steer.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from icmplan.controllers.base import setting_number
from icmplan.controllers.baselines import command_icm, icm_from_state, setpoint_from_icm
from icmplan.errors import InputError
from icmplan.kinematics import canonical_icm, wrap_angle
from icmplan.platform import Platform
from icmplan.state import Mode, Setpoint, WheelState

__all__ = ["PIDController", "PIDGains", "PIDSettings"]


@dataclass(frozen=True)
class PIDGains:
    """Gains of one ICM coordinate.

    Attributes
    ----------
    kp : float
        Proportional gain, 1/s.
    ki : float
        Integral gain, 1/s².
    kd : float
        Derivative gain (on the output), dimensionless: divides the action by ``1 + kd``.
    b : float
        Set-point weight of the proportional term, 0..1 (0: the reference enters through the
        integral only; no rate jump at a reference step).
    rate_limit : float or None
        Largest |du/dt| (rho: m/s²; phi, theta: rad/s); None = unbounded. The anti-windup.
    """

    kp: float
    ki: float
    kd: float = 0.0
    b: float = 0.0
    rate_limit: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "kp", setting_number("kp", self.kp))
        object.__setattr__(self, "ki", setting_number("ki", self.ki))
        object.__setattr__(self, "kd", setting_number("kd", self.kd))
        object.__setattr__(self, "b", setting_number("b", self.b))
        object.__setattr__(
            self,
            "rate_limit",
            setting_number("rate_limit", self.rate_limit, positive=True, allow_none=True),
        )
        if self.kp == 0.0 and self.ki == 0.0:
            raise InputError("controller settings: kp and ki cannot both be 0 (no feedback)")

    @classmethod
    def critically_damped(cls, omega: float, rate_limit: float | None = None) -> PIDGains:
        """``kp = 2·omega``, ``ki = omega²``: step response without overshoot, bandwidth omega."""
        return cls(kp=2.0 * omega, ki=omega * omega, rate_limit=rate_limit)


def _gains(where: str, value: Any) -> PIDGains:
    if isinstance(value, PIDGains):
        return value
    if isinstance(value, dict):
        known = {f.name for f in fields(PIDGains)}
        for key in value:
            if key not in known:
                raise InputError(f"controller settings: {where}: unknown key '{key}'")
        try:
            return PIDGains(**value)
        except TypeError as exc:
            raise InputError(f"controller settings: {where}: {exc}") from None
    raise InputError(f"controller settings: '{where}' must be a table of gains, got {value!r}")


@dataclass(frozen=True)
class PIDSettings:
    """Gains of the three independent loops (defaults: critically damped, bandwidth 4 rad/s).

    Attributes
    ----------
    rho : PIDGains
        Default ``kp = 8/s, ki = 16/s²`` (2 % settling in about 1.5 s; a first-order low-pass
        settles in 3.9·tau, 3.9 s at the baselines' default tau = 1.0 s), ``rate_limit =
        1.5 m/s²`` (below Care-O-bot 3's drive
        acceleration 1.92 m/s², which bounds a wheel's speed change for rho up to ~1 m/s).
    phi, theta : PIDGains
        Default ``kp = 8/s, ki = 16/s²``, ``rate_limit = 3 rad/s`` (a pure translation turns
        every wheel at phi's rate; well inside a 10 rad/s steering limit away from the
        singularity of an ICM on a steering axis).

    hold_speed : float
        At or below this command speed, m/s, the command's angles are held rather than
        followed: theta when rho is below it, phi when the translation is (default 0.01 m/s).
        Where they are merely undefined (1e-6) would let the output follow the wild angles of
        small noise around a zero command and chatter the wheels; 1 cm/s is far below any
        intended motion and above joystick and odometry noise.

    A dict with keys ``kp, ki, kd, b, rate_limit`` is accepted for each loop.
    """

    rho: PIDGains = field(default_factory=lambda: PIDGains.critically_damped(4.0, 1.5))
    phi: PIDGains = field(default_factory=lambda: PIDGains.critically_damped(4.0, 3.0))
    theta: PIDGains = field(default_factory=lambda: PIDGains.critically_damped(4.0, 3.0))
    hold_speed: float = 0.01

    def __post_init__(self) -> None:
        for name in ("rho", "phi", "theta"):
            object.__setattr__(self, name, _gains(name, getattr(self, name)))
        object.__setattr__(self, "hold_speed", setting_number("hold_speed", self.hold_speed))

    def loops(self) -> tuple[PIDGains, PIDGains, PIDGains]:
        return self.rho, self.phi, self.theta


class PIDController:
    """Independent PID on (rho, phi, theta) of the command (paper Fig. 6); mode OTHER.

    Deterministic: the output depends only on the commands, the state given to ``reset`` and
    the calls to :meth:`sync`.
    """

    name = "pid"
    preview_steps = 0

    def __init__(self, platform: Platform, settings: PIDSettings | None = None) -> None:
        self.platform = platform
        self.config = settings or PIDSettings()
        g = self.config.loops()
        self._kp = np.array([x.kp for x in g])
        self._ki = np.array([x.ki for x in g])
        self._kd = np.array([x.kd for x in g])
        self._b = np.array([x.b for x in g])
        self._lim = np.array([np.inf if x.rate_limit is None else x.rate_limit for x in g])
        self._u = np.zeros(3)  # output ICM; phi continuous (not wrapped)
        self._a = np.zeros(3)  # output rate: the integrator
        self._ref = np.zeros(3)  # last reference, for the set-point weight's dr/dt
        self._u_before_step = np.zeros(3)  # output of the period before the last step()
        self._sync_flipped = False  # whether the last synced ICM had a negative rho
        self._last_call = "reset"

    # ----------------------------------------------------------------- state
    @property
    def icm(self) -> np.ndarray:
        """Current output ICM ``(rho, phi, theta)``, phi wrapped to (−pi, pi] (a copy)."""
        return np.array([self._u[0], wrap_angle(self._u[1]), self._u[2]])

    @property
    def icm_rate(self) -> np.ndarray:
        """Current output rate ``(drho, dphi, dtheta)/dt`` (a copy)."""
        return self._a.copy()

    def reset(self, state: WheelState) -> None:
        self._u = icm_from_state(self.platform, state)
        self._a = np.zeros(3)
        self._ref = self._u.copy()
        self._u_before_step = self._u.copy()
        self._sync_flipped = False
        self._last_call = "reset"

    def sync(self, icm: Any, rate: Any = None) -> None:
        """Re-seed the output with ``icm`` (the ICM actually sent this period, e.g. by an
        optimiser), so the next :meth:`step` continues from it without a bump.

        Parameters
        ----------
        icm : array_like, shape (3,)
            ``(rho, phi, theta)``; a negative rho is taken as the same twist with
            ``(−rho, phi + pi, −theta)``.
        rate : array_like, shape (3,), optional
            The output's rate, per second. Default: estimated from the previous period's
            output (the value before the last :meth:`step`, or the last synced value when no
            step came since), clipped to the rate limits; the angles' rates are taken as 0
            where rho is below ``hold_speed`` or changed sign.
        """
        v = np.asarray(icm, dtype=float).reshape(3)
        if not np.all(np.isfinite(v)):
            return  # never adopt a non-finite state; keep the PID's own
        flipped = bool(v[0] < 0.0)
        rho, phi, theta = (float(x) for x in canonical_icm(v))
        theta = min(max(theta, -math.pi / 2), math.pi / 2)
        prev = self._u_before_step if self._last_call == "step" else self._u
        new = np.array([rho, prev[1] + wrap_angle(phi - prev[1]), theta])
        if rate is None:
            est = (new - prev) / self.platform.dt
            # Across a sign change of rho, or near rho = 0, the angles jump without the
            # motion doing so: no rate to carry over.
            if flipped != self._sync_flipped or min(rho, prev[0]) <= self.config.hold_speed:
                est[1:] = 0.0
        else:
            est = np.asarray(rate, dtype=float).reshape(3)
            if not np.all(np.isfinite(est)):
                est = np.zeros(3)
        self._u = new
        self._a = np.clip(est, -self._lim, self._lim)
        self._u_before_step = new.copy()
        self._sync_flipped = flipped
        self._last_call = "sync"

    # ----------------------------------------------------------------- control
    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        dt = self.platform.dt
        target, phi_ok, theta_ok = command_icm(command, self.platform.d_max, self.config.hold_speed)
        u, a = self._u, self._a
        ref = np.array([target[0], u[1], u[2]])  # held angles: the current output
        if phi_ok:
            ref[1] = u[1] + wrap_angle(target[1] - u[1])
        if theta_ok:
            ref[2] = target[2]
        e = ref - u
        dref = ref - self._ref
        dref[1] = wrap_angle(dref[1])
        if not phi_ok:
            dref[1] = 0.0
        if not theta_ok:
            dref[2] = 0.0
        a_new = a + (dt * (self._ki * e - self._kp * a) + self._kp * self._b * dref) / (
            1.0 + self._kd
        )
        a_new = np.clip(a_new, -self._lim, self._lim)
        u_new = u + dt * a_new
        if u_new[0] < 0.0:
            u_new[0] = 0.0
            a_new[0] = max(a_new[0], 0.0)
        half = math.pi / 2
        if abs(u_new[2]) > half:
            u_new[2] = math.copysign(half, u_new[2])
            a_new[2] = 0.0
        self._u_before_step = u.copy()
        self._u, self._a = u_new, a_new
        self._ref = ref
        self._last_call = "step"
        return setpoint_from_icm(self.platform, self.icm, state, Mode.OTHER)

    def settings(self) -> dict[str, Any]:
        return asdict(self.config)

    def __repr__(self) -> str:
        g = self.config
        return (
            f"PIDController(platform={self.platform.name!r}, "
            f"rho=(kp={g.rho.kp:g}, ki={g.rho.ki:g}), phi=(kp={g.phi.kp:g}, ki={g.phi.ki:g}), "
            f"theta=(kp={g.theta.kp:g}, ki={g.theta.ki:g}))"
        )
