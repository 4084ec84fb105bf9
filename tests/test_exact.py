"""Exact following of a command (``icmplan.exact``): the same setpoints as the raw
mapping one step at a time, and the first step beyond a limit."""

from __future__ import annotations

import numpy as np
import pytest

from icmplan import Platform
from icmplan.exact import Following, follow, state_after, steer_accel_after
from icmplan.kinematics import clamp_command, twist_to_icm, wheel_setpoints
from icmplan.limits import limit_excess
from icmplan.state import WheelState

COB = Platform.care_o_bot_3()


def stepwise(p: Platform, state: WheelState, cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Setpoints of :func:`wheel_setpoints` step by step from ``state``, and the first step at
    which :func:`limit_excess` reports an excess (len(cmd) if none)."""
    steer, speed, first = [], [], len(cmd)
    for k, c in enumerate(cmd):
        s, v = wheel_setpoints(p, np.asarray(twist_to_icm(c, p.d_max)), state.steer)
        s, v = np.asarray(s), np.asarray(v)
        if first == len(cmd) and any(x > 0.0 for x in limit_excess(p, state, s, v).values()):
            first = k
        # Rates by finite differences, written out (not state_after, tested below).
        state = WheelState(s, (s - state.steer) / p.dt, v, (v - state.speed) / p.dt)
        steer.append(s)
        speed.append(v)
    return np.array(steer), np.array(speed), first


@pytest.mark.parametrize("seed", range(6))
def test_follow_is_the_raw_mapping_step_by_step(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 120
    t = np.arange(n) * COB.dt
    cmd = np.column_stack(
        [0.3 * np.sin(t * rng.uniform(0.5, 3)), 0.2 * np.cos(t * rng.uniform(0.5, 3)), 0.4 * t]
    )
    cmd[rng.integers(0, n, 5)] = 0.0  # standstills: the angles are held
    cmd[60:] *= -1.0 if seed % 2 else 1.0  # a reversal in half the cases
    cmd, _ = clamp_command(COB, cmd)
    state = WheelState.at_rest(COB, rng.uniform(-1, 1, COB.n_wheels))
    f = follow(COB, state, cmd)
    steer, speed, first = stepwise(COB, state, cmd)
    np.testing.assert_allclose(f.steer, steer, atol=1e-12)
    np.testing.assert_allclose(f.speed, speed, atol=1e-12)
    assert f.feasible == first
    assert f.icm.shape == (n, 3) and "feasible" in repr(f)


def test_a_gentle_command_is_feasible_throughout_and_a_jump_is_not() -> None:
    n = 100
    cmd = np.tile([0.2, 0.0, 0.0], (n, 1)) * np.minimum(np.arange(n) / 50.0, 1.0)[:, None]
    f = follow(COB, WheelState.at_rest(COB), cmd)
    assert f.feasible == n
    np.testing.assert_allclose(f.steer, 0.0)  # forward: the wheels stay at 0
    cmd[70:] = [0.0, 0.2, 0.0]  # sideways at once: a quarter turn in one step
    assert follow(COB, WheelState.at_rest(COB), cmd).feasible == 70


def test_state_after_takes_rates_by_finite_differences() -> None:
    before = WheelState.at_rest(COB)
    steer = np.array([[0.1] * 4, [0.3] * 4])
    speed = np.array([[0.0] * 4, [0.05] * 4])
    st = state_after(COB, before, steer, speed)
    np.testing.assert_allclose(st.steer_rate, 0.2 / COB.dt)
    np.testing.assert_allclose(st.speed_rate, 0.05 / COB.dt)
    one = state_after(COB, before, steer[:1], speed[:1])
    np.testing.assert_allclose(one.steer_rate, 0.1 / COB.dt)


def test_a_plans_angles_are_taken_where_the_wheels_stand_still() -> None:
    # At a standstill any angle agrees with the command: without angles the wheels hold;
    # with a plan's angles they turn as the plan does there, and where the base moves the
    # command's ICM decides (on the branch nearest the plan's last angle).
    cmd = np.zeros((6, 3))
    cmd[3:] = (0.0, 0.2, 0.0)  # sideways from row 3
    plan = np.zeros((6, 4))
    plan[:3] = np.array([0.4, 0.8, 1.2])[:, None]
    held = follow(COB, WheelState.at_rest(COB), cmd)
    np.testing.assert_allclose(held.steer[:3], 0.0)
    turned = follow(COB, WheelState.at_rest(COB), cmd, angles=plan)
    np.testing.assert_allclose(turned.steer[:3], plan[:3])
    np.testing.assert_allclose(turned.steer[3:], np.pi / 2)
    np.testing.assert_allclose(held.steer[3:], np.pi / 2)
    assert held.over[3] and turned.over[3]  # 1.2 -> pi/2 in one step, from a standstill


def test_steer_accel_after_is_the_last_difference_of_the_rates() -> None:
    # From a wheel turning at 2 rad/s: rows 0.1, 0.3, 0.6 rad after 0.0 have rates 5, 10, 15
    # rad/s at 20 ms, so the acceleration after them is 250 rad/s²; after the first row alone,
    # (5 − 2)/dt = 150 rad/s².
    before = WheelState(np.zeros(4), np.full(4, 2.0), np.zeros(4), np.zeros(4))
    steer = np.array([[0.1] * 4, [0.3] * 4, [0.6] * 4])
    np.testing.assert_allclose(steer_accel_after(COB, before, steer), 250.0)
    np.testing.assert_allclose(steer_accel_after(COB, before, steer[:1]), 150.0)


def test_stretch_end_is_past_the_last_excess_before_a_gap() -> None:
    over = np.array([0, 0, 1, 0, 1, 0, 0, 0, 1, 0], dtype=bool)
    f = Following(np.zeros((10, 4)), np.zeros((10, 4)), np.zeros((10, 3)), over)
    assert f.feasible == 2
    assert f.stretch_end(3) == 5  # the excess at 8 comes after a gap of three
    assert f.stretch_end(4) == 9
    none = Following(np.zeros((3, 4)), np.zeros((3, 4)), np.zeros((3, 3)), np.zeros(3, bool))
    assert none.feasible == 3 and none.stretch_end(2) == 3


def test_with_the_accelerations_given_the_jerk_limits_count_too() -> None:
    # Forward from rest at 0.6 m/s² at once: a drive jerk of 30 m/s³ (limit 20) in the first
    # step, within every other limit; at 0.2 m/s² more each step (10 m/s³) within them all.
    n = 40
    at_once = np.tile([0.6 * COB.dt, 0.0, 0.0], (n, 1)) * np.arange(1, n + 1)[:, None]
    rest, still = WheelState.at_rest(COB), np.zeros(COB.n_wheels)
    assert follow(COB, rest, at_once).feasible == n
    assert follow(COB, rest, at_once, still).feasible == 0
    accel = np.minimum(0.2 * np.arange(1, n + 1), 0.6)
    gentle = np.column_stack([np.cumsum(accel * COB.dt), np.zeros(n), np.zeros(n)])
    assert follow(COB, rest, gentle, still).feasible == n
    # Steering: a wheel turning at 0.2 rad/s that the command holds still needs 500 rad/s³.
    w = COB.n_wheels
    turning = WheelState(np.full(w, -0.004), np.full(w, 0.2), np.full(w, 0.3), np.zeros(w))
    hold = np.tile([0.3, 0.0, 0.0], (3, 1))
    assert follow(COB, turning, hold).feasible == 3
    assert follow(COB, turning, hold, still).feasible == 1
