"""The greedy one-step swerve setpoint generator of FRC teams, as a baseline (Team 254's design,
shipped in PathPlannerLib as ``SwerveSetpointGenerator``).

Each step it moves the chassis speeds from the previous setpoint toward the command along the
straight line ``prev + s·(desired − prev)``, with the largest ``s`` in [0, 1] for which no
module turns faster than the steering-rate limit and no module speed changes faster than the
drive-acceleration limit; modules at rest turn in place by at most one rate step. It knows no
steering-acceleration limit, looks one step ahead only, and the in-place turns of stopped modules
disagree with the chassis motion: its wheels slip. Written here from the published algorithm;
torque, friction and battery models of the original are replaced by the platform's
drive-acceleration limit, and the modules' kinematics are icmplan's exact ones (off-centred
contact points included).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from icmplan.controllers.base import setting_number
from icmplan.kinematics import axis_velocities, twist_to_icm, wheel_setpoints, wrap_angle
from icmplan.platform import Platform
from icmplan.state import Mode, Setpoint, WheelState

__all__ = ["GreedySetpointGenerator", "GreedySettings"]

_EPS = 1e-6


@dataclass(frozen=True)
class GreedySettings:
    """Settings of the greedy generator.

    Attributes
    ----------
    steer_rate_scale : float
        Fraction of the platform's steering-rate limit the generator may use, in (0, 1]
        (1: all of it).
    """

    steer_rate_scale: float = 1.0

    def __post_init__(self) -> None:
        scale = setting_number("steer_rate_scale", self.steer_rate_scale, positive=True, maximum=1)
        object.__setattr__(self, "steer_rate_scale", scale)


class GreedySetpointGenerator:
    """Team 254 / PathPlannerLib-style greedy setpoint generator (controller name ``greedy``)."""

    name = "greedy"
    preview_steps = 0

    def __init__(self, platform: Platform, settings: GreedySettings | None = None) -> None:
        self.platform = platform
        self.config = settings or GreedySettings()
        w = platform.n_wheels
        self._twist = np.zeros(3)
        self._steer = np.zeros(w)
        self._speed = np.zeros(w)

    def __repr__(self) -> str:
        return f"GreedySetpointGenerator({self.platform.name!r}, {self.config!r})"

    def settings(self) -> dict[str, Any]:
        return asdict(self.config)

    def reset(self, state: WheelState) -> None:
        self._twist = np.zeros(3)
        self._steer = np.array(state.steer, dtype=float)
        self._speed = np.array(state.speed, dtype=float)

    # ------------------------------------------------------------------ helpers
    def _modules(self, twist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axis velocity vectors (W, 2) of a twist: linear in the twist, as in WPILib."""
        ax, ay = axis_velocities(self.platform, twist)
        return np.asarray(ax, dtype=float), np.asarray(ay, dtype=float)

    @staticmethod
    def _steer_max_s(p0: np.ndarray, p1: np.ndarray, max_dev: float) -> float:
        """Largest s with heading(p0 + s(p1 − p0)) within ``max_dev`` of heading(p0)."""
        th0 = np.arctan2(p0[1], p0[0])
        th1 = np.arctan2(p1[1], p1[0])
        diff = float(wrap_angle(th1 - th0))
        if abs(diff) <= max_dev:
            return 1.0
        target = th0 + np.copysign(max_dev, diff)
        h0 = -np.sin(target) * p0[0] + np.cos(target) * p0[1]
        h1 = -np.sin(target) * p1[0] + np.cos(target) * p1[1]
        s = h0 / (h0 - h1) if abs(h0 - h1) > 1e-15 else 1.0
        return float(np.clip(s, 0.0, 1.0))

    @staticmethod
    def _drive_max_s(p0: np.ndarray, p1: np.ndarray, max_step: float) -> float:
        """Largest s with | |p0 + s(p1 − p0)| − |p0| | ≤ ``max_step``."""
        l0, l1 = float(p0 @ p0), float(p1 @ p1)
        diff = np.sqrt(l1) - np.sqrt(l0)
        if abs(diff) <= max_step:
            return 1.0
        target = np.sqrt(l0) + np.copysign(max_step, diff)
        p = float(p0 @ p1)
        a, b, c = l0 + l1 - 2 * p, 2 * (p - l0), l0 - target * target
        root = np.sqrt(max(b * b - 4 * a * c, 0.0))
        for s in ((-b + root) / (2 * a), (-b - root) / (2 * a)):
            if np.isfinite(s) and 0.0 <= s <= 1.0:
                return float(s)
        return 1.0

    # ------------------------------------------------------------------ step
    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: np.ndarray | None = None
    ) -> Setpoint:
        p = self.platform
        dt = p.dt
        desired = np.asarray(command, dtype=float).copy()
        d_steer, d_speed = wheel_setpoints(p, twist_to_icm(desired, p.d_max), self._steer)
        peak = float(np.max(np.abs(d_speed)))
        if peak > p.limits.drive_speed:  # desaturate wheel speeds, as WPILib does
            desired *= p.limits.drive_speed / peak
            d_speed = d_speed * (p.limits.drive_speed / peak)
        need_to_steer = not np.all(np.abs(desired) < _EPS)
        prev_moving = not np.all(np.abs(self._twist) < _EPS)

        # All modules would turn by more than 90°: stop first, then turn in place.
        rot = np.abs(
            wrap_angle(
                d_steer
                - self._steer
                + np.where(d_speed < 0, np.pi, 0.0)
                - np.where(self._speed < 0, np.pi, 0.0)
            )
        )
        if need_to_steer and prev_moving and np.all(rot >= np.pi / 2):
            desired = np.zeros(3)
            d_speed = np.zeros_like(d_speed)
            need_to_steer = False

        px, py = self._modules(self._twist)
        dx, dy = self._modules(desired)
        max_step = dt * p.limits.steer_rate * self.config.steer_rate_scale
        override: list[float | None] = [None] * p.n_wheels
        min_s = 1.0
        for m in range(p.n_wheels):
            if not need_to_steer:
                override[m] = float(self._steer[m])
                continue
            if abs(self._speed[m]) < _EPS:
                if abs(d_speed[m]) < _EPS:
                    override[m] = float(self._steer[m])
                    continue
                need = float(wrap_angle(d_steer[m] - self._steer[m]))
                if abs(need) > np.pi / 2:
                    need -= np.copysign(np.pi, need)
                if abs(need) <= max_step:
                    override[m] = float(self._steer[m] + need)
                else:
                    override[m] = float(self._steer[m] + np.copysign(max_step, need))
                    min_s = 0.0
                continue
            if min_s == 0.0:
                continue
            p0 = np.array([px[m], py[m]])
            p1 = np.array([dx[m], dy[m]])
            if self._speed[m] < 0:  # heading of travel, as the original does
                p0, p1 = -p0, -p1
            min_s = min(min_s, self._steer_max_s(p0, p1, max_step))

        max_vel = p.limits.drive_accel * dt
        if min_s > 0.0:
            for m in range(p.n_wheels):
                p0 = np.array([px[m], py[m]])
                p_s = p0 + min_s * (np.array([dx[m], dy[m]]) - p0)
                min_s = min(min_s, self._drive_max_s(p0, p_s, max_vel))

        twist = self._twist + min_s * (desired - self._twist)
        steer, speed = wheel_setpoints(p, twist_to_icm(twist, p.d_max), self._steer)
        steer = np.asarray(steer, dtype=float).copy()
        speed = np.asarray(speed, dtype=float).copy()
        for m, o in enumerate(override):
            if o is None:
                continue
            if abs(wrap_angle(o - steer[m])) > np.pi / 2:
                speed[m] = -speed[m]
            steer[m] = o
        self._twist, self._steer, self._speed = twist, steer, speed
        return Setpoint(steer, speed, twist_to_icm(twist, p.d_max), Mode.OTHER)
