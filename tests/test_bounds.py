"""The lower bound on a coordinated controller's tracking from rest (icmplan.bounds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from icmplan import Platform
from icmplan.bounds import tracking_lower_bound
from icmplan.errors import InputError
from icmplan.planner import plan_commands
from icmplan.scenario import load_scenario

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"
GRID = (401, 800)


def turning_translation(p: Platform, factor: float, n: int = 40) -> np.ndarray:
    """A translation at 0.1 m/s whose direction turns from 0 as fast as ``factor`` times the
    steering limits allow from rest (the angle of the modules at the limits)."""
    lim, dt = p.limits, p.dt
    rate, ang, out = 0.0, 0.0, []
    for _ in range(n):
        rate = min(lim.steer_rate, rate + lim.steer_accel * dt)
        ang = min(ang + factor * rate * dt, 1.2)
        out.append([0.1 * np.cos(ang), 0.1 * np.sin(ang), 0.0])
    return np.array(out)


def test_a_command_the_wheels_can_follow_from_rest_has_bound_zero() -> None:
    p = Platform.care_o_bot_3()
    shuttle = load_scenario(PROBLEMS / "shuttle.toml")
    _, cmd = shuttle.sample(p.dt)
    assert tracking_lower_bound(p, cmd, shuttle.initial_steer, grid=GRID)[0] == 0.0
    # turning exactly at the steering limits is followable too; 20 % faster is not
    assert tracking_lower_bound(p, turning_translation(p, 1.0), grid=GRID)[0] == 0.0
    # one angle for every wheel, as the simulator takes it: turned a quarter turn away
    assert tracking_lower_bound(p, turning_translation(p, 1.0), np.pi / 2, grid=GRID)[0] > 0.0
    rms, per_step = tracking_lower_bound(p, turning_translation(p, 1.2), grid=GRID)
    assert rms > 1e-3
    assert per_step[0] == 0.0 < per_step[5]


def test_slower_steering_raises_the_bound() -> None:
    p = Platform.care_o_bot_3()
    sc = load_scenario(PROBLEMS / "rotate_to_translate.toml")
    _, cmd = sc.sample(p.dt)
    fast = tracking_lower_bound(p, cmd, grid=GRID)[0]
    slow = tracking_lower_bound(p.with_limits(p.limits.scaled_steering(5.0)), cmd, grid=GRID)[0]
    assert 0.0 < fast < slow


@pytest.mark.parametrize("name", ["rotate_to_translate", "rosette"])
def test_no_coordinated_execution_beats_the_bound(name: str) -> None:
    """The offline plan (future known, within every limit, slip < 1e-9) stays above the bound
    at every step, and the bound is positive: a start of rotation from rest."""
    p = Platform.care_o_bot_3()
    sc = load_scenario(PROBLEMS / f"{name}.toml")
    _, cmd = sc.sample(p.dt)
    rms, per_step = tracking_lower_bound(p, cmd, sc.initial_steer, grid=GRID)
    run = plan_commands(p, cmd, initial_steer=sc.initial_steer, scenario=name).run
    assert run is not None and float(run.slip.max()) < 1e-9
    err = np.linalg.norm((run.twist - run.cmd) * [1.0, 1.0, p.d_max], axis=1)
    assert np.all(per_step <= err + 1e-9)
    assert 1e-3 < rms < float(np.sqrt(np.mean(err**2)))


def test_bad_input_is_named() -> None:
    p = Platform.care_o_bot_3()
    with pytest.raises(InputError, match="commands"):
        tracking_lower_bound(p, np.zeros((3, 2)))
    with pytest.raises(InputError, match="commands"):
        tracking_lower_bound(p, [[0.0, np.nan, 0.0]])
    with pytest.raises(InputError, match="initial_steer"):
        tracking_lower_bound(p, np.zeros((3, 3)), [0.0, 0.0])
    with pytest.raises(InputError, match="grid"):
        tracking_lower_bound(p, np.zeros((3, 3)), grid=(2, 2))
