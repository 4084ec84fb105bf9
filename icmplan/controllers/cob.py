"""Care-O-bot 3's shipped wheel controller, as a baseline (controller name ``cob``).

The public ``cob_undercarriage_ctrl`` / ``cob_omni_drive_controller`` maps the command straight
to per-wheel targets (superposition), picks each wheel's branch by the cost
``0.6·|Δ to measured| + 0.4·|Δ to last target|``, and then moves each steering angle toward its
target with an impedance (spring–damper–virtual-mass) controller whose rate and acceleration are
clipped to ``DPhiMax`` and ``DDPhiMax``, one wheel at a time; the drive gets the target speed.
Every wheel respects its limits, but each is clipped on its own, so while they turn they no
longer agree on one ICM: the wheels slip. Parameters from ipa320/cob_robots@hydro_dev
cob_hardware_config/cob3-3/config/base/MotionCtrl.ini [SteerCtrl] (Spring 15, Damp 2.75,
VirtMass 0.1) and the branch weights from UndercarriageCtrlGeom.cpp; rate and acceleration
clips come from the platform's limits (Care-O-bot 3: 10 rad/s, 40 rad/s²).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from icmplan.controllers.base import setting_number
from icmplan.kinematics import SINGULAR_SPEED, steering_directions, twist_to_icm, wrap_angle
from icmplan.platform import Platform
from icmplan.state import Mode, Setpoint, WheelState

__all__ = ["CobController", "CobSettings"]


@dataclass(frozen=True)
class CobSettings:
    """Impedance steering controller of Care-O-bot 3 (MotionCtrl.ini [SteerCtrl]).

    Attributes
    ----------
    spring, damp, virt_mass : float
        ``accel = (spring·e − damp·rate) / virt_mass``; 1/s², 1/s, -.
    w_measured, w_last_target : float
        Branch-choice weights on the distance to the measured angle and to the last target.
    """

    spring: float = 15.0
    damp: float = 2.75
    virt_mass: float = 0.1
    w_measured: float = 0.6
    w_last_target: float = 0.4

    def __post_init__(self) -> None:
        for name in ("spring", "damp", "w_measured", "w_last_target"):
            object.__setattr__(self, name, setting_number(name, getattr(self, name)))
        object.__setattr__(
            self, "virt_mass", setting_number("virt_mass", self.virt_mass, positive=True)
        )


class CobController:
    """Per-wheel impedance steering with per-wheel clipping (Care-O-bot 3's own)."""

    name = "cob"
    preview_steps = 0

    def __init__(self, platform: Platform, settings: CobSettings | None = None) -> None:
        self.platform = platform
        self.config = settings or CobSettings()
        self._last_target = np.zeros(platform.n_wheels)
        self._steer = np.zeros(platform.n_wheels)
        self._rate = np.zeros(platform.n_wheels)

    def __repr__(self) -> str:
        return f"CobController({self.platform.name!r}, {self.config!r})"

    def settings(self) -> dict[str, Any]:
        return asdict(self.config)

    def reset(self, state: WheelState) -> None:
        self._steer = np.array(state.steer, dtype=float)
        self._rate = np.array(state.steer_rate, dtype=float)
        self._last_target = self._steer.copy()

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        p, c, lim = self.platform, self.config, self.platform.limits
        icm = twist_to_icm(np.asarray(command, dtype=float), p.d_max)
        s0, axis_speed = steering_directions(p, icm)
        moving = axis_speed > SINGULAR_SPEED
        # Branch choice of UndercarriageCtrlGeom: weighted distance to measured and last target.
        cands = np.stack([s0, s0 + np.pi])
        cost = c.w_measured * np.abs(wrap_angle(cands - self._steer)) + c.w_last_target * np.abs(
            wrap_angle(cands - self._last_target)
        )
        pick = np.argmin(cost, axis=0)
        target_wrapped = cands[pick, np.arange(p.n_wheels)]
        target = np.where(
            moving, self._steer + wrap_angle(target_wrapped - self._steer), self._last_target
        )
        sign = np.where(pick == 0, 1.0, -1.0)
        # Each wheel on its own: impedance law, then clip rate and acceleration.
        accel = (c.spring * (target - self._steer) - c.damp * self._rate) / c.virt_mass
        accel = np.clip(accel, -lim.steer_accel, lim.steer_accel)
        rate = np.clip(self._rate + accel * p.dt, -lim.steer_rate, lim.steer_rate)
        steer = self._steer + rate * p.dt
        speed = np.where(moving, sign * axis_speed, 0.0) + command[2] * p.offsets
        speed = np.clip(speed, -lim.drive_speed, lim.drive_speed)
        self._steer, self._rate, self._last_target = steer, rate, target
        return Setpoint(steer, speed, icm, Mode.OTHER)
