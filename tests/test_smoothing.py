"""Ruckig smoothing of wheel setpoints: limits on the dt grid, pass-through, sync, failures."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import ruckig
from conftest import random_platform
from hypothesis import given, settings
from hypothesis import strategies as st

from icmplan import Platform, estimate_twist, icm_to_twist, twist_to_icm, wheel_setpoints
from icmplan.controllers import Mode, Setpoint, WheelState, make_controller
from icmplan.kinematics import clamp_command
from icmplan.runfile import summarize
from icmplan.scenario import load_scenario
from icmplan.sim import simulate
from icmplan.smoothing import (
    RuckigSmoother,
    SmoothingSettings,
    jerk_limited_step,
)

COB = Platform.care_o_bot_3()
DT = COB.dt
PROBLEMS = sorted(
    p for p in (Path(__file__).resolve().parents[1] / "problems").glob("*") if p.is_file()
)
#: Relative slack on a limit, as the run summary counts violations (SPEC §7).
RTOL = 1e-6


# --------------------------------------------------------------------------- factories
def run_stream(
    platform: Platform,
    steer: np.ndarray,
    speed: np.ndarray,
    settings: SmoothingSettings | None = None,
    state: WheelState | None = None,
) -> tuple[np.ndarray, np.ndarray, RuckigSmoother, list[Setpoint]]:
    """Feed raw setpoint rows (n, W) through a smoother started at ``state`` (default: at rest
    with the first row's angles, where finite)."""
    sm = RuckigSmoother(platform, settings)
    if state is None:
        s0 = np.where(np.isfinite(steer[0]), steer[0], 0.0)
        state = WheelState.at_rest(platform, s0)
    sm.reset(state)
    out = [
        sm.step(Setpoint(steer[k], speed[k], np.array([0.1, 0.0, 0.0]), Mode.OTHER), state)
        for k in range(len(steer))
    ]
    return np.array([o.steer for o in out]), np.array([o.speed for o in out]), sm, out


def assert_within_limits(
    platform: Platform,
    steer: np.ndarray,
    speed: np.ndarray,
    state: WheelState,
    out: list[Setpoint] | None = None,
) -> None:
    """Finite differences on the dt grid, with the reset state's history prepended, within
    every velocity, acceleration and jerk limit (relative slack RTOL, plus rounding of the
    differences: a few ulps of the angles divided by dt³).

    Where the smoother's final clip acted (``out[k].info["smoothing"]["clipped"]``: the drive
    motor's bound with its compensation, which Ruckig does not know, binds), the hard limits
    win over the jerk bound: the jerks of that row and the two after it are not checked."""
    lim = platform.limits
    dt = platform.dt
    assert np.all(np.isfinite(steer)) and np.all(np.isfinite(speed))
    s0, r0 = state.steer, state.steer_rate
    s = np.vstack([s0 - 2 * r0 * dt, s0 - r0 * dt, s0, steer])
    v = np.vstack([state.speed - state.speed_rate * dt, state.speed, speed])
    eps = 64 * np.finfo(float).eps * max(1.0, float(np.max(np.abs(s))))
    checks = [
        (np.diff(s, axis=0) / dt, lim.steer_rate, 2 * eps / dt),
        (np.diff(s, 2, axis=0) / dt**2, lim.steer_accel, 4 * eps / dt**2),
        (np.diff(s, 3, axis=0) / dt**3, lim.steer_jerk, 8 * eps / dt**3),
        (speed, lim.drive_speed, 0.0),  # the outputs (the prepended history is synthetic)
        (np.diff(v, axis=0) / dt, lim.drive_accel, 2e-15 / dt),
        (np.diff(v, 2, axis=0) / dt**2, lim.drive_jerk, 4e-15 / dt**2),
    ]
    if out is not None:
        hit = np.array([bool(o.info.get("smoothing", {}).get("clipped")) for o in out], float)
        # Row j of a jerk check involves output rows j−3..j.
        free = np.convolve(hit, np.ones(4))[: len(hit)] == 0
        checks[2] = (checks[2][0][free], *checks[2][1:])
        checks[5] = (checks[5][0][free], *checks[5][1:])
    for i, (x, bound, rounding) in enumerate(checks):
        worst = float(np.max(np.abs(x))) if x.size else 0.0
        assert worst <= bound * (1 + RTOL) + rounding, (i, worst, bound)


def random_stream(rng: np.random.Generator, w: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Raw setpoints that step, ramp beyond the limits, wander, and hold NaN rows."""
    steer = np.zeros((n, w))
    speed = np.zeros((n, w))
    s = rng.uniform(-3, 3, w)
    v = rng.uniform(-1, 1, w)
    for k in range(n):
        kind = rng.random()
        if kind < 0.05:  # step
            s = s + rng.uniform(-4, 4, w)
            v = rng.uniform(-1.5, 1.5, w)
        elif kind < 0.5:  # a random walk, sometimes faster than the limits
            s = s + rng.normal(0, 0.05, w) * rng.choice([0.1, 1.0, 10.0])
            v = v + rng.normal(0, 0.02, w) * rng.choice([0.1, 1.0, 10.0])
        steer[k], speed[k] = s, v
    for k in rng.choice(n, size=n // 20, replace=False):
        steer[k, rng.integers(w)] = np.nan if rng.random() < 0.5 else np.inf
    return steer, speed


def icm_stream(platform: Platform, twists: np.ndarray, steer0: Any = 0.0) -> tuple[Any, Any]:
    """Wheel setpoints of a twist sequence, each branch chosen against the previous row."""
    s = np.broadcast_to(np.asarray(steer0, dtype=float), (platform.n_wheels,)).copy()
    rows_s, rows_v = [], []
    for q in twist_to_icm(twists, platform.d_max):
        s, v = wheel_setpoints(platform, q, s)
        rows_s.append(s)
        rows_v.append(v)
    return np.array(rows_s), np.array(rows_v)


def slow_twists(duration: float = 8.0) -> np.ndarray:
    """A slow curve (slalom-like) from rest, well inside every limit including jerk."""
    t = np.arange(1, round(duration / DT) + 1) * DT
    ramp = np.clip(t / 2.0, 0.0, 1.0)
    ramp = ramp**3 * (10 - 15 * ramp + 6 * ramp**2)  # smootherstep: jerk-limited start
    # vy and omega ramp in squared: the angles follow their ratios to vx, which then start
    # with zero rate and acceleration too.
    r2 = ramp * ramp
    return np.stack([0.3 * ramp, 0.05 * np.sin(0.5 * t) * r2, 0.4 * np.sin(t) * r2], -1)


# --------------------------------------------------------------------------- limits
@pytest.mark.parametrize("seed", range(6))
def test_random_streams_with_steps_and_nan_stay_within_every_limit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    platform = COB if seed % 2 == 0 else random_platform(rng)
    steer, speed = random_stream(rng, platform.n_wheels, 300)
    sync = ("time", "none", "phase", "time_if_necessary", "time", "time")[seed]
    grouping = "split" if seed == 5 else "joint"
    out_s, out_v, sm, out = run_stream(
        platform, steer, speed, SmoothingSettings(synchronize=sync, grouping=grouping)
    )
    state = WheelState.at_rest(platform, np.where(np.isfinite(steer[0]), steer[0], 0.0))
    assert_within_limits(platform, out_s, out_v, state, out)
    assert sm.stats.hold_steps == int(np.sum(~np.all(np.isfinite(steer), axis=1)))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    rate=st.floats(0.1, 3.0),
    speed_scale=st.floats(0.0, 2.0),
    state_rate=st.floats(-15.0, 15.0),
    state_speed=st.floats(-1.2, 1.2),
    state_accel=st.floats(-3.0, 3.0),
)
def test_property_limits_hold_from_any_starting_state(
    seed: int,
    rate: float,
    speed_scale: float,
    state_rate: float,
    state_speed: float,
    state_accel: float,
) -> None:
    """Starting states beyond the limits are clipped at reset; the output never leaves them."""
    rng = np.random.default_rng(seed)
    w = COB.n_wheels
    n = 60
    steer = np.cumsum(rng.normal(0, rate * DT * 3, (n, w)), axis=0)
    speed = speed_scale * np.sin(np.linspace(0, rng.uniform(1, 20), n))[:, None] * np.ones(w)
    state = WheelState(
        np.zeros(w), np.full(w, state_rate), np.full(w, state_speed), np.full(w, state_accel)
    )
    out_s, out_v, _, out = run_stream(COB, steer, speed, state=state)
    # The history the smoother starts from: the clipped state.
    lim = COB.limits
    v0 = float(np.clip(state_speed, -lim.drive_speed, lim.drive_speed))
    a_room = np.sqrt(2 * lim.drive_jerk * max(lim.drive_speed - abs(v0), 0.0))
    a0 = float(np.clip(state_accel, -min(a_room, lim.drive_accel), min(a_room, lim.drive_accel)))
    start = WheelState(
        np.zeros(w),
        np.full(w, np.clip(state_rate, -lim.steer_rate, lim.steer_rate)),
        np.full(w, v0),
        np.full(w, a0),
    )
    # Steering acceleration starts at 0 after reset; prepend that history.
    assert_within_limits(COB, out_s, out_v, start, out)


def scenario_commands(path: Path) -> tuple[np.ndarray, Any] | None:
    sc = load_scenario(path)
    if sc.is_pose_task:
        return None
    _, cmd = sc.sample(DT)
    cmd, _ = clamp_command(COB, cmd)
    return cmd, sc.initial_steer


@pytest.mark.parametrize("path", PROBLEMS, ids=[p.name for p in PROBLEMS])
def test_bundled_scenarios_raw_setpoints_come_out_within_every_limit(path: Path) -> None:
    """The harshest stream: the command mapped straight to wheel setpoints (raw)."""
    got = scenario_commands(path)
    if got is None:
        pytest.skip("pose task: no command stream")
    cmd, steer0 = got
    steer, speed = icm_stream(COB, cmd, 0.0 if steer0 is None else steer0)
    state = WheelState.at_rest(COB, 0.0 if steer0 is None else steer0)
    out_s, out_v, sm, _ = run_stream(COB, steer, speed, state=state)
    assert_within_limits(COB, out_s, out_v, state)
    assert sm.stats.fallbacks == 0


@pytest.mark.parametrize("controller", ["pid", "spherical"])
def test_closed_loop_runs_have_no_violations_and_little_added_slip(controller: str) -> None:
    path = next(p for p in PROBLEMS if p.stem == "slalom")
    got = scenario_commands(path)
    assert got is not None
    cmd, _ = got
    plain = summarize(simulate(COB, cmd, make_controller(controller, COB)))
    sm = RuckigSmoother(COB)
    run = simulate(COB, cmd, make_controller(controller, COB), smoother=sm)
    smooth = summarize(run)
    assert smooth["violations"] == 0
    jerk = np.diff(np.vstack([np.zeros((2, 4)), run.steer]), 3, axis=0)[1:] / DT**3
    assert np.max(np.abs(jerk)) <= COB.limits.steer_jerk * (1 + RTOL)
    assert smooth["slip_rms"] - plain["slip_rms"] < 2e-3  # m/s
    assert sm.stats.steps == len(cmd) and sm.stats.fallbacks == 0


@pytest.mark.parametrize("seed", range(2))
def test_random_commands_in_closed_loop_stay_within_every_limit(seed: int) -> None:
    """Piecewise-constant random twists with NaN rows, raw controller, through the simulator."""
    rng = np.random.default_rng(100 + seed)
    n = 400
    cmd = np.repeat(rng.uniform([-1, -1, -2], [1, 1, 2], (n // 20, 3)), 20, axis=0)
    cmd[rng.choice(n, 10, replace=False)] = np.nan
    sm = RuckigSmoother(COB)
    run = simulate(COB, cmd, make_controller("raw", COB), smoother=sm)
    assert summarize(run)["violations"] == 0
    # Jerk within its limit between NaN rows (safe stops, after which the simulator resets
    # the smoother).
    finite = np.all(np.isfinite(cmd), axis=1)
    bounds = np.flatnonzero(np.diff(np.r_[0, finite.astype(int), 0]))
    segments = [np.arange(a, b) for a, b in zip(bounds[::2], bounds[1::2], strict=True)]
    assert sum(len(seg) for seg in segments) == int(finite.sum())
    for seg in segments:
        if len(seg) > 3:
            jerk = np.diff(run.steer[seg], 3, axis=0) / DT**3
            assert np.max(np.abs(jerk)) <= COB.limits.steer_jerk * (1 + RTOL)
            djerk = np.diff(run.wheel_speed[seg], 2, axis=0) / DT**2
            assert np.max(np.abs(djerk)) <= COB.limits.drive_jerk * (1 + RTOL)
    assert sm.stats.fallbacks == 0


# --------------------------------------------------------------------------- pass-through
def test_a_feasible_slow_stream_passes_unchanged() -> None:
    steer, speed = icm_stream(COB, slow_twists())
    out_s, out_v, sm, out = run_stream(COB, steer, speed)
    assert np.max(np.abs(out_s - steer)) < 1e-6
    assert np.max(np.abs(out_v - speed)) < 1e-6
    _, slip = estimate_twist(COB, out_s, out_v)
    assert np.max(slip) < 1e-6
    assert sm.stats.replans == 0 and sm.stats.ruckig_errors == 0
    assert all(o.info["smoothing"]["duration"] <= DT * (1 + 1e-6) for o in out)


def test_a_feasible_sine_near_the_steering_rate_limits_passes_unchanged() -> None:
    t = np.arange(1, 400) * DT
    env = np.clip(t / 1.5, 0, 1)
    env = env**3 * (10 - 15 * env + 6 * env**2)
    steer = 0.5 * np.sin(5.0 * t[:, None] + np.arange(4)) * env[:, None]  # 12.5 rad/s², 62 rad/s³
    speed = 0.3 * np.sin(1.5 * t[:, None] + np.arange(4)) * env[:, None]
    out_s, out_v, _, _ = run_stream(COB, steer, speed)
    assert np.max(np.abs(out_s - steer)) < 1e-6
    assert np.max(np.abs(out_v - speed)) < 1e-6


def test_a_step_is_followed_within_limits_without_overshoot() -> None:
    n = 80
    steer = np.zeros((n, 4))
    steer[5:] = [1.0, -0.5, 2.0, 0.0]
    speed = np.zeros((n, 4))
    speed[5:] = [0.3, 0.3, -0.2, 0.0]
    out_s, out_v, _, _ = run_stream(COB, steer, speed, state=WheelState.at_rest(COB))
    np.testing.assert_allclose(out_s[-1], steer[-1], atol=1e-9)
    np.testing.assert_allclose(out_v[-1], speed[-1], atol=1e-9)
    for j in range(4):  # monotone approach: no overshoot past the new target
        for x, target in ((out_s[:, j], steer[-1, j]), (out_v[:, j], speed[-1, j])):
            lo, hi = sorted((0.0, target))
            assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)


# --------------------------------------------------------------------------- synchronisation
def arrival_steps(x: np.ndarray, target: float) -> int:
    return int(np.argmax(np.abs(x - target) < 1e-9))


@pytest.mark.parametrize(
    ("sync", "grouping", "together"),
    [("time", "joint", True), ("none", "joint", False), ("time", "split", False)],
)
def test_time_synchronisation_makes_steering_and_drive_arrive_together(
    sync: str, grouping: str, together: bool
) -> None:
    """One wheel turns by 1 rad (≈0.3 s), the drives change by 0.1 m/s (≈0.15 s alone)."""
    n = 60
    steer = np.zeros((n, 4))
    steer[:, 0] = 1.0
    speed = np.full((n, 4), 0.1)
    cfg = SmoothingSettings(synchronize=sync, grouping=grouping)  # type: ignore[arg-type]
    out_s, out_v, _, _ = run_stream(COB, steer, speed, cfg, WheelState.at_rest(COB))
    k_steer = arrival_steps(out_s[:, 0], 1.0)
    k_drive = [arrival_steps(out_v[:, j], 0.1) for j in range(4)]
    assert k_steer > 10
    if together:
        assert all(abs(k - k_steer) <= 1 for k in k_drive)
    else:
        assert all(k < k_steer - 3 for k in k_drive)


@pytest.mark.parametrize("rest_plan", [True, False])
def test_a_steering_that_waits_for_a_slow_drive_does_not_back_up(rest_plan: bool) -> None:
    """Wheel 0 sets off at 6 rad/s while every drive steps to 0.6 m/s (≈0.4 s at its jerk).

    Time-synchronised, the steering must wait for the drives; towards a target passed at the
    raw rate that wait is a back-up for a run-up, unless the at-rest plan is tried too.
    """
    n = 40
    t = np.arange(1, n + 1) * DT
    steer = np.zeros((n, 4))
    steer[:, 0] = np.minimum(6.0 * np.clip(t - 0.2, 0.0, None), 1.5)
    speed = np.zeros((n, 4))
    speed[4:] = 0.6
    cfg = SmoothingSettings(rest_plan=rest_plan)
    out_s, _, sm, _ = run_stream(COB, steer, speed, cfg, WheelState.at_rest(COB))
    if rest_plan:
        assert np.min(out_s[:, 0]) >= -1e-9
        assert sm.stats.replans > 0
    else:
        assert np.min(out_s[:, 0]) < -1e-3


def test_synchronisation_adds_less_slip_on_a_turn() -> None:
    """A low-passed turn from driving forward to turning on the spot (wheels turn unevenly)."""
    t = np.arange(1, 300) * DT
    target = np.where((t < 2.0)[:, None], [0.4, 0.0, 0.0], [0.0, 0.0, 1.2])
    twists = np.zeros_like(target)
    x = np.zeros(3)
    for k in range(len(t)):
        x = x + DT / (0.25 + DT) * (target[k] - x)
        twists[k] = x
    steer, speed = icm_stream(COB, twists)
    slips = {}
    for sync in ("time", "none"):
        cfg = SmoothingSettings(synchronize=sync)  # type: ignore[arg-type]
        out_s, out_v, _, _ = run_stream(COB, steer, speed, cfg, WheelState.at_rest(COB))
        slips[sync] = float(np.mean(estimate_twist(COB, out_s, out_v)[1]))
    assert slips["time"] < slips["none"]


# --------------------------------------------------------------------------- failures
def test_an_unreachable_target_is_caught_and_stepped_towards_within_limits() -> None:
    """A steering target 10⁶ rad away: Ruckig reports -101 (the binding raises ValueError)."""
    n = 30
    steer = np.zeros((n, 4))
    steer[:, 1] = 1e6
    speed = np.full((n, 4), 0.2)
    out_s, out_v, sm, out = run_stream(COB, steer, speed, state=WheelState.at_rest(COB))
    stats = sm.stats
    assert stats.ruckig_errors >= n and stats.fallbacks == n
    assert stats.last_result == "fallback" and stats.last_error
    assert all(o.info["smoothing"]["fallback"] for o in out)
    assert_within_limits(COB, out_s, out_v, WheelState.at_rest(COB, 0.0))
    assert out_s[-1, 1] > 1.0  # moving towards it at the rate limit
    assert "fallback" in repr(stats)


class FailingRuckig:
    """Stands in for ``ruckig.Ruckig``: raises or returns an error result."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.calls = 0

    def update(self, inp: Any, out: Any) -> Any:
        self.calls += 1
        if self.mode == "raise":
            raise ruckig.RuckigError("[ruckig] injected invalid input")
        return ruckig.Result.ErrorInvalidInput


@pytest.mark.parametrize("mode", ["raise", "result"])
def test_injected_ruckig_errors_fall_back_to_our_own_step(mode: str) -> None:
    n = 40
    steer = np.zeros((n, 4))
    steer[10:] = 0.8
    speed = np.zeros((n, 4))
    speed[10:] = 0.5
    # Every setpoint through Ruckig (at rest they are within the limits and would pass on).
    sm = RuckigSmoother(COB, SmoothingSettings(pass_within=False))
    state = WheelState.at_rest(COB)
    sm.reset(state)
    fake = FailingRuckig(mode)
    for g in sm._groups:
        g.otg = fake  # type: ignore[assignment]
    out = [sm.step(Setpoint(steer[k], speed[k], np.zeros(3)), state) for k in range(n)]
    out_s = np.array([o.steer for o in out])
    out_v = np.array([o.speed for o in out])
    assert sm.stats.fallbacks == n and sm.stats.ruckig_errors == 2 * n
    assert ("injected" in sm.stats.last_error) == (mode == "raise")
    assert_within_limits(COB, out_s, out_v, state)
    assert out_s[-1, 0] > 0.3 and out_v[-1, 0] > 0.1


def test_a_failing_synchronised_plan_is_retried_unsynchronised() -> None:
    sm = RuckigSmoother(COB)
    state = WheelState.at_rest(COB)
    sm.reset(state)
    g = sm._groups[0]
    real = g.otg

    class SyncFails:
        def update(self, inp: Any, out: Any) -> Any:
            if inp.synchronization != ruckig.Synchronization.No:
                raise ruckig.RuckigError("[ruckig] error in step 2")
            return real.update(inp, out)

    g.otg = SyncFails()  # type: ignore[assignment]
    out = sm.step(Setpoint(np.full(4, 0.2), np.full(4, 0.1), np.zeros(3)), state)
    assert sm.stats.unsynchronized == 1 and sm.stats.fallbacks == 0
    assert out.info["smoothing"]["result"] in ("Working", "Finished")
    assert np.all(np.isfinite(out.steer)) and np.all(out.steer > 0)


def test_nan_setpoints_hold_the_base_to_rest_within_limits_then_resume() -> None:
    n_run, n_nan, n_after = 40, 60, 60
    steer = np.tile([0.3, -0.2, 0.5, 0.1], (n_run + n_nan + n_after, 1))
    speed = np.full_like(steer, 0.6)
    steer[n_run : n_run + n_nan, 2] = np.nan
    out_s, out_v, sm, out = run_stream(COB, steer, speed)
    assert sm.stats.hold_steps == n_nan
    assert all(o.info["smoothing"]["hold"] for o in out[n_run : n_run + n_nan])
    state = WheelState.at_rest(COB, steer[0])
    assert_within_limits(COB, out_s, out_v, state)
    stopped = out_v[n_run + n_nan - 1]
    np.testing.assert_allclose(stopped, 0.0, atol=1e-9)
    # Slowing down together: the speeds stay proportional to each other.
    mid = out_v[n_run + 10]
    np.testing.assert_allclose(mid / mid[0], np.ones(4), rtol=1e-6)
    np.testing.assert_allclose(out_v[-1], speed[-1], atol=1e-9)
    np.testing.assert_allclose(out_s[-1], steer[-1], atol=1e-9)


# --------------------------------------------------------------------------- interface
def test_setpoint_fields_icm_and_info() -> None:
    twists = slow_twists(4.0)
    steer, speed = icm_stream(COB, twists)
    sm = RuckigSmoother(COB, SmoothingSettings(icm="estimate"))
    state = WheelState.at_rest(COB)
    sm.reset(state)
    icm_in = np.asarray(twist_to_icm(twists[-1], COB.d_max))
    signed = np.array([-icm_in[0], icm_in[1] + np.pi, -icm_in[2]])  # the same motion, rho < 0
    for k in range(len(steer) - 1):
        sm.step(Setpoint(steer[k], speed[k], icm_in, Mode.FALLBACK, 1.5, {"x": 1}), state)
    out = sm.step(Setpoint(steer[-1], speed[-1], signed, Mode.FALLBACK, 1.5, {"x": 1}), state)
    assert out.mode == Mode.FALLBACK and out.solve_ms == 1.5 and out.info["x"] == 1
    assert set(out.info["smoothing"]) == {
        "result",
        "duration",
        "replan",
        "fallback",
        "hold",
        "clipped",
        "ms",
    }
    assert out.icm[0] < 0  # the controller's sign of rho is kept
    np.testing.assert_allclose(icm_to_twist(out.icm, COB.d_max), twists[-1], atol=1e-9)

    keep = RuckigSmoother(COB)
    keep.reset(state)
    got = keep.step(Setpoint(steer[0], speed[0], signed), state)
    np.testing.assert_array_equal(got.icm, signed)


def test_settings_repr_stats_and_misuse() -> None:
    sm = RuckigSmoother(COB, SmoothingSettings(synchronize="phase", rest_plan=False))
    assert "phase" in repr(sm) and sm.settings()["synchronize"] == "phase"
    with pytest.raises(RuntimeError):
        sm.step(Setpoint(np.zeros(4), np.zeros(4), np.zeros(3)), WheelState.at_rest(COB))
    sm.reset(WheelState.at_rest(COB))
    with pytest.raises(ValueError, match="shape"):
        sm.step(Setpoint(np.zeros(3), np.zeros(4), np.zeros(3)), WheelState.at_rest(COB))
    with pytest.raises(ValueError, match="finite"):
        sm.reset(WheelState(np.full(4, np.nan), np.zeros(4), np.zeros(4), np.zeros(4)))
    sm.step(Setpoint(np.zeros(4), np.zeros(4), np.zeros(3)), WheelState.at_rest(COB))
    assert sm.stats.steps == 1 and sm.stats.step_ms.shape == (1,)
    sm.reset(WheelState.at_rest(COB))
    assert sm.stats.steps == 0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"synchronize": "always"},
        {"grouping": "both"},
        {"icm": "fit"},
        {"estimate": "linear"},
        {"rest_plan": 1},
    ],
)
def test_bad_settings_are_refused(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        SmoothingSettings(**kwargs)


# --------------------------------------------------------------------------- own fallback
def test_jerk_limited_step_keeps_a_safe_state_safe_and_reaches_its_target() -> None:
    rng = np.random.default_rng(3)
    n = 100
    vmax = rng.uniform(0.5, 10, n)
    amax = rng.uniform(1, 40, n)
    jmax = rng.uniform(5, 400, n)
    v = rng.uniform(-1, 1, n) * vmax
    a = rng.uniform(-1, 1, n) * np.minimum(amax, np.sqrt(2 * jmax * (vmax - np.abs(v))))
    p = rng.uniform(-5, 5, n)
    tp = rng.uniform(-5, 5, n)
    tv = rng.uniform(-1.5, 1.5, n) * vmax
    pos = rng.random(n) < 0.5
    tv = np.where(pos, 0.0, tv)
    for _ in range(1500):
        p1, v1, a1 = jerk_limited_step(p, v, a, tp, tv, pos, vmax, amax, jmax, DT)
        assert np.all(np.abs(a1 - a) <= jmax * DT * (1 + 1e-9))
        assert np.all(np.abs(a1) <= amax * (1 + 1e-9))
        assert np.all(np.abs(v1) <= vmax * (1 + 1e-9))
        assert np.all(np.abs((p1 - p) / DT) <= vmax * (1 + 1e-9))
        p, v, a = p1, v1, a1
    # Converged, up to a chatter of a fraction of one period's acceleration step.
    assert np.all(np.abs(v - np.clip(tv, -vmax, vmax))[~pos] <= amax[~pos] * DT)
    assert np.all(np.abs(p - tp)[pos] <= 5e-3)


def test_jerk_limited_step_treats_a_nan_target_as_stop() -> None:
    one = np.ones(1)
    p, v, a = jerk_limited_step(
        one, 0.5 * one, 0 * one, np.full(1, np.nan), one, one > 0, one, 5 * one, 50 * one, DT
    )
    assert np.all(np.isfinite([p, v, a])) and v[0] < 0.5


# --------------------------------------------------------------------------- the benchmark
@pytest.mark.integration
def test_bench_smoothing_quick_runs() -> None:
    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_smoothing.py"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    done = subprocess.run(
        [sys.executable, str(script), "--quick"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "median ms" in done.stdout and "Slip added" in done.stdout
