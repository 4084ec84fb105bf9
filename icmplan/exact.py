"""Following a command exactly, and where the limits forbid it.

Wherever the wheels can follow a command exactly, the optimum of command tracking is that exact
following (its tracking error is zero; the OCP's wheel-motion terms only regularise). Most of a
smooth command is such: the bench's 300 s slalom-like command is exactly followable on 99 % of
its steps, and only the start, the stops and the end need the optimiser. :func:`follow` maps a
stretch of command to the wheel setpoints of its ICM (paper eqs. 13–23, each angle on the branch
nearest the one before) and finds the first step at which they would break a limit; command
tracking (:func:`~icmplan.planner.tracking.plan_commands`) solves windows around those steps
only and splices the exact setpoints in between, and the MPC sends exact setpoints wherever
exact following of its horizon is feasible (``MPCSettings.exact``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from icmplan.checks import motor_speed, over_limit
from icmplan.kinematics import SINGULAR_SPEED, steering_directions, twist_to_icm, wheel_setpoints
from icmplan.platform import Platform
from icmplan.state import WheelState

__all__ = ["Following", "follow", "state_after", "steer_accel_after"]


@dataclass(frozen=True)
class Following:
    """The exact setpoints of a stretch of command (see :func:`follow`).

    Attributes
    ----------
    steer : ndarray, shape (n, W)
        Steering angles, rad, continuous from the start state's.
    speed : ndarray, shape (n, W)
        Wheel speeds at the contact point, m/s.
    icm : ndarray, shape (n, 3)
        The command's spherical ICM ``(rho, phi, theta)``.
    over : ndarray of bool, shape (n,)
        Steps at which these setpoints, executed as they are from the step before, break a
        limit (rates, accelerations, wheel speed, drive motor).
    """

    steer: np.ndarray
    speed: np.ndarray
    icm: np.ndarray
    over: np.ndarray

    @property
    def feasible(self) -> int:
        """Number of leading steps within every limit: ``n`` when the whole stretch is."""
        return int(np.argmax(self.over)) if self.over.any() else len(self.over)

    def stretch_end(self, gap: int) -> int:
        """One past the last step beyond a limit of the stretch that starts at
        :attr:`feasible`, a stretch ending where ``gap`` steps within the limits follow
        (``feasible`` itself when there is none)."""
        k = self.feasible
        n = len(self.over)
        end = k
        while k < n:
            if self.over[k]:
                end = k + 1
            elif k - end >= gap - 1:
                break
            k += 1
        return end

    def __repr__(self) -> str:
        return f"Following(steps={self.steer.shape[0]}, feasible={self.feasible})"


def follow(
    platform: Platform,
    state: WheelState,
    commands: np.ndarray,
    accel: np.ndarray | None = None,
    angles: np.ndarray | None = None,
) -> Following:
    """The setpoints that make the wheels follow ``commands`` exactly from ``state``.

    Each step's ICM (paper eqs. 7–9) gives every wheel its steering direction (eqs. 13–23);
    of its two branches and their 2·pi repeats the angle nearest the previous step's is taken,
    the previous angle kept where the wheel's axis does not move (standstill, or the ICM on
    its steering axis), as :func:`~icmplan.kinematics.wheel_setpoints` does one step at a
    time. The limits are those the run file counts, without tolerance: rate and acceleration
    by finite differences from ``state`` (as the wheel modules execute them), wheel speed, and
    the drive motor with its compensation term; with ``accel``, the steering and drive jerk
    too.

    Parameters
    ----------
    platform : Platform
    state : WheelState
        The wheels before the first step.
    commands : ndarray, shape (n, 3)
        Twists ``(vx, vy, omega)``, robot frame, already within the command limits.
    accel : ndarray, shape (W,), optional
        The wheels' steering accelerations before the first step, rad/s²: when given, a row
        whose steering jerk (from these) or drive jerk (from ``state.speed_rate``) exceeds its
        limit is beyond a limit too.
    angles : ndarray, shape (n, W), optional
        A plan's steering angles at these steps: where a wheel's axis does not move, its angle
        is the plan's instead of the previous one (any angle agrees with a standstill, and a
        plan may turn its wheels there: its twist does not show it).
    """
    cmd = np.asarray(commands, dtype=float).reshape(-1, 3)
    n = cmd.shape[0]
    icm = np.asarray(twist_to_icm(cmd, platform.d_max)).reshape(n, 3)
    s0, axis_speed = steering_directions(platform, icm)
    moving = np.asarray(axis_speed) > SINGULAR_SPEED
    # Hold the previous direction where a wheel's direction is undefined, then take the
    # nearest branch step by step: unwrapping with period pi picks s0 + k·pi nearest the
    # previous angle, which is what nearest_branch does for one step.
    last = np.maximum.accumulate(np.where(moving, np.arange(n)[:, None], -1), axis=0)
    held = np.where(
        last >= 0, np.take_along_axis(np.asarray(s0), np.maximum(last, 0), 0), state.steer
    )
    if angles is not None:
        held = np.where(moving, held, np.asarray(angles, dtype=float).reshape(n, -1))
    steer = np.unwrap(np.vstack([state.steer, held]), period=np.pi, axis=0)[1:]
    _, speed = wheel_setpoints(platform, icm, steer)
    speed = np.asarray(speed, dtype=float)
    return Following(steer, speed, icm, _over_limits(platform, state, steer, speed, accel))


def _over_limits(
    platform: Platform,
    state: WheelState,
    steer: np.ndarray,
    speed: np.ndarray,
    accel0: np.ndarray | None,
) -> np.ndarray:
    """The rows of the setpoints ``steer``, ``speed`` beyond some limit, executed from
    ``state`` (the jerk too when the steering acceleration ``accel0`` before them is given)."""
    lim, dt = platform.limits, platform.dt
    rate = np.diff(np.vstack([state.steer, steer]), axis=0) / dt
    accel = np.diff(np.vstack([state.steer_rate, rate]), axis=0) / dt
    dv = np.diff(np.vstack([state.speed, speed]), axis=0) / dt
    motor = motor_speed(platform.radii, platform.comp_factors, speed, rate)
    bad = (
        over_limit(rate, lim.steer_rate, 0.0)
        | over_limit(accel, lim.steer_accel, 0.0)
        | over_limit(speed, lim.drive_speed, 0.0)
        | over_limit(dv, lim.drive_accel, 0.0)
        | over_limit(motor, lim.drive_speed, 0.0)
    )
    if accel0 is not None:
        jerk = np.diff(np.vstack([accel0, accel]), axis=0) / dt
        djerk = np.diff(np.vstack([state.speed_rate, dv]), axis=0) / dt
        bad = bad | over_limit(jerk, lim.steer_jerk, 0.0) | over_limit(djerk, lim.drive_jerk, 0.0)
    return np.asarray(bad, dtype=bool)


def state_after(
    platform: Platform, before: WheelState, steer: np.ndarray, speed: np.ndarray
) -> WheelState:
    """The wheel state after executing the setpoint rows ``steer``, ``speed`` (shape (m, W),
    m ≥ 1) exactly from ``before``: the last row, with rates by finite differences."""
    dt = platform.dt
    prev_s = steer[-2] if len(steer) > 1 else before.steer
    prev_v = speed[-2] if len(speed) > 1 else before.speed
    return WheelState(
        steer[-1].copy(), (steer[-1] - prev_s) / dt, speed[-1].copy(), (speed[-1] - prev_v) / dt
    )


def steer_accel_after(platform: Platform, before: WheelState, steer: np.ndarray) -> np.ndarray:
    """The steering acceleration (W,), rad/s², after executing the rows ``steer`` (m, W),
    m ≥ 1, exactly from ``before``: the last difference of their rates (finite differences,
    as :func:`state_after` takes them; the rate before the first row is ``before.steer_rate``)."""
    dt = platform.dt
    rates = np.diff(np.vstack([before.steer, steer]), axis=0) / dt
    prev = rates[-2] if len(rates) > 1 else before.steer_rate
    return np.asarray((rates[-1] - prev) / dt, dtype=float)
