"""The non-optimising controllers: raw, cartesian, spherical (baselines) and the paper's PID."""

from __future__ import annotations

import math
import sys
import types
from typing import Any

import numpy as np
import pytest
from conftest import random_platform

from icmplan import InputError, Platform
from icmplan.controllers import (
    CONTROLLER_NAMES,
    CartesianController,
    Controller,
    FilterSettings,
    PIDController,
    PIDGains,
    PIDSettings,
    RawController,
    SphericalController,
    WheelState,
    make_controller,
)
from icmplan.controllers.baselines import icm_from_state, wrap_angle
from icmplan.kinematics import icm_to_twist, twist_to_icm, wheel_setpoints
from icmplan.runfile import summarize
from icmplan.sim import simulate

COB = Platform.care_o_bot_3()
DT = COB.dt
REST = WheelState.at_rest(COB)


# --------------------------------------------------------------------------- factories
def drive(ctrl: Controller, icms: Any, state: WheelState = REST) -> np.ndarray:
    """Feed commands given as spherical ICMs (rows) to ``ctrl``; its output ICMs, (n, 3)."""
    ctrl.reset(state)
    out = []
    for icm in np.asarray(icms, dtype=float):
        out.append(ctrl.step(0.0, icm_to_twist(icm, COB.d_max), state).icm)
    return np.array(out)


def steps(*segments: tuple[int, Any]) -> np.ndarray:
    """Rows of ICM commands: ``(count, icm)`` segments one after another."""
    return np.vstack([np.tile(np.asarray(icm, dtype=float), (k, 1)) for k, icm in segments])


def settling_time(x: np.ndarray, target: float, tol: float) -> float:
    """Time after which ``x`` stays within ``tol`` of ``target``, s."""
    outside = np.nonzero(np.abs(x - target) > tol)[0]
    return (outside[-1] + 1) * DT if outside.size else 0.0


def fig10_command(duration: float = 12.0) -> np.ndarray:
    """Paper Fig. 10 style, from rest: rotation and translation switched on and off in turn, so
    each passes through zero while the other is non-zero (omega 0.5 on [1, 4) s and −0.5 on
    [6, 10) s, vx 0.3 m/s on [2.5, 8.5) s)."""
    t = np.arange(round(duration / DT)) * DT
    vx = np.where((t >= 2.5) & (t < 8.5), 0.3, 0.0)
    w = np.where((t >= 1.0) & (t < 4.0), 0.5, 0.0) + np.where((t >= 6.0) & (t < 10.0), -0.5, 0.0)
    return np.stack([vx, np.zeros_like(t), w], axis=1)


# --------------------------------------------------------------------------- raw
def test_raw_is_the_superposition_of_the_command() -> None:
    rng = np.random.default_rng(3)
    ctrl = RawController(COB)
    for _ in range(20):
        cmd = rng.uniform(-0.5, 0.5, 3)
        state = WheelState(rng.uniform(-4, 4, 4), np.zeros(4), np.zeros(4), np.zeros(4))
        sp = ctrl.step(0.0, cmd, state)
        steer, speed = wheel_setpoints(COB, twist_to_icm(cmd, COB.d_max), state.steer)
        np.testing.assert_array_equal(sp.steer, steer)
        np.testing.assert_array_equal(sp.speed, speed)
        np.testing.assert_allclose(sp.icm, twist_to_icm(cmd, COB.d_max))


# --------------------------------------------------------------------------- cartesian
def test_cartesian_is_a_first_order_low_pass_of_the_twist() -> None:
    tau = 0.4
    ctrl = CartesianController(COB, FilterSettings(tau))
    ctrl.reset(REST)
    cmd = np.array([0.3, -0.1, 0.5])
    k = round(tau / DT)
    for _ in range(k):
        sp = ctrl.step(0.0, cmd, REST)
    np.testing.assert_allclose(icm_to_twist(sp.icm, COB.d_max), (1 - math.exp(-1)) * cmd)


def test_low_pass_settings_are_checked() -> None:
    for bad in (0.0, -1.0, math.nan, "1"):
        with pytest.raises(InputError, match="tau"):
            FilterSettings(bad)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- spherical
def test_spherical_filters_each_coordinate() -> None:
    tau = FilterSettings().tau
    out = drive(SphericalController(COB), steps((round(tau / DT), [0.4, 0.7, 0.3])))
    a = 1 - math.exp(-1)
    np.testing.assert_allclose(out[-1], [0.4 * a, 0.7 * a, 0.3 * a], rtol=1e-9)


def test_spherical_phi_crossing_pi_goes_the_short_way() -> None:
    out = drive(SphericalController(COB), steps((400, [0.3, 3.0, 0.0]), (400, [0.3, -3.0, 0.0])))
    phi = np.unwrap(out[:, 1])
    assert phi[-1] == pytest.approx(2 * math.pi - 3.0, abs=1e-3)  # -3.0 reached via +pi
    assert np.min(phi[400:]) >= phi[399] - 1e-12  # never turned back through 0


def test_spherical_holds_undefined_angles() -> None:
    ctrl = SphericalController(COB)
    out = drive(ctrl, steps((200, [0.3, 1.0, 0.4]), (300, [0.0, 0.0, 0.0])))
    np.testing.assert_allclose(out[200:, 1:], np.broadcast_to(out[199, 1:], (300, 2)))
    assert out[-1, 0] < 0.01 * out[199, 0]  # rho decays
    out = drive(ctrl, steps((200, [0.3, 1.0, 0.4]), (300, [0.3, 0.0, math.pi / 2])))
    np.testing.assert_allclose(out[200:, 1], out[199, 1])  # pure rotation: phi kept
    assert out[-1, 2] > 1.5


def test_filters_start_from_the_wheel_state() -> None:
    # Wheels steered to 90° at rest: a filter must not first steer them back to 0.
    state = WheelState.at_rest(COB, math.pi / 2)
    icm = icm_from_state(COB, state)
    assert icm[0] == 0.0 and icm[1] == pytest.approx(math.pi / 2) and icm[2] == pytest.approx(0)
    for ctrl in (SphericalController(COB), PIDController(COB)):
        ctrl.reset(state)
        sp = ctrl.step(0.0, np.array([0.0, 0.3, 0.0]), state)
        np.testing.assert_allclose(sp.steer, math.pi / 2, atol=1e-12)


def test_icm_from_state_at_rest_recovers_the_direction_the_wheels_allow() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        plat = random_platform(rng, max_offset=0.0)
        icm = np.array([1.0, rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5)])
        steer, _ = wheel_setpoints(plat, icm, rng.uniform(-3, 3, plat.n_wheels))
        got = icm_from_state(plat, WheelState.at_rest(plat, steer))
        same = np.allclose(icm_to_twist(np.r_[1.0, got[1:]], 1.0), icm_to_twist(icm, 1.0))
        flipped = np.allclose(icm_to_twist(np.r_[-1.0, got[1:]], 1.0), icm_to_twist(icm, 1.0))
        assert got[0] == 0.0 and (same or flipped)


# --------------------------------------------------------------------------- the paper's headline
def test_fig10_spherical_steers_far_slower_than_cartesian_and_raw() -> None:
    """Paper §V-B: filtering the spherical ICM gives a peak steering rate 10× below that of the
    Cartesian-filtered command and about 40× below the raw one (we get 25× and 39×)."""
    cmd = fig10_command()
    peak = {
        name: summarize(simulate(COB, cmd, make_controller(name, COB)))["peak_steer_rate"]
        for name in ("raw", "cartesian", "spherical", "pid")
    }
    assert peak["cartesian"] >= 10 * peak["spherical"]
    assert peak["raw"] >= 30 * peak["spherical"]
    assert peak["pid"] < COB.limits.steer_rate / 2


# --------------------------------------------------------------------------- pid
@pytest.mark.parametrize(
    ("before", "after", "coord"),
    [
        ([0.0, 0.0, 0.0], [0.4, 0.0, 0.0], 0),
        ([0.3, 0.0, 0.0], [0.3, 1.2, 0.0], 1),
        ([0.3, 0.0, 0.0], [0.3, 0.0, 0.8], 2),
        ([0.3, 0.0, 0.8], [0.3, 0.0, -0.8], 2),
    ],
)
def test_pid_step_responses_settle_without_overshoot(before: Any, after: Any, coord: int) -> None:
    out = drive(PIDController(COB), steps((150, before), (150, after)))[150:, coord]
    target, start = after[coord], out[0]
    size = abs(target - start)
    assert settling_time(out, target, 0.02 * size) < 1.6  # bandwidth 4 rad/s, critically damped
    overshoot = (out - target) * np.sign(target - start)
    assert np.max(overshoot) < 1e-3 * size
    np.testing.assert_allclose(out[-1], target, atol=1e-3 * size)


def test_pid_other_coordinates_are_untouched_by_a_step() -> None:
    out = drive(PIDController(COB), steps((250, [0.3, 0.0, 0.0]), (150, [0.3, 1.2, 0.0])))
    np.testing.assert_allclose(out[250:, 0], 0.3, atol=1e-5)
    np.testing.assert_allclose(out[150:, 2], 0.0)


def test_pid_phi_crossing_pi_goes_the_short_way() -> None:
    out = drive(PIDController(COB), steps((300, [0.3, 3.0, 0.0]), (300, [0.3, -3.0, 0.0])))
    phi = np.unwrap(out[:, 1])
    assert phi[-1] == pytest.approx(2 * math.pi - 3.0, abs=1e-3)
    assert np.min(phi[300:]) >= phi[299] - 1e-9


def test_pid_holds_undefined_angles() -> None:
    out = drive(PIDController(COB), steps((200, [0.3, 1.0, 0.4]), (150, [0.0, 0.0, 0.0])))
    assert np.ptp(out[200:, 1]) < 1e-3 and np.ptp(out[200:, 2]) < 1e-3
    assert out[-1, 0] < 1e-3
    out = drive(PIDController(COB), steps((200, [0.3, 1.0, 0.4]), (150, [0.2, 0.0, math.pi / 2])))
    assert np.ptp(out[200:, 1]) < 1e-3
    assert out[-1, 2] == pytest.approx(math.pi / 2, abs=1e-3)


def test_pid_does_not_steer_on_noise_around_a_zero_command() -> None:
    rng = np.random.default_rng(7)
    cmd = rng.normal(0.0, [0.003, 0.003, 0.01], (400, 3))
    s = summarize(simulate(COB, cmd, make_controller("pid", COB)))
    assert s["peak_steer_rate"] < 1.0 and s["violations"] == 0
    # The paper's spherical filter follows the angles of the noise (hold_speed 1e-6) ...
    assert summarize(simulate(COB, cmd, make_controller("spherical", COB)))["violations"] > 0
    # ... unless told to hold them below 2 cm/s.
    held = make_controller("spherical", COB, hold_speed=0.02)
    assert summarize(simulate(COB, cmd, held))["peak_steer_rate"] < 1.0


def test_pid_rate_limit_is_the_anti_windup() -> None:
    gains = PIDGains.critically_damped(10.0, rate_limit=1.0)
    ctrl = PIDController(COB, PIDSettings(phi=gains))
    out = drive(ctrl, steps((100, [0.3, 0.0, 0.0]), (300, [0.3, 2.5, 0.0])))
    rate = np.diff(np.unwrap(out[:, 1])) / DT
    assert np.max(np.abs(rate)) <= 1.0 + 1e-9
    assert np.max(np.unwrap(out[:, 1])) <= 2.5 + 1e-3  # no windup overshoot
    assert out[-1, 1] == pytest.approx(2.5, abs=1e-3)


def test_pid_sync_reseeds_the_output_without_a_bump() -> None:
    pid = PIDController(COB)
    pid.reset(REST)
    cmd = icm_to_twist(np.array([0.3, 0.5, 0.2]), COB.d_max)
    for k in range(30):  # an optimiser moving the ICM at a steady rate, PID stepped alongside
        pid.step(k * DT, cmd, REST)
        pid.sync([0.2, 0.1 + 0.01 * k, 0.05])
    np.testing.assert_allclose(pid.icm, [0.2, 0.39, 0.05])
    np.testing.assert_allclose(pid.icm_rate, [0.0, 0.5, 0.0], atol=1e-9)
    before = pid.icm
    pid.step(30 * DT, cmd, REST)
    assert np.max(np.abs(pid.icm - before)) < 0.02  # continues from the synced output
    pid.sync([-0.2, 0.0, 0.3])  # negative rho: the same twist, rho >= 0
    np.testing.assert_allclose(
        icm_to_twist(pid.icm, 1.0), icm_to_twist([-0.2, 0.0, 0.3], 1.0), atol=1e-12
    )
    np.testing.assert_array_equal(pid.icm_rate[1:], 0.0)  # the angles jumped, not the motion
    pid.sync([np.nan, 0.0, 0.0])  # ignored
    assert np.all(np.isfinite(pid.icm))


def test_pid_is_deterministic() -> None:
    cmd = fig10_command(6.0)
    a = simulate(COB, cmd, make_controller("pid", COB))
    b = simulate(COB, cmd, make_controller("pid", COB))
    np.testing.assert_array_equal(a.steer, b.steer)
    np.testing.assert_array_equal(a.wheel_speed, b.wheel_speed)


def test_pid_gains_are_checked() -> None:
    with pytest.raises(InputError, match="kp"):
        PIDGains(kp=-1.0, ki=1.0)
    with pytest.raises(InputError, match="both"):
        PIDGains(kp=0.0, ki=0.0)
    with pytest.raises(InputError, match="unknown key 'kx'"):
        PIDSettings(rho={"kx": 1.0})  # type: ignore[arg-type]
    s = PIDSettings(rho={"kp": 2.0, "ki": 1.0})  # type: ignore[arg-type]
    assert s.rho == PIDGains(2.0, 1.0)


# --------------------------------------------------------------------------- all of them
@pytest.mark.parametrize("name", ["raw", "cartesian", "spherical", "pid"])
def test_controllers_keep_the_wheels_on_one_icm_and_never_emit_nan(name: str) -> None:
    rng = np.random.default_rng(11)
    cmd = np.repeat(rng.uniform(-0.6, 0.6, (12, 3)), 25, axis=0)
    cmd[100:130] = 0.0  # a standstill
    cmd[200:230, :2] = 0.0  # a pure rotation
    ctrl = make_controller(name, COB)
    run = simulate(COB, cmd, ctrl)
    for key, arr in run.arrays().items():
        assert np.all(np.isfinite(arr)), key
    # The setpoints themselves agree on one ICM (the modules may lag and slip).
    from icmplan.kinematics import estimate_twist

    _, residual = estimate_twist(COB, run.steer, run.wheel_speed)
    assert np.max(residual) < 1e-9
    assert name in repr(ctrl).lower() or type(ctrl).__name__ in repr(ctrl)
    assert isinstance(ctrl, Controller)


def test_make_controller_builds_by_name_with_settings() -> None:
    assert make_controller("raw", COB).name == "raw"
    c = make_controller("spherical", COB, tau=0.3)
    assert isinstance(c, SphericalController) and c.settings()["tau"] == 0.3
    p = make_controller("pid", COB, phi={"kp": 4.0, "ki": 4.0})
    assert isinstance(p, PIDController) and p.settings()["phi"]["kp"] == 4.0
    assert {"raw", "cartesian", "spherical", "pid", "mpc"} <= set(CONTROLLER_NAMES)


def test_make_controller_rejects_unknown_names_and_settings() -> None:
    with pytest.raises(InputError, match="known: raw, cartesian, spherical, pid, mpc"):
        make_controller("lqr", COB)
    with pytest.raises(InputError, match="cartesian"):
        make_controller("cartesian", COB, tua=0.3)
    with pytest.raises(InputError, match="raw"):
        make_controller("raw", COB, tau=0.3)


def test_make_controller_imports_the_mpc_lazily(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = types.ModuleType("icmplan.controllers.mpc")

    class MPCSettings:
        def __init__(self, horizon: int = 10) -> None:
            self.horizon = horizon

    class MPCController:
        name = "mpc"

        def __init__(self, platform: Platform, settings: MPCSettings) -> None:
            self.settings_ = settings

    fake.MPCSettings = MPCSettings  # type: ignore[attr-defined]
    fake.MPCController = MPCController  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "icmplan.controllers.mpc", fake)
    c: Any = make_controller("mpc", COB, horizon=7)
    assert c.name == "mpc" and c.settings_.horizon == 7
    with pytest.raises(InputError, match="mpc"):
        make_controller("mpc", COB, horizn=7)


def test_wrap_angle_maps_to_minus_pi_pi() -> None:
    a = np.array([-3 * math.pi, -math.pi, 0.0, math.pi, 3 * math.pi + 0.1])
    np.testing.assert_allclose(wrap_angle(a), [math.pi, math.pi, 0.0, math.pi, -math.pi + 0.1])
