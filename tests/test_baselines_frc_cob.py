"""The two outside baselines: the FRC greedy setpoint generator and Care-O-bot 3's own controller.

They are what users run today; these tests pin the behaviour the comparison relies on (each
respects what it claims to, and shows the defect it is known for).
"""

from __future__ import annotations

import numpy as np

from icmplan import Platform
from icmplan.controllers import WheelState, make_controller
from icmplan.runfile import summarize
from icmplan.sim import simulate


def _step90(p: Platform) -> np.ndarray:
    n = round(4.0 / p.dt)
    cmd = np.zeros((n, 3))
    cmd[:, 0] = 0.4
    cmd[n // 2 :] = [0.0, 0.4, 0.0]
    return cmd


def _slalom(p: Platform) -> np.ndarray:
    t = np.arange(round(8.0 / p.dt)) * p.dt
    return np.stack([np.full_like(t, 0.4), 0 * t, 0.6 * np.sin(2 * np.pi * t / 4)], -1)


def test_greedy_bounds_steering_rate_but_not_acceleration() -> None:
    p = Platform.care_o_bot_3()
    s = summarize(simulate(p, _step90(p), make_controller("greedy", p)))
    assert s["peak_steer_rate"] <= p.limits.steer_rate * (1 + 1e-9)
    assert s["violations_steer_rate"] == 0
    assert s["violations_steer_accel"] > 0  # it knows no steering-acceleration limit


def test_greedy_turns_stopped_modules_in_place_before_driving() -> None:
    p = Platform.care_o_bot_3()
    ctl = make_controller("greedy", p)
    ctl.reset(WheelState.at_rest(p))
    sp = ctl.step(0.0, np.array([0.0, 0.4, 0.0]), WheelState.at_rest(p))
    assert np.allclose(np.abs(sp.steer), p.limits.steer_rate * p.dt)  # one rate step
    assert np.allclose(sp.speed, 0.0)  # no motion until the wheels point the right way


def test_greedy_tracks_a_feasible_command_exactly() -> None:
    p = Platform.care_o_bot_3()
    cmd = np.tile([0.05, 0.0, 0.0], (100, 1))
    run = simulate(p, cmd, make_controller("greedy", p))
    assert np.allclose(run.twist[-10:], cmd[-10:], atol=1e-9)


def test_cob_clips_each_wheel_within_limits_and_so_slips() -> None:
    p = Platform.care_o_bot_3()
    s = summarize(simulate(p, _slalom(p), make_controller("cob", p)))
    assert s["violations_steer_rate"] == 0 and s["violations_steer_accel"] == 0
    assert s["slip_rms"] > 1e-3  # wheels clipped one by one disagree on the ICM
