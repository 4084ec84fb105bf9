"""The optimal-control problem against answers known independently (short horizons)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from conftest import random_platform

from icmplan import Platform, estimate_twist, wheel_setpoints
from icmplan.errors import InputError
from icmplan.kinematics import twist_to_icm
from icmplan.ocp import (
    OCP,
    SOLVE_LOCK,
    Guess,
    OCPSpec,
    Parametrisation,
    Weights,
    ipopt_receding,
)
from icmplan.state import WheelState


@pytest.fixture(scope="module")
def cob() -> Platform:
    return Platform.care_o_bot_3()


def moving_state(platform: Platform, twist: np.ndarray) -> WheelState:
    """Wheels set to ``twist`` and rolling steadily (rates zero)."""
    icm = twist_to_icm(np.asarray(twist, float), platform.d_max)
    steer, speed = wheel_setpoints(platform, icm, np.zeros(platform.n_wheels))
    w = platform.n_wheels
    return WheelState(np.asarray(steer), np.zeros(w), np.asarray(speed), np.zeros(w))


def test_feasible_command_is_tracked_exactly_with_no_active_constraint(cob: Platform) -> None:
    command = np.array([0.3, 0.1, 0.2])
    state = moving_state(cob, command)
    ocp = OCP(OCPSpec(cob, horizon=8))
    res = ocp.solve(state, np.tile(command, (8, 1)))
    assert res.success, res.status
    np.testing.assert_allclose(res.twist, np.tile(command, (8, 1)), atol=1e-7)
    np.testing.assert_allclose(res.steer, np.tile(state.steer, (8, 1)), atol=1e-7)
    np.testing.assert_allclose(res.steer_rate, 0.0, atol=1e-6)
    np.testing.assert_allclose(res.speed_rate, 0.0, atol=1e-6)
    # No constraint is active: all inequality multipliers vanish and every bound has slack.
    lim = cob.limits
    assert np.max(np.abs(res.speed)) < 0.9 * lim.drive_speed
    assert res.guess.lam_x is not None
    free = np.setdiff1d(np.arange(ocp.n_x), ocp.layout.slack.ravel())  # slacks are fixed at 0
    np.testing.assert_allclose(res.guess.lam_x[free], 0.0, atol=1e-6)
    assert res.cost == pytest.approx(0.0, abs=1e-10)


def test_solution_agrees_on_one_icm_and_respects_limits(cob: Platform) -> None:
    ocp = OCP(OCPSpec(cob, horizon=10))
    state = WheelState.at_rest(cob)
    res = ocp.solve(state, np.tile([0.4, 0.4, 0.8], (10, 1)))
    assert res.success, res.status
    _, slip = estimate_twist(cob, res.steer, res.speed)
    assert np.max(slip) < 1e-8
    lim = cob.limits
    tol = 1.0 + 1e-7
    assert np.max(np.abs(res.steer_rate)) <= lim.steer_rate * tol
    assert np.max(np.abs(res.steer_accel)) <= lim.steer_accel * tol
    assert np.max(np.abs(res.speed)) <= lim.drive_speed * tol
    assert np.max(np.abs(res.speed_rate)) <= lim.drive_accel * tol
    motor = res.speed + cob.radii * cob.comp_factors * res.steer_rate
    assert np.max(np.abs(motor)) <= lim.drive_speed * tol


def test_translation_step_gives_the_bang_bang_steering_profile(cob: Platform) -> None:
    """From rest with the wheels along +x, a sideways command turns every wheel by pi/2: at
    full steering acceleration, then full deceleration (the rate limit is not reached for
    pi/2 on Care-O-bot), arriving within two steps of the time-optimal bound."""
    n = 30
    ocp = OCP(OCPSpec(cob, horizon=n))
    res = ocp.solve(WheelState.at_rest(cob), np.tile([0.0, 0.3, 0.0], (n, 1)))
    assert res.success, res.status
    lim = cob.limits
    dt = cob.dt
    acc = res.steer_accel / lim.steer_accel
    # Pure translation: all wheels parallel, so one profile.
    np.testing.assert_allclose(res.steer, np.repeat(res.steer[:, :1], 4, axis=1), atol=1e-4)
    s = res.steer[:, 0]
    # Time-optimal discrete profile to pi/2: accelerate ~half the time, brake the other half.
    t_opt = 2.0 * math.sqrt((math.pi / 2) / lim.steer_accel)
    k_half = int(t_opt / 2 / dt)
    np.testing.assert_allclose(acc[: k_half - 1, 0], 1.0, atol=1e-6)
    assert np.all(acc[k_half + 1 : 2 * k_half - 1, 0] < -0.9)
    arrive = int(np.argmax(np.abs(s - math.pi / 2) < 0.01))
    assert arrive * dt <= 1.2 * t_opt
    assert np.max(s) < math.pi / 2 + 0.05  # the damping keeps the overshoot small


def test_an_option_ipopt_refuses_as_it_starts_is_an_input_error(cob: Platform) -> None:
    """IPOPT checks ``linear_solver`` only when it starts and returns Invalid_Option from every
    solve: an error naming the cause, not a failed solve."""
    ocp = OCP(OCPSpec(cob, horizon=3, options={"linear_solver": "ma57"}))
    with pytest.raises(InputError, match=r"refused an option.*Invalid_Option.*not HSL"):
        ocp.solve(WheelState.at_rest(cob), np.zeros((3, 3)))


def test_held_barrier_gives_a_feasible_near_optimum_inside_the_bounds(cob: Platform) -> None:
    """The MPC's IPOPT options (barrier parameter held at 1e-4) on the bang-bang problem:
    strictly inside the bounds, coordinated, the exact optimum's steering to 0.01 rad (the
    switch is smoothed: accelerations differ by up to 0.17 of the limit there), and a cost
    within 0.1 % of the exact optimum's (measured 0.086 %)."""
    n = 30
    cmds = np.tile([0.0, 0.3, 0.0], (n, 1))
    state = WheelState.at_rest(cob)
    exact = OCP(OCPSpec(cob, horizon=n)).solve(state, cmds)
    held = OCP(OCPSpec(cob, horizon=n, options=ipopt_receding(1e-4))).solve(state, cmds)
    assert exact.success and held.success, (exact.status, held.status)
    lim = cob.limits
    acc = held.steer_accel / lim.steer_accel
    assert np.max(np.abs(acc)) < 1.0  # strictly inside: the barrier's interior point
    np.testing.assert_allclose(acc, exact.steer_accel / lim.steer_accel, atol=0.2)
    np.testing.assert_allclose(held.steer, exact.steer, atol=0.01)
    _, slip = estimate_twist(cob, held.steer, held.speed)
    assert np.max(slip) < 1e-8
    assert 0.0 <= held.cost - exact.cost < 1e-3 * exact.cost
    with pytest.raises(ValueError, match="barrier"):
        ipopt_receding(0.0)


def test_reversing_keeps_the_wheels_and_passes_rho_through_zero(cob: Platform) -> None:
    n = 20
    state = moving_state(cob, np.array([0.3, 0.0, 0.0]))
    ocp = OCP(OCPSpec(cob, horizon=n))
    res = ocp.solve(state, np.tile([-0.3, 0.0, 0.0], (n, 1)))
    assert res.success, res.status
    # Cold-started, the optimiser may swing the wheels out a little and back (the reversed
    # command is a saddle of the tracking cost in the steering direction); in the closed loop,
    # warm-started, the shuttle steers less than 0.05 rad in total (tests/test_mpc.py).
    assert np.max(np.abs(res.steer - state.steer)) < 0.1
    np.testing.assert_allclose(res.steer[-1], state.steer, atol=2e-3)
    # The wheels' speeds (and signed rho) pass through zero instead.
    assert np.all(res.speed[0] > 0.0) and np.all(res.speed[-1] < 0.0)
    assert res.rho[0] * res.rho[-1] < 0.0
    assert np.max(np.abs(res.speed_rate)) <= cob.limits.drive_accel * (1 + 1e-7)


def test_pure_rotation_and_standstill_are_regular(cob: Platform) -> None:
    n = 10
    ocp = OCP(OCPSpec(cob, horizon=n))
    # Rotation in place from the wheels along +x: phi is undefined at the command.
    res = ocp.solve(WheelState.at_rest(cob), np.tile([0.0, 0.0, 1.0], (n, 1)))
    assert res.success, res.status
    # Standstill command from rest: nothing moves.
    res0 = ocp.solve(WheelState.at_rest(cob), np.zeros((n, 3)))
    assert res0.success, res0.status
    np.testing.assert_allclose(res0.steer, 0.0, atol=1e-9)
    np.testing.assert_allclose(res0.speed, 0.0, atol=1e-9)


def test_spherical_parametrisation_reaches_the_same_optimum(cob: Platform) -> None:
    n = 8
    state = moving_state(cob, np.array([0.3, 0.0, 0.0]))
    cmds = np.tile([0.25, 0.1, 0.3], (n, 1))
    a = OCP(OCPSpec(cob, horizon=n)).solve(state, cmds)
    b = OCP(OCPSpec(cob, horizon=n, parametrisation="spherical")).solve(state, cmds)
    assert a.success and b.success
    assert a.cost == pytest.approx(b.cost, rel=1e-5, abs=1e-9)
    np.testing.assert_allclose(a.steer, b.steer, atol=1e-5)


def test_failure_returns_a_result_instead_of_raising(cob: Platform) -> None:
    ocp = OCP(OCPSpec(cob, horizon=5, options={"max_iter": 0}))
    res = ocp.solve(WheelState.at_rest(cob), np.tile([0.5, 0.0, 0.0], (5, 1)))
    assert not res.success
    assert res.steer.shape == (5, 4) and res.icm.shape == (5, 3)
    assert "OCPResult(success=False" in repr(res)


def test_shift_moves_stages_and_continues_the_last_with_the_dynamics(cob: Platform) -> None:
    n = 8
    ocp = OCP(OCPSpec(cob, horizon=n, jerk=True))
    cmds = np.tile([0.3, 0.0, 0.0], (n, 1))
    cmds[-3:] = [0.0, 0.3, 0.3]  # the plan ends turning: nonzero steering rate and accel
    res = ocp.solve(WheelState.at_rest(cob), cmds)
    assert res.success, res.status
    assert np.max(np.abs(res.steer_accel[-1])) > 1.0
    g = ocp.shift(res.guess)
    ns = ocp.n_stage
    np.testing.assert_array_equal(g.x[: (n - 1) * ns], res.guess.x[ns:])
    assert g.lam_g is not None and len(g.lam_g) == ocp.n_g
    # The new last stage obeys the dynamics from the one before it (no gap for the solver)
    # at the accelerations of the one before (no jerk), within their bounds.
    dt, lim, lay = cob.dt, cob.limits, ocp.layout
    x = g.x
    r_prev, s_prev, v_prev = x[lay.rate[-2]], x[lay.steer[-2]], x[lay.speed[-2]]
    np.testing.assert_allclose(x[lay.alpha[-1]], x[lay.alpha[-2]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(x[lay.beta[-1]], x[lay.beta[-2]], rtol=0, atol=1e-12)
    r_new = r_prev + dt * lim.steer_accel * x[lay.alpha[-1]]
    np.testing.assert_allclose(x[lay.rate[-1]], r_new, atol=1e-12)
    np.testing.assert_allclose(x[lay.steer[-1]], s_prev + dt * r_new, atol=1e-12)
    v_new = v_prev + dt * lim.drive_accel * x[lay.beta[-1]]
    np.testing.assert_allclose(x[lay.speed[-1]], v_new, atol=1e-12)
    # Every row holds but the last stage's coordination rows, which its ICM (the one those
    # wheels agree on best) misses by the coordinated motion's curvature over one period.
    nlp = ocp.nlp()
    gfun = ca.Function("g", [nlp.x, nlp.p], [nlp.g])
    after_node0 = WheelState(res.steer[0], res.steer_rate[0], res.speed[0], res.speed_rate[0])
    p_shift = ocp.params(after_node0, np.vstack([cmds[1:], cmds[-1:]]), res.steer_accel[0])
    gv = np.asarray(gfun(x, p_shift)).ravel()
    miss = np.maximum(lay.lbg - gv, 0.0) + np.maximum(gv - lay.ubg, 0.0)
    last = lay.g_stage[n - 1]
    assert float(np.max(np.delete(miss, np.r_[last]))) < 1e-8
    assert float(np.max(miss[last])) < 1e-2


@pytest.mark.parametrize("parametrisation", ["unit", "spherical"])
def test_a_guess_from_wheel_setpoints_is_the_plan_they_execute(
    cob: Platform, parametrisation: Parametrisation
) -> None:
    """``guess_from_wheels`` of a solved plan's nodes: the same wheel states and accelerations,
    every row of the NLP met (the ICM direction and rho from the nodes' twists), the
    multipliers those of the plan it is given."""
    n = 8
    ocp = OCP(OCPSpec(cob, horizon=n, jerk=True, parametrisation=parametrisation))
    cmds = np.tile([0.3, 0.1, 0.2], (n, 1))
    state = WheelState.at_rest(cob)
    res = ocp.solve(state, cmds)
    assert res.success, res.status
    scaled = res.twist * np.array([1.0, 1.0, cob.d_max])
    g = ocp.guess_from_wheels(state, res.steer, res.speed, scaled, res.guess)
    lay = ocp.layout
    for part in (lay.steer, lay.rate, lay.speed, lay.alpha, lay.beta):
        np.testing.assert_allclose(g.x[part], res.guess.x[part], rtol=0, atol=1e-9)
    assert g.lam_g is res.guess.lam_g and g.lam_x is res.guess.lam_x
    nlp = ocp.nlp()
    gfun = ca.Function("g", [nlp.x, nlp.p], [nlp.g])
    gv = np.asarray(gfun(g.x, ocp.params(state, cmds))).ravel()
    miss = np.maximum(lay.lbg - gv, 0.0) + np.maximum(gv - lay.ubg, 0.0)
    assert float(np.max(miss)) < 1e-7
    assert ocp.guess_from_wheels(state, res.steer, res.speed, scaled).lam_x is None


def test_a_long_shift_brakes_the_steering_instead_of_turning_on(cob: Platform) -> None:
    # Shifting by most of the horizon (the planner's windows): continuing at constant
    # acceleration would run the wheels up to their rate bound; tail="brake" stops them.
    n = 30
    ocp = OCP(OCPSpec(cob, horizon=n))
    cmds = np.tile([0.3, 0.0, 0.0], (n, 1))
    cmds[-8:] = [0.0, 0.3, 0.6]  # the plan ends turning
    res = ocp.solve(WheelState.at_rest(cob), cmds)
    assert res.success, res.status
    assert np.max(np.abs(res.steer_rate[-1])) > 0.5
    lay = ocp.layout
    brake = ocp.shift(res.guess, 25, tail="brake").x
    cont = ocp.shift(res.guess, 25).x
    np.testing.assert_allclose(brake[lay.rate[-1]], 0.0, atol=1e-12)
    assert np.max(np.abs(cont[lay.rate[-1]])) > np.max(np.abs(res.steer_rate[-1]))
    np.testing.assert_array_equal(brake[: 5 * ocp.n_stage], res.guess.x[25 * ocp.n_stage :])


def test_terminal_rest_for_the_planner(cob: Platform) -> None:
    n = 40
    ocp = OCP(OCPSpec(cob, horizon=n, terminal="rest", weights=Weights()))
    cmds = np.zeros((n, 3))
    cmds[:20] = [0.3, 0.0, 0.0]
    res = ocp.solve(WheelState.at_rest(cob), cmds)
    assert res.success, res.status
    np.testing.assert_allclose(res.speed[-1], 0.0, atol=1e-8)
    np.testing.assert_allclose(res.steer_rate[-1], 0.0, atol=1e-8)


def test_spec_validation(cob: Platform) -> None:
    with pytest.raises(ValueError):
        OCPSpec(cob, horizon=0)
    with pytest.raises(ValueError):
        OCPSpec(cob, solver="nope")  # type: ignore[arg-type]
    spec = OCPSpec(cob)
    assert spec.step == cob.dt
    assert spec.to_dict()["horizon"] == 20


def test_sqpmethod_with_hpipm_reaches_the_ipopt_optimum(cob: Platform) -> None:
    """The fast option (Gauss-Newton SQP, HPIPM on the stage structure) solves the same OCP."""
    n = 8
    state = moving_state(cob, np.array([0.3, 0.0, 0.0]))
    cmds = np.tile([0.25, 0.1, 0.3], (n, 1))
    a = OCP(OCPSpec(cob, horizon=n)).solve(state, cmds)
    sqp = OCP(OCPSpec(cob, horizon=n, solver="sqpmethod", options={"max_iter": 30}))
    b = sqp.solve(state, cmds)
    assert a.success and b.success, b.status
    assert a.cost == pytest.approx(b.cost, rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(a.steer, b.steer, atol=1e-5)
    # Warm-started from its own shifted solution it converges in a few iterations.
    c = sqp.solve(state, cmds, sqp.shift(b.guess, 0))
    assert c.success and c.iterations <= 3


@pytest.mark.skipif(shutil.which("gcc") is None, reason="JIT needs gcc")
def test_jit_leaves_the_working_directory_clean(
    cob: Platform, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    ocp = OCP(OCPSpec(cob, horizon=2, jit=True))
    res = ocp.solve(WheelState.at_rest(cob), np.tile([0.2, 0.0, 0.0], (2, 1)))
    assert res.success, res.status
    assert list(tmp_path.iterdir()) == []
    assert Path.cwd() == tmp_path


def test_soft_solve_restores_coordination_from_wheels_that_agree_on_no_icm(
    cob: Platform,
) -> None:
    """After a clipped fallback the wheels may disagree; hard equalities are then infeasible."""
    n = 10
    ocp = OCP(OCPSpec(cob, horizon=n))
    w = cob.n_wheels
    bad = WheelState(np.array([0.3, -0.2, 0.1, 0.0]), np.zeros(w), np.zeros(w), np.zeros(w))
    cmds = np.tile([0.3, 0.1, 0.2], (n, 1))
    hard = ocp.solve(bad, cmds)
    assert not hard.success
    res = ocp.solve(bad, cmds, soft=True)
    assert res.success, res.status
    slack = res.guess.x[ocp.layout.slack]
    assert slack[0].max() > 0.1  # the first node cannot be coordinated within the limits
    assert slack[-4:].max() < 1e-8  # coordination restored within the horizon
    _, slip = estimate_twist(cob, res.steer[-4:], res.speed[-4:])
    assert np.max(slip) < 1e-7
    lim = cob.limits
    tol = 1.0 + 1e-7
    assert np.max(np.abs(res.steer_rate)) <= lim.steer_rate * tol
    assert np.max(np.abs(res.steer_accel)) <= lim.steer_accel * tol
    # From a coordinated state the soft problem has the hard one's optimum (exact penalty),
    # to the solves' accuracy: at IPOPT's default tol 1e-8 they are 2e-6 rad apart, at 1e-10
    # 6e-8.
    tight = OCP(OCPSpec(cob, horizon=n, options={"tol": 1e-10}))
    state = moving_state(cob, np.array([0.3, 0.0, 0.0]))
    a = tight.solve(state, cmds)
    b = tight.solve(state, cmds, soft=True)
    assert a.success and b.success
    np.testing.assert_allclose(b.steer, a.steer, atol=1e-6)
    assert b.guess.x[tight.layout.slack].max() < 1e-8


def test_rti_steps_converge_to_the_optimum_and_check_the_first_node(cob: Platform) -> None:
    with pytest.raises(ValueError):
        OCPSpec(cob, rti=True)  # IPOPT has no real-time iteration
    n = 6
    cmds = np.tile([0.3, 0.1, 0.2], (n, 1))
    state = moving_state(cob, np.array([0.3, 0.0, 0.2]))
    ref = OCP(OCPSpec(cob, horizon=n)).solve(state, cmds)
    rti = OCP(OCPSpec(cob, horizon=n, solver="sqpmethod", rti=True))
    sqp = OCP(OCPSpec(cob, horizon=n, solver="sqpmethod", options={"max_iter": 50}))
    conv = sqp.solve(state, cmds)
    assert conv.success, conv.status
    res = rti.solve(state, cmds)
    for _ in range(8):  # the same problem again: each call is one more SQP step
        res = rti.solve(state, cmds, res.guess)
    assert rti._buf.stats()["iter_count"] <= 1  # one SQP iteration per call, no more
    assert res.success and res.status == "RTI_Accepted"
    # The RTI's fixed point is the converged SQP's; both within HPIPM's accuracy of IPOPT's
    # (a flat optimum: 3e-5 rad apart, cost 7e-9 apart).
    np.testing.assert_allclose(res.steer, conv.steer, atol=1e-6)
    np.testing.assert_allclose(res.speed, conv.speed, atol=1e-6)
    np.testing.assert_allclose(res.steer, ref.steer, atol=1e-4)
    assert res.cost == pytest.approx(ref.cost, abs=1e-7)
    # From a poor start the first node misses its constraints after one step: rejected.
    far = Guess(np.zeros(rti.n_x))
    bad = rti.solve(state, cmds, far)
    assert not bad.success and bad.status.startswith("RTI_First_Node_Infeasible")


def test_layout_describes_the_nlp(cob: Platform) -> None:
    """The public layout: indices, bounds and parameter slices agree with the NLP and with a
    solve; the symbolic NLP evaluates to the solver's cost and constraints."""
    n = 6
    ocp = OCP(OCPSpec(cob, horizon=n))
    lay = ocp.layout
    w = cob.n_wheels
    assert lay.steer.shape == (n, w) and lay.rho.shape == (n,) and lay.direction.shape == (n, 3)
    every = np.concatenate(
        [
            a.ravel()
            for a in (
                lay.alpha,
                lay.beta,
                lay.rho,
                lay.direction,
                lay.slack,
                lay.steer,
                lay.rate,
                lay.speed,
                lay.steer_accel,
                lay.drive_accel,
            )
        ]
    )
    np.testing.assert_array_equal(np.sort(every), np.arange(lay.n_x))  # a partition of x
    assert lay.lbx.shape == lay.ubx.shape == (lay.n_x,)
    assert lay.lbg.shape == lay.ubg.shape == (lay.n_g,)
    assert lay.g_stage[-1].stop == lay.g_terminal.start and lay.g_terminal.stop == lay.n_g
    with pytest.raises(ValueError):
        lay.lbx[0] = 0.0  # read-only
    state = moving_state(cob, np.array([0.3, 0.1, 0.2]))
    cmds = np.tile([0.3, 0.1, 0.2], (n, 1))
    p = ocp.params(state, cmds, steer_accel=np.full(w, 0.5))
    assert p.shape == (lay.n_p,)
    np.testing.assert_array_equal(p[lay.p_steer], state.steer)
    np.testing.assert_array_equal(p[lay.p_speed], state.speed)
    np.testing.assert_array_equal(p[lay.p_steer_accel], 0.5)
    np.testing.assert_allclose(p[lay.p_cmd].reshape(n, 3)[:, 2], 0.2 * cob.d_max)
    res = ocp.solve(state, cmds)
    assert res.success
    np.testing.assert_array_equal(res.steer, res.guess.x[lay.steer])
    np.testing.assert_array_equal(res.rho, res.guess.x[lay.rho])
    f, g = ocp.nlp().evaluate(res.guess.x, ocp.params(state, cmds))
    assert float(f) == pytest.approx(res.cost, abs=1e-12)
    g = np.asarray(g).ravel()
    assert np.all(g >= lay.lbg - 1e-8) and np.all(g <= lay.ubg + 1e-8)


def test_with_options_solves_the_same_problem_with_other_solver_options(cob: Platform) -> None:
    ocp = OCP(OCPSpec(cob, horizon=6))
    state = WheelState.at_rest(cob)
    cmds = np.tile([0.3, 0.1, 0.2], (6, 1))
    same = ocp.with_options({})
    capped = ocp.with_options({"max_iter": 1})
    assert same.layout.n_x == ocp.layout.n_x and same.layout.n_g == ocp.layout.n_g
    a, b = ocp.solve(state, cmds), same.solve(state, cmds)
    assert a.success and b.success
    np.testing.assert_array_equal(a.guess.x, b.guess.x)
    c = capped.solve(state, cmds)
    assert not c.success and c.iterations == 1
    # The results are interchangeable: the capped one's iterate warm-starts the original.
    assert ocp.solve(state, cmds, c.guess).success
    with pytest.raises(RuntimeError, match="no symbolic NLP"):
        OCP(ocp.spec, ocp.solver, ocp.bounds()).with_options({})


def test_every_solve_holds_the_process_wide_solve_lock(cob: Platform) -> None:
    """MUMPS is not thread-safe: a solve runs only while it holds SOLVE_LOCK, so that a late
    solve in one controller's solve thread never overlaps another controller's solve."""
    ocp = OCP(OCPSpec(cob, horizon=5))
    seen: list[bool] = []
    trigger = ocp._trigger

    def checked() -> None:
        seen.append(SOLVE_LOCK.locked())
        trigger()

    ocp._trigger = checked
    cmds = np.tile([0.2, 0.0, 0.0], (5, 1))
    assert ocp.solve(WheelState.at_rest(cob, np.zeros(4)), cmds).success
    assert seen == [True]
    assert not SOLVE_LOCK.locked()


def test_a_turn_from_rest_is_coordinated_within_the_steering_limits_and_solves_faster(
    cob: Platform,
) -> None:
    """``guess_turn`` for a rotation commanded at wheels set for a translation: every node's
    wheels on its ICM, turning within the steering rate, acceleration and jerk limits (of the
    sampled path: 2 %), the direction moving toward the command's, and IPOPT (the MPC's
    options, its own initial multipliers) reaching the optimum it reaches from
    ``guess_hold`` in fewer iterations; None when nothing is commanded."""
    n = 20
    spec = OCPSpec(cob, horizon=n, jerk=True, options=ipopt_receding())
    ocp = OCP(spec).with_options({"warm_start_init_point": "no"})
    state = WheelState.at_rest(cob, np.zeros(4))
    cmds = np.tile([0.0, 0.0, 0.5], (n, 1))
    assert ocp.guess_turn(state, np.zeros((n, 3))) is None
    g = ocp.guess_turn(state, cmds)
    assert g is not None
    lay, lim, dt = ocp.layout, cob.limits, cob.dt
    steer, speed = g.x[lay.steer], g.x[lay.speed]
    for k in range(n):
        _, slip = estimate_twist(cob, steer[k], speed[k])
        assert np.max(slip) < 1e-9
    rate = np.diff(np.vstack([np.zeros(4), steer]), axis=0) / dt
    acc = np.diff(np.vstack([np.zeros(4), rate]), axis=0) / dt
    jerk = np.diff(np.vstack([np.zeros(4), acc]), axis=0) / dt
    assert np.max(np.abs(rate)) <= 1.02 * lim.steer_rate
    assert np.max(np.abs(acc)) <= 1.02 * lim.steer_accel
    assert np.max(np.abs(jerk)) <= 1.02 * lim.steer_jerk
    assert np.max(np.abs(steer[-1])) > 0.1  # it turns
    u = g.x[lay.direction]
    assert u[-1, 2] > u[0, 2] > 0.0  # toward the rotation
    hold = ocp.solve(state, cmds, ocp.guess_hold(state, cmds))
    turn = ocp.solve(state, cmds, g)
    assert hold.success and turn.success, (hold.status, turn.status)
    assert turn.iterations < hold.iterations
    assert abs(turn.cost - hold.cost) < 1e-6 * hold.cost


@pytest.mark.parametrize("seed", range(4))
def test_a_turn_from_rest_keeps_any_platforms_wheels_on_one_icm(seed: int) -> None:
    """``guess_turn`` on random bases (2-6 wheels, off-centred contact points) from wheels at
    rest on a random ICM toward a random command: finite, every node without slip, the first
    node next to the start (the turn begins at rest)."""
    rng = np.random.default_rng(seed)
    platform = random_platform(rng)
    n = 10
    ocp = OCP(OCPSpec(platform, horizon=n, jerk=True), solver=False)
    start = moving_state(platform, rng.normal(size=3))
    zero = np.zeros_like(start.steer)
    state = WheelState(start.steer, zero, zero, zero)
    g = ocp.guess_turn(state, np.tile(rng.normal(size=3), (n, 1)))
    assert g is not None and np.all(np.isfinite(g.x))
    lay = ocp.layout
    steer, speed = g.x[lay.steer], g.x[lay.speed]
    for k in range(n):
        _, slip = estimate_twist(platform, steer[k], speed[k])
        assert np.max(slip) < 1e-9
    assert np.max(np.abs(steer[0] - state.steer)) < 0.1
