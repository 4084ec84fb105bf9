"""The MPC controller: fallback, deadband, interface; two closed-loop integration checks."""

from __future__ import annotations

import gc
import math
import time
from typing import Any

import numpy as np
import pytest

from icmplan import Platform
from icmplan.controllers import make_controller
from icmplan.controllers.base import Mode, WheelState
from icmplan.controllers.mpc import MPC_WEIGHTS, RTI_WEIGHTS, MPCController, MPCSettings
from icmplan.errors import InputError
from icmplan.ocp import OCP
from icmplan.runfile import summarize
from icmplan.sim import simulate


@pytest.fixture(scope="module")
def cob() -> Platform:
    return Platform.care_o_bot_3()


def within_limits(platform: Platform, steer, speed, state: WheelState) -> bool:
    lim = platform.limits
    dt = platform.dt
    rate = (steer - state.steer) / dt
    acc = (rate - state.steer_rate) / dt
    dacc = (speed - state.speed) / dt
    tol = 1.0 + 1e-9
    return bool(
        np.all(np.abs(rate) <= lim.steer_rate * tol)
        and np.all(np.abs(acc) <= lim.steer_accel * tol)
        and np.all(np.abs(speed) <= lim.drive_speed * tol)
        and np.all(np.abs(dacc) <= lim.drive_accel * tol)
    )


def test_impossible_budget_falls_back_to_clipped_pid(cob: Platform) -> None:
    ctrl = MPCController(cob, MPCSettings(horizon=5, budget_ms=1e-6))
    state = WheelState.at_rest(cob)
    ctrl.reset(state)
    sp = ctrl.step(0.0, np.array([0.0, 0.8, 0.0]), state)
    assert sp.mode == Mode.FALLBACK
    assert "budget" in sp.info["reason"] or "solver" in sp.info["reason"]
    assert within_limits(cob, sp.steer, sp.speed, state)


def test_solver_failure_falls_back_and_the_next_step_retries(
    cob: Platform, monkeypatch: pytest.MonkeyPatch
) -> None:
    ctrl = MPCController(cob, MPCSettings(horizon=5, options={"max_iter": 0}, budget_ms=1e9))
    state = WheelState.at_rest(cob)
    ctrl.reset(state)
    calls = []
    solve = OCP.solve

    def counting(self: OCP, *args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return solve(self, *args, **kwargs)

    # Every OCP's: at rest the solves are the long one's (ctrl._long).
    monkeypatch.setattr(OCP, "solve", counting)
    for k in range(3):
        sp = ctrl.step(k * cob.dt, np.array([0.5, 0.0, 0.3]), state)
        assert sp.mode == Mode.FALLBACK
        assert sp.info["reason"].startswith("solver")
        assert within_limits(cob, sp.steer, sp.speed, state)
        rate = (sp.steer - state.steer) / cob.dt
        state = WheelState(sp.steer, rate, sp.speed, (sp.speed - state.speed) / cob.dt)
    assert len(calls) == 3  # every step tries the optimiser again


def test_optimiser_step_is_consistent_and_syncs_the_pid(cob: Platform) -> None:
    ctrl = MPCController(cob, MPCSettings(horizon=8, budget_ms=1e9))
    state = WheelState.at_rest(cob)
    ctrl.reset(state)
    sp = ctrl.step(0.0, np.array([0.4, 0.0, 0.0]), state)
    assert sp.mode == Mode.OPTIMISER
    assert within_limits(cob, sp.steer, sp.speed, state)
    np.testing.assert_allclose(ctrl.pid.icm[0], abs(sp.icm[0]), atol=1e-12)


def test_deadband_holds_the_wheels_at_noise(cob: Platform) -> None:
    ctrl = MPCController(cob, MPCSettings(horizon=5, budget_ms=1e9))
    state = WheelState.at_rest(cob)
    ctrl.reset(state)
    rng = np.random.default_rng(3)
    for k in range(10):
        sp = ctrl.step(k * cob.dt, rng.normal(0.0, 0.003, 3), state)
        # Held to the solver's accuracy (IPOPT's tol 1e-7 at the barrier 1e-3: up to 2.2e-7
        # rad; 1e-9 with a tol of 1e-8, which the barrier solution does not meet).
        np.testing.assert_allclose(sp.steer, 0.0, atol=1e-6)
        np.testing.assert_allclose(sp.speed, 0.0, atol=1e-6)


def test_settings_validation_and_factory(cob: Platform) -> None:
    with pytest.raises(InputError):
        MPCSettings(horizon=0)
    with pytest.raises(InputError):
        MPCSettings(solver="nope")
    ctrl = make_controller("mpc", cob, horizon=4)
    assert isinstance(ctrl, MPCController)
    assert ctrl.settings()["horizon"] == 4
    assert ctrl.settings()["budget_ms"] == pytest.approx(20.0)
    assert "MPCController(" in repr(ctrl)
    # IPOPT holds its barrier parameter by default; None (or another solver) leaves the options.
    assert MPCSettings().solver_options()["mu_target"] == pytest.approx(1e-3)
    assert MPCSettings(options={"mu_target": 1e-5}).solver_options()["mu_target"] == 1e-5
    assert MPCSettings(barrier=None).solver_options() == {}
    assert MPCSettings(solver="rti").solver_options() == {}
    for bad in (0.0, -1.0, "small", True):
        with pytest.raises(InputError, match="barrier"):
            MPCSettings(barrier=bad)  # type: ignore[arg-type]


@pytest.mark.integration
def test_shuttle_reverses_without_steering(cob: Platform) -> None:
    """Forward–reverse: the drive speeds pass through zero, the wheels stay (< 0.05 rad)."""
    t = np.arange(0.0, 4.0, cob.dt)
    vx = np.interp(t, [0.0, 0.5, 1.5, 2.5, 4.0], [0.0, 0.5, 0.5, -0.5, -0.5])
    cmds = np.stack([vx, 0 * t, 0 * t], axis=1)
    ctrl = MPCController(cob, MPCSettings(budget_ms=1e9))
    s = summarize(simulate(cob, cmds, ctrl))
    assert s["violations"] == 0
    assert s["slip_max"] < 1e-6
    assert s["steer_travel"] < 0.05
    assert s["fallback_fraction"] == 0.0


@pytest.mark.integration
def test_step90_reaches_the_command_near_the_steering_bound(cob: Platform) -> None:
    """From driving forward to driving left: every wheel turns by 90°. Without preview the
    MPC, planning with the full jerk limits (``jerk_margin=1``), must reach the new command
    within 1.2× the rest-to-rest time of a rate-, acceleration- and jerk-limited steering move
    of pi/2 (Ruckig's time-optimal 1-DoF profile). (At the default margin 0.25 it takes
    1.2 s: notes/mpc.md, fifth session.)"""
    import ruckig

    n0, n1 = 50, 60
    cmds = np.vstack([np.tile([0.5, 0.0, 0.0], (n0, 1)), np.tile([0.0, 0.5, 0.0], (n1, 1))])
    ctrl = MPCController(cob, MPCSettings(budget_ms=1e9, preview=False, jerk=True, jerk_margin=1.0))
    run = simulate(cob, cmds, ctrl)
    s = summarize(run)
    assert s["violations"] == 0 and s["slip_max"] < 1e-6
    lim = cob.limits
    inp = ruckig.InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [math.pi / 2]
    inp.current_velocity = inp.current_acceleration = [0.0]
    inp.target_velocity = inp.target_acceleration = [0.0]
    inp.max_velocity, inp.max_acceleration = [lim.steer_rate], [lim.steer_accel]
    inp.max_jerk = [lim.steer_jerk]
    traj = ruckig.Trajectory(1)
    ruckig.Ruckig(1).calculate(inp, traj)
    bound = traj.duration
    err = np.linalg.norm((run.twist - run.cmd)[:, :2], axis=1)
    late = np.flatnonzero(err[n0:] > 0.01 * 0.5)
    reach = (late.max() + 1) * cob.dt if len(late) else 0.0
    assert reach <= 1.2 * bound


def test_stopped_with_nothing_commanded_the_wheels_stand_still(cob: Platform) -> None:
    """After a stop the wheels stop steering and then stay where they are: at rho = 0 the cost does
    not fix the ICM direction, and the bounds of the direction's components once pulled it
    (their barrier) toward the diagonal, the wheels following at up to 0.6 rad/s for over a
    second; the restart then came from moving wheels (notes/mpc.md, twelfth session)."""
    dt = cob.dt
    t = np.arange(0.0, 3.5, dt)
    ramp = np.clip(np.minimum(t / 0.5, (2.0 - t) / 0.5), 0.0, 1.0)
    cmds = ramp[:, None] * np.array([0.35, 0.2, 0.1])
    ctrl = MPCController(cob, MPCSettings(budget_ms=1e9))
    run = simulate(cob, cmds, ctrl)
    assert summarize(run)["violations"] == 0
    # The steering still settles for ~0.5 s after the stop (up to 0.34 rad/s, ~0.1 rad);
    # before the fix it turned at 0.2-0.6 rad/s to the end of the run.
    still = t >= 2.75
    rate = np.diff(run.steer, axis=0) / dt
    assert np.max(np.abs(rate[still[1:]])) < 1e-6
    assert np.max(np.abs(run.wheel_speed[still])) < 1e-9
    after = run.steer[t >= 2.0]
    assert np.max(np.abs(after - after[0])) < 0.2  # rad


def test_rti_option_sends_coordinated_setpoints_within_the_limits(cob: Platform) -> None:
    """The fastest option: one SQP step per period, accepted only with node 0 feasible."""
    with pytest.raises(InputError):
        MPCSettings(solver="fast")
    t = np.arange(0.0, 1.6, cob.dt)
    cmds = np.stack([0.3 * np.minimum(t / 0.5, 1.0), 0.1 * np.sin(2 * t), 0.2 + 0 * t], axis=1)
    ctrl = make_controller("mpc", cob, horizon=8, solver="rti", budget_ms=1e9)
    assert ctrl.ocp.spec.rti and ctrl.ocp.spec.solver == "sqpmethod"
    run = simulate(cob, cmds, ctrl)
    s = summarize(run)
    assert s["violations"] == 0
    opt = run.mode == int(Mode.OPTIMISER)
    assert opt.mean() > 0.8  # the RTI iterate is accepted on most steps
    assert np.max(run.slip[opt]) < 1e-6
    assert s["tracking_rms"] < 0.05


def test_recovery_from_uncoordinated_wheels_stays_soft_until_coordinated(cob: Platform) -> None:
    """Wheels that agree on no ICM cannot be coordinated within one step of the steering
    acceleration limit: the MPC's soft solves restore coordination over several steps, and it
    keeps solving soft until its first node is coordinated (a hard solve before that is
    infeasible and would fall back)."""
    t = np.arange(0.0, 1.0, cob.dt)
    cmds = np.stack([0.3 + 0 * t, 0.1 + 0 * t, 0 * t], axis=1)
    ctrl = MPCController(cob, MPCSettings(horizon=10, budget_ms=1e9))
    run = simulate(cob, cmds, ctrl, initial_steer=np.array([0.3, -0.2, 0.1, 0.0]))
    assert np.all(run.mode == int(Mode.OPTIMISER))
    assert summarize(run)["violations"] == 0
    assert run.slip[0] > 1e-3  # the first setpoints cannot agree yet
    assert np.max(run.slip[len(t) // 2 :]) < 1e-6


def test_settings_reuse_the_ocps_weights_and_reject_bad_values(cob: Platform) -> None:
    s = MPCSettings(weights={"track": 2.0})
    assert s.cost_weights.track == 2.0
    assert s.cost_weights.steer_accel == MPC_WEIGHTS.steer_accel != 1e-6
    # Each solver's defaults: the real-time iteration's node 0 not weighted up, a dict over them,
    # a Weights as it is.
    assert MPCSettings().weights == MPC_WEIGHTS and MPC_WEIGHTS.track_first == 30.0
    assert MPCSettings(solver="rti").weights == RTI_WEIGHTS and RTI_WEIGHTS.track_first == 1.0
    assert MPCSettings(solver="rti", weights={"track": 2.0}).cost_weights.track_first == 1.0
    assert MPCSettings(solver="rti", weights=MPC_WEIGHTS).weights == MPC_WEIGHTS
    assert MPCSettings(solver="rti").ocp_spec(cob).weights == RTI_WEIGHTS
    for bad in (
        {"weights": {"track": -1.0}},
        {"weights": {"track": float("nan")}},
        {"weights": {"trak": 1.0}},
        {"predict": "guess"},
        {"jerk_margin": 0.0},
        {"budget_ms": float("nan")},
        {"preview": "yes"},
    ):
        with pytest.raises(InputError, match="controller 'mpc'"):
            MPCSettings(**bad)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="rejected its options"):
        MPCController(cob, MPCSettings(horizon=3, options={"no_such_ipopt_option": 1}))
    # A value IPOPT refuses only when it starts: an error, not a run of PID fallbacks.
    with pytest.raises(InputError, match=r"refused an option.*not HSL.*'linear_solver'"):
        MPCController(cob, MPCSettings(horizon=3, options={"linear_solver": "ma57"}))
    assert not MPCSettings().preview  # SPEC §6: no look into the future by default
    spec = MPCSettings().ocp_spec(cob, 0.0185)
    assert spec.options["max_wall_time"] == 0.0185  # the budget is a deadline
    assert spec.jerk and not MPCSettings(jerk=False).ocp_spec(cob).jerk  # jerk rows by default
    assert not MPCSettings(solver="rti").ocp_spec(cob).jerk  # IPOPT only
    assert not MPCSettings(solver="rti", jerk=True).ocp_spec(cob).jerk


def test_setpoints_respect_the_jerk_limits_from_the_measured_acceleration(cob: Platform) -> None:
    """A sideways step from rest, unsmoothed: every setpoint within rate, acceleration and
    jerk limits (finite differences, from rest), and exactly executed (Ruckig would have
    nothing to change for the jerk)."""
    t = np.arange(0.0, 0.8, cob.dt)
    cmds = np.tile([0.0, 0.4, 0.0], (len(t), 1))
    ctrl = MPCController(cob, MPCSettings(horizon=10, budget_ms=1e9, jerk=True))
    run = simulate(cob, cmds, ctrl)
    assert summarize(run)["violations"] == 0
    z = np.zeros((1, cob.n_wheels))
    jerk = np.diff(np.vstack([z, run.steer_accel]), axis=0) / cob.dt
    djerk = np.diff(np.vstack([z, run.wheel_accel]), axis=0) / cob.dt
    assert np.max(np.abs(jerk)) <= cob.limits.steer_jerk * (1 + 1e-6)
    assert np.max(np.abs(djerk)) <= cob.limits.drive_jerk * (1 + 1e-6)
    assert np.max(np.abs(run.steer[-1])) > 0.5  # and it does turn


def _executed(platform: Platform, state: WheelState, sp) -> WheelState:
    rate = (sp.steer - state.steer) / platform.dt
    return WheelState(sp.steer, rate, sp.speed, (sp.speed - state.speed) / platform.dt)


def test_a_followable_command_is_answered_exactly_from_its_first_step(cob: Platform) -> None:
    """A ramp along the wheels from rest (below the deadband at first) is followed exactly:
    zero tracking error on every step, the setpoints those of the command's ICM; with
    ``exact=False`` the plan's first node is sent and the ramp's start is held."""
    from icmplan.kinematics import estimate_twist

    cmds = [np.array([0.008 * (k + 1), 0.0, 0.0]) for k in range(12)]
    for exact in (True, False):
        ctrl = MPCController(cob, MPCSettings(horizon=8, budget_ms=1e9, exact=exact))
        state = WheelState.at_rest(cob)
        ctrl.reset(state)
        errs = []
        for k, c in enumerate(cmds):
            sp = ctrl.step(k * cob.dt, c, state)
            assert sp.mode == Mode.OPTIMISER
            assert sp.info["exact"] is exact
            assert within_limits(cob, sp.steer, sp.speed, state)
            twist, _ = estimate_twist(cob, sp.steer, sp.speed)
            errs.append(float(np.linalg.norm(np.asarray(twist) - c)))
            state = _executed(cob, state, sp)
        if exact:
            assert max(errs) < 1e-12
        else:
            assert errs[0] == pytest.approx(0.008)  # the deadband holds the first step


def test_the_exact_answer_waits_until_the_whole_horizon_is_followable(cob: Platform) -> None:
    """Wheels that reach the command's angle with a rate left over could be on its path for
    one step only: no exact answer then (the 90° step cycled between exact steps and the
    optimiser's recovery); and with the preview, none while a previewed step ahead cannot be
    followed exactly."""
    ctrl = MPCController(cob, MPCSettings(horizon=8, budget_ms=1e9))
    w = cob.n_wheels
    # 4 mrad short of the command's angle (driving along x), turning at 0.2 rad/s: the exact
    # step (on the angle at the same rate) is within every limit, holding it the step after
    # needs a jerk of 500 rad/s³ (limit 400).
    turning = WheelState(np.full(w, -0.004), np.full(w, 0.2), np.full(w, 0.3), np.zeros(w))
    ctrl.reset(turning)
    sp = ctrl.step(0.0, np.array([0.3, 0.0, 0.0]), turning)
    assert sp.mode == Mode.OPTIMISER
    assert sp.info["exact"] is False
    # Driving along x at 0.3 m/s; the preview turns the command by 90° in 4 steps.
    ctrl = MPCController(cob, MPCSettings(horizon=8, budget_ms=1e9, preview=True))
    cruise = WheelState(np.zeros(w), np.zeros(w), np.full(w, 0.3), np.zeros(w))
    ahead = np.array([[0.3, 0.0, 0.0]] * 4 + [[0.0, 0.3, 0.0]] * 4)
    ctrl.reset(cruise)
    assert ctrl.step(0.0, ahead[0], cruise, ahead).info["exact"] is False
    ctrl.reset(cruise)
    still = np.repeat(ahead[:1], 8, axis=0)
    sp = ctrl.step(0.0, still[0], cruise, still)
    assert sp.info["exact"] is True
    np.testing.assert_allclose(sp.steer, 0.0, atol=1e-15)
    np.testing.assert_allclose(sp.speed, 0.3, atol=1e-15)


def test_a_step_without_a_solution_follows_a_followable_command_exactly(cob: Platform) -> None:
    """No solve in time, but the command can be followed exactly: the fallback sends the exact
    setpoints (marked so), and the next step can fall back along the same exact plan."""
    ctrl = MPCController(cob, MPCSettings(horizon=5, budget_ms=1e-6))
    w = cob.n_wheels
    state = WheelState(np.zeros(w), np.zeros(w), np.full(w, 0.3), np.zeros(w))
    ctrl.reset(state)
    for k in range(3):
        sp = ctrl.step(k * cob.dt, np.array([0.3, 0.0, 0.0]), state)
        assert sp.mode == Mode.FALLBACK
        assert sp.info["fallback"] == "exact"
        np.testing.assert_allclose(sp.steer, 0.0, atol=1e-15)
        np.testing.assert_allclose(sp.speed, 0.3, atol=1e-15)
        state = _executed(cob, state, sp)


def test_at_rest_the_long_solve_runs_and_the_wheels_hold_until_it_has_converged(
    cob: Platform, monkeypatch: pytest.MonkeyPatch
) -> None:
    """At rest every solve is a long one. A start from rest whose solve has not converged
    by the step's deadline does not leave rest: the wheels are held where they are (fallback
    "hold") while it runs on, and its result, as it is (not shifted: the wheels did not
    move), warm-starts the solve that then leaves rest."""
    ctrl = MPCController(cob, MPCSettings(horizon=8))
    assert ctrl._long is not None
    calls: list[tuple[OCP, Any, Any]] = []
    solve = OCP.solve

    def recording(self: OCP, state: WheelState, cmds: Any, guess: Any = None, **kw: Any) -> Any:
        if not calls:  # the first solve outlasts its step
            time.sleep(3 * ctrl.budget_ms * 1e-3)
        res = solve(self, state, cmds, guess, **kw)
        calls.append((self, guess, res))
        return res

    monkeypatch.setattr(OCP, "solve", recording)
    state = WheelState.at_rest(cob)
    ctrl.reset(state)
    command = np.array([0.1, 0.2, 0.3])  # the wheels must turn first: not followable
    sp = ctrl.step(0.0, command, state)
    assert sp.mode == Mode.FALLBACK and sp.info["fallback"] == "hold"
    np.testing.assert_array_equal(sp.steer, state.steer)
    np.testing.assert_array_equal(sp.speed, 0.0)
    state = _executed(cob, state, sp)
    for k in range(1, 10):  # the steps hold while the first solve runs on
        sp = ctrl.step(k * cob.dt, command, state)
        assert within_limits(cob, sp.steer, sp.speed, state)
        state = _executed(cob, state, sp)
        if sp.mode == Mode.OPTIMISER:
            break
        assert sp.info["fallback"] == "hold"
        np.testing.assert_array_equal(sp.speed, 0.0)
    assert sp.mode == Mode.OPTIMISER and np.max(np.abs(sp.speed)) > 0.0
    # Every solve started at rest: the first from the turn toward the command's ICM, with
    # IPOPT's own initial multipliers (the cold long solver), the next ones warm.
    assert calls[0][0] is ctrl._cold and calls[0][1].lam_x is None
    assert all(ocp is ctrl._long for ocp, _, _ in calls[1:])
    first = calls[0][2]
    assert first.success
    np.testing.assert_array_equal(calls[1][1].x, first.guess.x)  # its result as it was


def test_with_the_cpu_clock_the_long_solve_runs_at_rest_in_the_callers_thread(
    cob: Platform, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``budget_clock="cpu"`` (the sweeps'): no solve thread; at rest the long solve runs in
    the step (overrunning its budget it holds the wheels, and the next step starts from its
    result), so a start from rest leaves rest on a converged plan, not on clipped iterates."""
    ctrl = MPCController(cob, MPCSettings(horizon=8, budget_clock="cpu"))
    assert ctrl._long is not None
    used: list[tuple[OCP, bool]] = []
    solve = OCP.solve

    def recording(self: OCP, state: WheelState, cmds: Any, guess: Any = None, **kw: Any) -> Any:
        res = solve(self, state, cmds, guess, **kw)
        used.append((self, bool(np.all(state.speed == 0.0) and np.all(state.steer_rate == 0.0))))
        return res

    monkeypatch.setattr(OCP, "solve", recording)
    state = WheelState.at_rest(cob)
    ctrl.reset(state)
    command = np.array([0.1, 0.2, 0.3])
    for k in range(20):
        sp = ctrl.step(k * cob.dt, command, state)
        assert within_limits(cob, sp.steer, sp.speed, state)
        if sp.mode == Mode.FALLBACK:
            assert sp.info["fallback"] in ("hold", "exact", "plan")
        state = _executed(cob, state, sp)
    assert np.max(np.abs(state.speed)) > 0.0
    assert ctrl._thread is None and ctrl._late is None
    assert all(ocp in (ctrl._long, ctrl._cold) for ocp, rest in used if rest)
    assert any(ocp is ctrl.ocp for ocp, rest in used if not rest)


def test_on_a_plan_a_long_solve_starts_where_the_plan_puts_the_wheels(
    cob: Platform, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Moving, with solves that do not converge: the steps send the last plan's nodes; after
    a few of them a long solve starts from the state the plan's next nodes reach, for the
    commands from then on, and when the wheels are there its result, as it is, warm-starts
    the regular solve."""
    ctrl = MPCController(cob, MPCSettings(horizon=12, exact=False, budget_ms=100.0))
    calls: list[tuple[OCP, WheelState, Any, Any]] = []
    solve = OCP.solve

    def recording(self: OCP, state: WheelState, cmds: Any, guess: Any = None, **kw: Any) -> Any:
        res = solve(self, state, cmds, guess, **kw)
        calls.append((self, state, guess, res))
        return res

    monkeypatch.setattr(OCP, "solve", recording)
    state = WheelState.at_rest(cob)
    ctrl.reset(state)
    command = np.array([0.3, 0.0, 0.4])
    t = 0.0
    for _ in range(40):  # onto the command
        sp = ctrl.step(t, command, state)
        state, t = _executed(cob, state, sp), t + cob.dt
    assert sp.mode == Mode.OPTIMISER and np.max(np.abs(sp.speed)) > 0.1
    ctrl.ocp = ctrl.ocp.with_options({"max_iter": 0})  # the regular solves fail from now on
    origin: WheelState | None = None
    for k in range(12):
        before = len(calls)
        sp = ctrl.step(t, command, state)
        assert sp.mode == Mode.FALLBACK and sp.info["fallback"] == "plan"
        assert within_limits(cob, sp.steer, sp.speed, state)
        if "long solve" in sp.info["reason"]:
            assert origin is None and k == 3  # after three plan nodes
            assert ctrl._late is not None
            origin = ctrl._late[2]
        if origin is not None and ctrl._late is None:
            break  # its result was taken at this step, whose own solve came after it
        state, t = _executed(cob, state, sp), t + cob.dt
    assert origin is not None
    long_ocp, long_state, _, long_res = calls[before - 1]
    assert long_ocp is ctrl._long and long_state is origin and long_res.success
    for a, b in ((state.steer, origin.steer), (state.speed, origin.speed)):
        np.testing.assert_allclose(a, b, atol=1e-5)  # the wheels are where it started
    regular, _, guess, _ = calls[before]
    assert regular is ctrl.ocp and len(calls) == before + 1
    np.testing.assert_array_equal(guess.x, long_res.guess.x)  # its plan, as it is


def test_a_collected_controller_waits_for_its_late_solve(
    cob: Platform, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A solve still running when its controller is collected ends before the collection
    does: the solve thread is joined, so no solve runs on while its owner's objects (or, at
    exit, the interpreter's) are freed."""
    ctrl = MPCController(cob, MPCSettings(horizon=5))
    late_s = 5 * ctrl.budget_ms * 1e-3  # outlasts its step
    solve = OCP.solve

    def slow(self: OCP, *args: Any, **kwargs: Any) -> Any:
        time.sleep(late_s)
        return solve(self, *args, **kwargs)

    monkeypatch.setattr(OCP, "solve", slow)
    state = WheelState.at_rest(cob)
    ctrl.reset(state)
    sp = ctrl.step(0.0, np.array([0.2, 0.0, 0.0]), state)
    assert sp.mode == Mode.FALLBACK and ctrl._late is not None
    assert ctrl._thread is not None
    thread = ctrl._thread._thread
    assert thread.is_alive()
    del ctrl, sp
    gc.collect()
    assert not thread.is_alive()


@pytest.mark.parametrize("acc", [0.0, 3.9, 4.0, 7.3, 40.0, -25.0])
def test_room_to_brake_is_the_discrete_jerk_limited_overshoot(acc: float) -> None:
    """``_overshoot``: how far a rate still moves while its acceleration falls to zero by
    ``J·dt`` a period (the last remainder in one step), as a jerk-limited plan brakes; the
    continuous ``a·|a|/(2J)`` is above it by about ``|a|·dt/2`` and rejected such plans at
    the rate limit (exact following then lost p2p_park's plan at step 4)."""
    from icmplan.controllers.mpc import _overshoot

    jerk, dt = 400.0, 0.02
    a, moved = abs(acc), 0.0
    while a >= jerk * dt:  # brute force: one period at a time
        a -= jerk * dt
        moved += a * dt
    got = float(_overshoot(np.array([acc]), jerk, dt)[0])
    assert got == pytest.approx(math.copysign(moved, acc), abs=1e-12)
    assert abs(got) <= acc * acc / (2 * jerk) + 1e-12
