"""The closed-loop simulator: exact execution of feasible setpoints, saturation, safe stop."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from icmplan import InputError, Platform
from icmplan.controllers import Mode, Setpoint, WheelState, make_controller
from icmplan.kinematics import integrate_poses, twist_to_icm, wheel_setpoints
from icmplan.runfile import summarize
from icmplan.sim import WheelModules, safe_stop, simulate

COB = Platform.care_o_bot_3()
DT = COB.dt


# --------------------------------------------------------------------------- factories
def smooth_command(duration: float = 10.0) -> np.ndarray:
    """A slow curve that every limit allows, starting from rest with wheels along +x.

    Every component ramps in with a smoothstep over 2 s; vy and omega also start as sines, so
    the steering angles leave 0 continuously.
    """
    t = np.arange(round(duration / DT)) * DT
    ramp = np.where(t < 2.0, 0.5 - 0.5 * np.cos(np.pi * t / 2.0), 1.0)
    return np.stack(
        [0.2 * ramp, 0.15 * np.sin(0.4 * t) * ramp, 0.3 * np.sin(0.25 * t) * ramp], axis=1
    )


def hold(twist: Any, n: int) -> np.ndarray:
    return np.tile(np.asarray(twist, dtype=float), (n, 1))


class Scripted:
    """A controller that sends prescribed setpoints, row k at step k (for the plant tests)."""

    name = "scripted"
    preview_steps = 0

    def __init__(self, steer: np.ndarray, speed: np.ndarray) -> None:
        self.steer, self.speed = steer, speed
        self.k = 0

    def reset(self, state: WheelState) -> None:
        self.k = 0

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: Any = None
    ) -> Setpoint:
        k = self.k
        self.k += 1
        return Setpoint(self.steer[k].copy(), self.speed[k].copy(), np.zeros(3), Mode.OTHER)

    def settings(self) -> dict[str, Any]:
        return {}


class Recorder:
    """Raw mapping that records what the simulator hands it."""

    name = "recorder"

    def __init__(self, preview_steps: int = 0, solve_ms: float = 0.0) -> None:
        self.preview_steps = preview_steps
        self.solve_ms = solve_ms
        self.calls: list[tuple[float, np.ndarray, Any]] = []
        self.resets = 0

    def reset(self, state: WheelState) -> None:
        self.resets += 1

    def step(
        self, t: float, command: np.ndarray, state: WheelState, preview: Any = None
    ) -> Setpoint:
        self.calls.append((t, command.copy(), None if preview is None else preview.copy()))
        steer, speed = wheel_setpoints(COB, twist_to_icm(command, COB.d_max), state.steer)
        return Setpoint(steer, speed, twist_to_icm(command, COB.d_max), Mode.OTHER, self.solve_ms)

    def settings(self) -> dict[str, Any]:
        return {"preview_steps": self.preview_steps}


def feasible_steer_sequence(n: int, w: int) -> np.ndarray:
    """Steering setpoints from rest: bang-bang at exactly the acceleration limit, then a sine
    whose rate and acceleration stay inside the limits, different on every wheel."""
    a = COB.limits.steer_accel
    seq = np.zeros((n, w))
    rate = np.zeros(w)
    s = np.zeros(w)
    for k in range(n):
        if k < 10:
            rate = rate + a * DT  # +40 rad/s² for 10 periods: 8 rad/s
        elif k < 20:
            rate = rate - a * DT
        else:
            rate = 3.0 * np.sin(0.05 * (k - 20) * np.arange(1, w + 1))
        s = s + rate * DT
        seq[k] = s
    return seq


# --------------------------------------------------------------------------- exact execution
def test_ideal_controller_reproduces_the_commanded_path() -> None:
    cmd = smooth_command(10.0)
    run = simulate(COB, cmd, make_controller("raw", COB))
    assert summarize(run)["violations"] == 0
    np.testing.assert_array_equal(run.steer_actual, run.steer)
    np.testing.assert_array_equal(run.speed_actual, run.wheel_speed)
    expected = integrate_poses(cmd, DT)
    assert np.max(np.hypot(*(run.pose[:, :2] - expected[:, :2]).T)) < 1e-6
    assert np.max(np.abs(run.pose[:, 2] - expected[:, 2])) < 1e-6
    assert np.max(run.slip) < 1e-12
    np.testing.assert_allclose(run.twist, cmd, atol=1e-12)


def test_feasible_setpoints_are_executed_exactly() -> None:
    n, w = 200, COB.n_wheels
    steer = feasible_steer_sequence(n, w)
    speed = np.outer(np.minimum(np.arange(n) * DT * 1.9, 0.9), np.ones(w))
    modules = WheelModules.at_rest(COB)
    for k in range(n):
        modules.step(steer[k], speed[k])
        assert np.array_equal(modules.steer, steer[k]), k
        assert np.array_equal(modules.speed, speed[k]), k
    run = simulate(COB, np.zeros((n, 3)), Scripted(steer, speed))
    np.testing.assert_array_equal(run.steer_actual, steer)
    np.testing.assert_array_equal(run.speed_actual, speed)
    assert summarize(run)["violations"] == 0
    assert summarize(run)["peak_steer_accel"] == pytest.approx(COB.limits.steer_accel)


def test_row0_rates_are_taken_from_the_initial_state() -> None:
    init = np.array([0.1, -0.2, 0.3, 0.0])
    steer = init + np.array([[0.01, 0.0, -0.01, 0.005], [0.02, 0.0, -0.02, 0.01]])
    speed = np.array([[0.02] * 4, [0.05] * 4])
    run = simulate(COB, np.zeros((2, 3)), Scripted(steer, speed), initial_steer=init)
    np.testing.assert_allclose(run.steer_rate[0], (steer[0] - init) / DT)
    np.testing.assert_allclose(run.steer_accel[0], run.steer_rate[0] / DT)
    np.testing.assert_allclose(run.steer_accel[1], (run.steer_rate[1] - run.steer_rate[0]) / DT)
    np.testing.assert_allclose(run.wheel_accel[0], speed[0] / DT)
    np.testing.assert_allclose(run.wheel_accel[1], (speed[1] - speed[0]) / DT)
    np.testing.assert_array_equal(run.steer_init, init)


# --------------------------------------------------------------------------- saturation
def module_rates(run: Any) -> tuple[np.ndarray, np.ndarray]:
    s = np.vstack([run.steer_init[None, :], run.steer_actual])
    rate = np.diff(s, axis=0) / DT
    accel = np.diff(np.vstack([np.zeros((1, rate.shape[1])), rate]), axis=0) / DT
    return rate, accel


def test_a_module_asked_for_too_much_saturates_and_the_wheels_slip() -> None:
    # From rest along +x, a step to moving left while turning: the wheels must turn by 70-110°
    # (each by a different angle), which the raw controller asks for in one period.
    run = simulate(COB, hold([0.0, 0.2, 0.3], 150), make_controller("raw", COB))
    s = summarize(run)
    assert s["violations_steer_rate"] >= 1 and s["violations_wheel_accel"] >= 1
    rate, accel = module_rates(run)
    lim = COB.limits
    assert np.max(np.abs(rate)) <= lim.steer_rate * (1 + 1e-9)
    assert np.max(np.abs(accel)) <= lim.steer_accel * (1 + 1e-9)
    assert np.max(np.abs(np.diff(run.speed_actual, axis=0))) <= lim.drive_accel * DT * (1 + 1e-9)
    assert np.max(np.abs(run.steer_actual[5] - run.steer[5])) > 0.5  # lagging behind
    assert np.max(run.slip) > 1e-2  # wheels at intermediate angles disagree
    # ... and they catch up: at the end the modules are on their setpoints and agree again.
    np.testing.assert_allclose(run.steer_actual[-1], run.steer[-1], atol=1e-9)
    assert run.slip[-1] < 1e-9


def test_a_saturated_module_brakes_in_time_and_does_not_overshoot() -> None:
    targets = np.array([1.5, -2.5, 0.3, 3.0])
    modules = WheelModules.at_rest(COB)
    path = []
    for _ in range(150):
        modules.step(targets, np.zeros(4))
        path.append(modules.steer.copy())
    p = np.array(path)
    assert np.all(np.abs(p) <= np.abs(targets) + 1e-9)  # never past the target
    assert np.all(np.diff(p * np.sign(targets), axis=0) >= -1e-12)  # monotone approach
    np.testing.assert_allclose(p[-1], targets, atol=1e-12)
    rate = np.diff(np.vstack([np.zeros(4), p]), axis=0) / DT
    assert np.max(np.abs(rate)) == pytest.approx(COB.limits.steer_rate)  # reaches the limit


def test_a_lagging_module_catches_up_with_a_moving_setpoint() -> None:
    n = 200
    steer = np.outer(1.0 + 2.0 * np.arange(n) * DT, np.ones(4))  # a jump, then 2 rad/s
    modules = WheelModules.at_rest(COB)
    for k in range(n):
        modules.step(steer[k], np.zeros(4))
    np.testing.assert_allclose(modules.steer, steer[-1], atol=1e-9)
    np.testing.assert_allclose(modules.steer_rate, 2.0, atol=1e-6)


# --------------------------------------------------------------------------- bad commands
def test_nan_command_brings_the_base_to_a_safe_standstill() -> None:
    cmd = hold([0.3, 0.0, 0.2], 300)
    cmd[:50] *= np.linspace(0.0, 1.0, 50)[:, None]
    cmd[150:] = np.nan
    cmd[200, 1] = np.inf
    run = simulate(COB, cmd, make_controller("pid", COB))
    for key, arr in run.arrays().items():
        if key != "cmd_raw":
            assert np.all(np.isfinite(arr)), key
    s = summarize(run)
    assert s["nan_steps"] == 150 and run.meta["nan_steps"] == 150
    assert np.all(run.mode[150:] == 2)
    assert s["violations"] == 0
    assert s["peak_wheel_accel"] <= COB.limits.drive_accel * (1 + 1e-9)
    assert np.max(run.slip) < 1e-12  # the wheels keep agreeing while they stop
    moving = np.abs(run.wheel_speed[149]).max()
    assert moving > 0.2
    stop_steps = int(np.ceil(moving / (COB.limits.drive_accel * DT)))
    assert np.all(run.wheel_speed[150 + stop_steps :] == 0.0)
    np.testing.assert_array_equal(run.steer[150:], np.broadcast_to(run.steer[149], (150, 4)))
    np.testing.assert_array_equal(run.cmd[150:], 0.0)


def test_after_a_nan_stretch_the_controller_resumes_from_the_wheel_state() -> None:
    cmd = hold([0.3, 0.0, 0.0], 200)
    cmd[:30] *= np.linspace(0.0, 1.0, 30)[:, None]
    cmd[60:70] = np.nan
    rec = Recorder()
    run = simulate(COB, cmd, rec)
    assert rec.resets == 2  # at the start and when finite commands resume
    assert len(rec.calls) == 190
    assert run.meta["nan_steps"] == 10
    assert summarize(run)["nan_steps"] == 10


def test_safe_stop_brakes_a_turning_wheel_within_limits() -> None:
    state = WheelState(np.zeros(4), np.array([5.0, -2.0, 1.0, 0.0]), np.full(4, 0.5), np.zeros(4))
    sp = safe_stop(COB, state)
    rate = (sp.steer - state.steer) / DT
    assert np.max(np.abs(rate - state.steer_rate)) <= COB.limits.steer_accel * DT * (1 + 1e-12)
    np.testing.assert_allclose(rate / state.steer_rate[:3].max(), rate / 5.0)  # common factor
    assert np.max(np.abs(state.speed - sp.speed)) == pytest.approx(COB.limits.drive_accel * DT)


def test_a_controller_emitting_nan_is_replaced_by_a_safe_stop() -> None:
    steer = np.zeros((20, 4))
    speed = np.full((20, 4), 0.01)
    speed[10] = np.nan
    run = simulate(COB, np.zeros((20, 3)), Scripted(steer, speed))
    assert np.all(np.isfinite(run.wheel_speed))
    assert run.meta["bad_setpoints"] == 1 and run.mode[10] == 2


def test_commands_beyond_the_limits_are_scaled_and_counted() -> None:
    cmd = hold([2.2, 0.0, 0.0], 10)
    cmd[5:] = [0.5, 0.0, 3.6]
    rec = Recorder()
    run = simulate(COB, cmd, rec)
    assert run.meta["scaled_steps"] == 10 and summarize(run)["scaled_steps"] == 10
    np.testing.assert_allclose(run.cmd[0], [1.1, 0.0, 0.0])
    np.testing.assert_allclose(run.cmd[5], [0.25, 0.0, 1.8])
    np.testing.assert_array_equal(run.cmd_raw, cmd)
    np.testing.assert_allclose(rec.calls[0][1], [1.1, 0.0, 0.0])


@pytest.mark.parametrize(
    "commands", [np.zeros((5, 2)), np.zeros((0, 3)), np.zeros(3), [[0.0, 0.0]]]
)
def test_commands_of_the_wrong_shape_are_refused(commands: Any) -> None:
    with pytest.raises(InputError, match="commands"):
        simulate(COB, commands, make_controller("raw", COB))


def test_initial_steer_of_the_wrong_size_is_refused() -> None:
    with pytest.raises(InputError, match="initial_steer"):
        simulate(COB, np.zeros((3, 3)), make_controller("raw", COB), initial_steer=[0.0, 1.0])


# --------------------------------------------------------------------------- plumbing
def test_preview_windows_are_clamped_padded_and_start_with_the_command() -> None:
    cmd = np.array([[0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0], [np.nan, 0, 0], [0.5, 0, 0]])
    plan = cmd.copy()
    plan[1, 0] = 5.0
    rec = Recorder(preview_steps=3)
    simulate(COB, cmd, rec, preview=plan)
    windows = [c[2] for c in rec.calls]
    assert [w.shape for w in windows] == [(3, 3)] * 4  # row 3 (NaN) goes to the safe stop
    np.testing.assert_allclose(windows[0][:, 0], [0.1, 1.1, 0.3])  # clamped
    np.testing.assert_allclose(windows[2][:, 0], [0.3, 0.0, 0.5])  # NaN previews as a stop
    np.testing.assert_allclose(windows[3][:, 0], [0.5, 0.5, 0.5])  # padded with the last row
    rec0 = Recorder(preview_steps=0)
    simulate(COB, cmd, rec0)
    assert all(c[2] is None for c in rec0.calls)


def test_solve_time_is_measured_unless_the_controller_reports_it() -> None:
    run = simulate(COB, np.zeros((5, 3)), Recorder(solve_ms=0.0))
    assert np.all(run.solve_ms > 0.0)
    run = simulate(COB, np.zeros((5, 3)), Recorder(solve_ms=42.0))
    np.testing.assert_array_equal(run.solve_ms, 42.0)


def test_progress_smoother_and_meta() -> None:
    seen: list[tuple[int, int]] = []

    class Halve:
        def __init__(self) -> None:
            self.resets = 0

        def reset(self, state: WheelState) -> None:
            self.resets += 1

        def step(self, sp: Setpoint, state: WheelState) -> Setpoint:
            return Setpoint(sp.steer, 0.5 * sp.speed, sp.icm, sp.mode, sp.solve_ms)

    smoother = Halve()
    cmd = hold([0.1, 0.0, 0.0], 7)
    run = simulate(
        COB,
        cmd,
        make_controller("raw", COB),
        smoother=smoother,
        scenario="s",
        progress=lambda k, n: seen.append((k, n)),
    )
    assert seen == [(k, 7) for k in range(1, 8)]
    assert smoother.resets == 1
    np.testing.assert_allclose(run.wheel_speed, 0.05)
    meta = run.meta
    assert meta["scenario"] == "s" and meta["controller"] == {"name": "raw", "settings": {}}
    assert meta["platform"] == COB.to_dict() and meta["limits"]["steer_rate"] == 10.0
    assert meta["smoother"]["name"] == "Halve" and meta["dt"] == DT
    assert isinstance(meta["icmplan"], str)


def test_no_controller_sees_the_future_unless_asked() -> None:
    """SPEC §6: without a preview the window holds the current command; ``preview=True``
    hands over the commands themselves."""
    cmd = np.array([[0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]])
    rec = Recorder(preview_steps=2)
    simulate(COB, cmd, rec)
    for k, (_, _c, window) in enumerate(rec.calls):
        np.testing.assert_allclose(window, np.tile(cmd[k], (2, 1)))
    rec = Recorder(preview_steps=2)
    simulate(COB, cmd, rec, preview=True)
    np.testing.assert_allclose(rec.calls[0][2][:, 0], [0.1, 0.2])


def test_the_run_records_the_controllers_setpoints_before_smoothing(tmp_path: Any) -> None:
    from icmplan.runfile import load_run
    from icmplan.smoothing import RuckigSmoother

    cmd = hold([0.0, 0.6, 0.0], 30)  # a sideways step from rest: the smoother must reshape it
    run = simulate(COB, cmd, make_controller("raw", COB), smoother=RuckigSmoother(COB))
    assert run.ctrl_steer is not None and run.ctrl_speed is not None
    raw = simulate(COB, cmd, make_controller("raw", COB))
    np.testing.assert_array_equal(raw.ctrl_steer, raw.steer)  # no smoother: the same
    assert np.max(np.abs(run.ctrl_steer - run.steer)) > 1e-3  # what the smoother changed
    path = tmp_path / "run.npz"
    run.save(path)
    back = load_run(path)
    np.testing.assert_array_equal(back.ctrl_steer, run.ctrl_steer)
    np.testing.assert_array_equal(back.ctrl_speed, run.ctrl_speed)
    # an older run file without the keys still loads
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if not k.startswith("ctrl_")}
    np.savez(tmp_path / "old.npz", **old)
    assert load_run(tmp_path / "old.npz").ctrl_steer is None
