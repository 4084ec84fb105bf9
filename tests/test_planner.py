"""Tests of the offline planner: analytic profiles, the baseline, pose-to-pose minimum time,
command tracking with the future known, and bad input.

Small tasks keep the unit tests fast (tens of nodes); the few checks on the bundled scenarios
and against the closed-loop MPC are marked ``integration``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from icmplan import InputError, Platform, estimate_twist
from icmplan.planner import (
    Baseline,
    PlanResult,
    PlanStatus,
    SolverCache,
    bang_bang_steps,
    bang_bang_time,
    baseline,
    check_plan,
    plan,
    plan_commands,
    plan_poses,
    reference,
    wheel_direction,
)
from icmplan.planner.check import plan_jerk
from icmplan.planner.profiles import jerk_limited, ramp
from icmplan.runfile import load_run, summarize
from icmplan.scenario import Obstacle, PoseTask, Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
COB = Platform.care_o_bot_3()
LIM = COB.limits
DT = COB.dt


# --------------------------------------------------------------------------- factories
def task(
    goal: tuple[float, float, float],
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    via: tuple[tuple[float, float, float], ...] = (),
    obstacles: tuple[Obstacle, ...] = (),
    clearance: float = 0.0,
) -> PoseTask:
    return PoseTask(start, goal, via, obstacles, clearance)


def jerk_time(d: float, speed: float, accel: float, jerk: float) -> float:
    """Ruckig's time-optimal rest-to-rest time over ``d`` within speed, accel and jerk."""
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [d]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [speed], [accel], [jerk]
    traj = Trajectory(1)
    assert Ruckig(1).calculate(inp, traj) == Result.Working
    return float(traj.duration)


def peak_jerks(rate: np.ndarray, speed: np.ndarray) -> tuple[float, float]:
    """Steering and drive jerk by finite differences, from rest and back to rest."""
    out = []
    for r in (rate, speed):
        z = np.zeros((1, r.shape[1]))
        acc = np.diff(np.vstack([z, r]), axis=0) / DT
        out.append(float(np.abs(np.diff(np.vstack([z, acc, z]), axis=0)).max()) / DT)
    return out[0], out[1]


def step_command(
    n: int, k_step: int, before: tuple, after: tuple, ramp: int = 10, smooth: bool = False
) -> np.ndarray:
    """``before`` for rows < k_step (ramped up over ``ramp`` rows from rest: linearly, or
    with ``smooth`` along 3s² − 2s³, whose jerk the wheels can follow from rest if the ramp
    is long enough), then ``after``."""
    cmd = np.zeros((n, 3))
    cmd[:k_step] = before
    s = np.arange(ramp) / ramp
    cmd[:ramp] *= (3 * s**2 - 2 * s**3 if smooth else s)[:, None]
    cmd[k_step:] = after
    return cmd


def execute(plan: Any, angles: bool = True) -> tuple[Any, Any]:
    """The plan ``plan`` (a run) executed as ``icmplan sim --reference`` does: the default MPC
    behind the Ruckig smoother, the plan's twist previewed and (``angles``) its steering angles
    given, with an unlimited budget (a late solve on a busy machine cannot interfere); the
    run in the plan's frame, and the MPC."""
    from icmplan.sim import simulate
    from icmplan.smoothing import RuckigSmoother

    ref = reference(plan)
    mpc = ref.controller(COB, budget_ms=1e6)
    if not angles:
        mpc.set_reference_angles(None)
    run = simulate(
        COB,
        ref.commands,
        mpc,
        initial_steer=ref.initial_steer,
        smoother=RuckigSmoother(COB),
        preview=ref.commands,
    )
    return ref.place(run), mpc


def assert_valid_pose_plan(res: PlanResult, t: PoseTask, jerk: bool = True) -> None:
    """The contract: goal within 1 mm / 1 mrad, at rest, zero violations, exact execution,
    and (``jerk``, the default plans) the jerk limits from rest to rest."""
    assert res.success, res.message
    run = res.run
    assert run is not None
    if jerk:
        js, jd = peak_jerks(run.steer_rate, run.wheel_speed)
        assert js <= LIM.steer_jerk * (1 + 1e-6) and jd <= LIM.drive_jerk * (1 + 1e-6)
    s = res.summary()
    assert s["violations"] == 0
    assert s["execution_error"] <= 1e-9
    goal = np.asarray(t.goal)
    assert np.hypot(*(run.pose[-1, :2] - goal[:2])) <= 1e-3
    assert abs((run.pose[-1, 2] - goal[2] + math.pi) % (2 * math.pi) - math.pi) <= 1e-3
    assert np.abs(run.wheel_speed[-1]).max() <= 1e-6
    assert np.abs(run.steer_rate[-1]).max() <= 1e-6
    assert np.all(run.mode == 0)
    assert res.baseline_duration is not None
    assert res.duration <= res.baseline_duration + 1e-12
    # The drive motor with the compensation term (SPEC §2) stays within its limit too.
    motor = run.wheel_speed + COB.radii * COB.comp_factors * run.steer_rate
    assert np.abs(motor).max() <= LIM.drive_speed * (1 + 1e-6)


def assert_baseline_feasible(b: Baseline, t: PoseTask) -> None:
    """Every node within the limits (finite differences), wheels on one ICM, goal reached."""
    rate = np.diff(np.vstack([b.steer_init[None], b.steer]), axis=0) / DT
    acc = np.diff(np.vstack([np.zeros((1, 4)), rate]), axis=0) / DT
    vacc = np.diff(np.vstack([np.zeros((1, 4)), b.speed]), axis=0) / DT
    assert np.abs(rate).max() <= LIM.steer_rate * (1 + 1e-9)
    assert np.abs(acc).max() <= LIM.steer_accel * (1 + 1e-9)
    assert np.abs(b.speed).max() <= LIM.drive_speed * (1 + 1e-9)
    assert np.abs(vacc).max() <= LIM.drive_accel * (1 + 1e-9)
    js, jd = peak_jerks(rate, b.speed)
    assert js <= LIM.steer_jerk * (1 + 1e-9) and jd <= LIM.drive_jerk * (1 + 1e-9)
    twist, slip = estimate_twist(COB, b.steer, b.speed)
    assert slip.max() < 1e-9
    np.testing.assert_allclose(twist, b.twist, atol=1e-9)
    for k in range(b.n):
        _, resid = wheel_direction(COB, b.steer[k])
        assert resid < 1e-9
    goal = np.asarray(t.goal)
    assert np.hypot(*(b.pose[-1, :2] - goal[:2])) < 1e-9
    assert abs(b.pose[-1, 2] - goal[2]) < 1e-9
    assert np.abs(b.speed[-1]).max() == 0.0 and np.abs(rate[-1]).max() < 1e-9
    for ob in t.obstacles:
        assert ob.distance(b.pose[:, :2]).min() >= t.clearance


# --------------------------------------------------------------------------- 1D profiles
def test_bang_bang_time_trapezoid_and_triangle() -> None:
    # Trapezoid: the speed limit is reached (d ≥ v²/a).
    assert bang_bang_time(1.5, 0.92, 1.92) == pytest.approx(1.5 / 0.92 + 0.92 / 1.92)
    assert bang_bang_time(1.5, 0.92, 1.92) == pytest.approx(2.1096, abs=1e-4)
    # Triangle: d < v²/a, peak speed sqrt(a·d) below the limit.
    assert bang_bang_time(0.2, 0.92, 1.92) == pytest.approx(2 * math.sqrt(0.2 / 1.92))
    # Continuous where the two meet, symmetric in the sign of the distance.
    d0 = 0.92**2 / 1.92
    assert bang_bang_time(d0 * (1 - 1e-9), 0.92, 1.92) == pytest.approx(
        bang_bang_time(d0, 0.92, 1.92)
    )
    assert bang_bang_time(-0.7, 1.0, 2.0) == bang_bang_time(0.7, 1.0, 2.0)


@pytest.mark.parametrize("d", [0.01, 0.1, 0.479, 1.5, 4.0])
def test_discrete_bang_bang_is_within_a_few_periods_of_the_analytic_time(d: float) -> None:
    n = bang_bang_steps(d, 0.92, 1.92, DT)
    t = bang_bang_time(d, 0.92, 1.92)
    assert t - DT <= n * DT <= t + 2 * DT
    # n is the fewest: the fastest profile on n − 1 nodes does not get there.
    k = np.arange(n - 1)
    prof = np.minimum(0.92, 1.92 * DT * np.minimum(k + 1, n - 2 - k))
    assert DT * prof.sum() < d


# --------------------------------------------------------------------------- baseline
@pytest.mark.parametrize(
    ("goal", "steer0"),
    [
        ((0.5, 0.0, 0.0), 0.0),  # along the wheels
        ((0.0, 0.4, 0.0), 0.0),  # sideways: turn the wheels by pi/2 first
        ((0.3, -0.2, 1.0), 0.0),  # diagonal, then rotate
        ((0.0, 0.0, -2.0), None),  # rotate in place, free initial angles
        ((-0.4, 0.3, 3.0), 0.3),  # backwards-ish and a large turn
    ],
)
def test_baseline_is_feasible_and_reaches_the_goal(goal: tuple, steer0: float | None) -> None:
    t = task(goal)
    b = baseline(COB, t, steer0)
    assert_baseline_feasible(b, t)
    assert b.duration == pytest.approx(b.n * DT)
    assert repr(b).startswith("Baseline(duration=")


def test_baseline_of_a_pure_translation_is_the_bang_bang_profile() -> None:
    b = baseline(COB, task((1.5, 0.0, 0.0)), 0.0, jerk=False)
    assert b.phases == (("drive", bang_bang_steps(1.5, LIM.drive_speed, LIM.drive_accel, DT)),)
    assert b.duration == pytest.approx(2.12)
    # Jerk-limited (the default): the same profile averaged over accel/jerk = 0.096 s, i.e.
    # 5 periods, 4 nodes longer; within a period of Ruckig's continuous optimum (2.2056 s).
    bj = baseline(COB, task((1.5, 0.0, 0.0)), 0.0)
    assert bj.phases == (("drive", b.n + 4),)
    assert_baseline_feasible(bj, task((1.5, 0.0, 0.0)))
    t = jerk_time(1.5, LIM.drive_speed, LIM.drive_accel, LIM.drive_jerk)
    assert t == pytest.approx(2.2056, abs=1e-4)
    assert abs(bj.duration - t) < DT


@pytest.mark.parametrize("d", [1e-4, 0.01, 0.1, 0.479, 1.5, 4.0])
def test_jerk_limited_ramp_keeps_distance_rate_accel_and_jerk(d: float) -> None:
    v, a, j = LIM.drive_speed, LIM.drive_accel, LIM.drive_jerk
    r = ramp(d, v, a, DT, jerk=j)
    assert DT * r.sum() == pytest.approx(d, rel=1e-12)
    assert r[-1] == 0.0 and np.abs(r).max() <= v * (1 + 1e-12)
    acc = np.diff(np.concatenate([[0.0], r, [0.0]])) / DT
    assert np.abs(acc).max() <= a * (1 + 1e-12)
    # the jerk from rest (zero acceleration before the first row) included
    assert np.abs(np.diff(np.concatenate([[0.0], acc]))).max() / DT <= j
    # Never faster than the continuous optimum by more than the grid can gain, and within a
    # few periods of it (a moving average is the optimum where the acceleration saturates).
    t = jerk_time(d, v, a, j)
    assert t - 2 * DT <= len(r) * DT <= t + 6 * DT
    # A profile that already keeps the jerk is left as it is.
    np.testing.assert_array_equal(jerk_limited(r, j, DT), r)


def test_baseline_detours_around_an_obstacle() -> None:
    t = task((1.0, 0.0, 0.0), obstacles=(Obstacle("circle", (0.5, 0.0, 0.1)),), clearance=0.2)
    b = baseline(COB, t, 0.0)
    assert_baseline_feasible(b, t)
    assert len(b.path) > 2  # the straight line is blocked


def test_baseline_meets_via_poses_at_rest() -> None:
    t = task((0.4, 0.0, 0.0), via=((0.2, 0.2, 0.5),))
    b = baseline(COB, t, 0.0)
    assert_baseline_feasible(b, t)
    (k,) = b.via_nodes
    np.testing.assert_allclose(b.pose[k], [0.2, 0.2, 0.5], atol=1e-9)
    assert np.abs(b.speed[k]).max() == 0.0


# --------------------------------------------------------------------------- pose to pose
def test_short_translation_is_the_discrete_bang_bang_time() -> None:
    t = task((0.3, 0.0, 0.0))
    res = plan_poses(COB, t, initial_steer=0.0, jerk=False)
    assert_valid_pose_plan(res, t, jerk=False)
    n = bang_bang_steps(0.3, LIM.drive_speed, LIM.drive_accel, DT)
    assert res.duration == pytest.approx(n * DT)
    # Not shorter than the continuous optimum by more than the output grid can gain.
    assert res.duration >= bang_bang_time(0.3, LIM.drive_speed, LIM.drive_accel) - DT
    assert res.run is not None
    np.testing.assert_allclose(res.run.pose[:, 1:], 0.0, atol=1e-9)


def test_short_translation_is_jerk_limited_and_near_ruckigs_time() -> None:
    """The default plan keeps the jerk limits (checked in assert_valid_pose_plan): longer
    than the bang-bang plan, within a period or two of the continuous jerk-limited optimum."""
    t = task((0.3, 0.0, 0.0))
    res = plan_poses(COB, t, initial_steer=0.0)
    assert_valid_pose_plan(res, t)
    fast = plan_poses(COB, t, initial_steer=0.0, jerk=False)
    assert fast.run is not None and res.run is not None
    assert res.duration > fast.duration
    tj = jerk_time(0.3, LIM.drive_speed, LIM.drive_accel, LIM.drive_jerk)
    assert tj - DT <= res.duration <= tj + 2 * DT
    # The plan without jerk rows jumps in acceleration; the check finds it with jerk=True.
    assert peak_jerks(fast.run.steer_rate, fast.run.wheel_speed)[1] > 2 * LIM.drive_jerk
    probs, vals = check_plan(COB, fast.run, task=t, jerk=True)
    assert any("drive jerk" in p for p in probs)
    assert vals["peak_wheel_jerk"] == pytest.approx(plan_jerk(fast.run)[1])
    probs, _ = check_plan(COB, res.run, task=t, jerk=True)
    assert probs == []
    # the plan's summary (and icmplan plan's table) shows the peak jerks against the limits
    s = res.summary()
    assert s["peak_wheel_jerk"] == pytest.approx(plan_jerk(res.run)[1])
    assert 0.9 < s["peak_wheel_jerk_ratio"] <= 1 + 1e-6


def test_translate_and_turn_is_faster_than_the_baseline() -> None:
    t = task((0.1, 0.0, 0.3))
    res = plan_poses(COB, t, initial_steer=0.0)
    assert_valid_pose_plan(res, t)
    assert res.info["source"] == "optimiser"
    assert res.duration < 0.8 * res.baseline_duration
    assert res.solves >= 2 and res.iterations > 0 and res.solve_time > 0


def test_an_option_ipopt_refuses_is_an_error_not_the_baseline() -> None:
    """``linear_solver`` ma57 (not in this IPOPT): every solve returned Invalid_Option, which
    the search read as infeasible probes, and the baseline came back as "optimal"."""
    with pytest.raises(InputError, match=r"planner: the solver refused.*'linear_solver'"):
        plan_poses(COB, task((0.1, 0.0, 0.3)), initial_steer=0.0, options={"linear_solver": "ma57"})


def test_a_probe_that_did_not_converge_is_not_called_a_proof() -> None:
    """Bisection counts an N whose solve twice did not converge as infeasible; the message
    says so instead of "one step less found infeasible"."""
    res = plan_poses(
        COB, task((0.1, 0.0, 0.3)), initial_steer=0.0, options={"max_iter": 1}, free_time=False
    )
    assert res.success and res.info["source"] == "baseline"
    assert "did not converge (not proven infeasible)" in res.message
    assert "found infeasible" not in res.message


def test_free_initial_angles_are_chosen_and_recorded() -> None:
    # Sideways: with the angles free the wheels start at ±pi/2, no turning phase at all.
    t = task((0.0, 0.3, 0.0))
    res = plan_poses(COB, t, initial_steer=None, jerk=False)
    assert_valid_pose_plan(res, t, jerk=False)
    run = res.run
    assert run is not None and run.steer_init is not None
    np.testing.assert_allclose(np.cos(run.steer_init), 0.0, atol=1e-6)
    assert res.duration == pytest.approx(
        bang_bang_steps(0.3, LIM.drive_speed, LIM.drive_accel, DT) * DT
    )
    fixed = plan_poses(COB, t, initial_steer=0.0, jerk=False)
    assert fixed.success and fixed.duration > res.duration


def test_via_pose_is_passed_at_its_node() -> None:
    t = task((0.2, 0.0, 0.0), via=((0.1, 0.05, 0.0),))
    res = plan_poses(COB, t, initial_steer=0.0)
    assert_valid_pose_plan(res, t)
    (k,) = res.info["via_nodes"]
    assert res.run is not None
    np.testing.assert_allclose(res.run.pose[k], [0.1, 0.05, 0.0], atol=1e-3)
    assert res.info["via_error_m"] <= 1e-3


def test_heading_is_reached_by_the_shorter_turn() -> None:
    # 350 degrees is -10 degrees: the plan turns by -10, not +350.
    t = task((0.0, 0.0, math.radians(350.0)))
    res = plan_poses(COB, t, initial_steer=None)
    assert res.success, res.message
    assert res.run is not None
    assert res.run.pose[-1, 2] == pytest.approx(math.radians(-10.0), abs=1e-3)


def test_free_time_is_no_longer_than_bisection() -> None:
    # One free-time solve replaces the search over N; bisection remains the fallback.
    t = task((0.1, 0.0, 0.3))
    ft = plan_poses(COB, t, initial_steer=0.0)
    bi = plan_poses(COB, t, initial_steer=0.0, free_time=False)
    assert_valid_pose_plan(ft, t)
    assert_valid_pose_plan(bi, t)
    assert ft.info["method"] == "free_time" and bi.info["method"] == "bisection"
    assert ft.duration <= bi.duration + 1e-12
    assert ft.solves < bi.solves
    assert ft.status is PlanStatus.OPTIMAL and ft.status == "optimal"
    # The free-time solution that became the plan ran at a step c·dt with c ≤ 1 (slowed onto
    # the grid), and one step less needed c > 1. (Here 36 steps at c = 0.97: the jerk rows
    # bound the jerk on the grid, c² times the solution's, so c < 35/36 does not mean that
    # 35 steps do; the solve on 35 said c = 1.003, and bisection found 35 infeasible too.)
    log = ft.info["log"]
    (last,) = [e for e in log if e.get("verdict") == "feasible"]
    assert last["step_factor"] <= 1.0
    shorter = [e for e in log if e.get("free_time") and e["steps"] == last["steps"] - 1]
    assert (last["steps"] - 1) / last["steps"] < last["step_factor"] or (
        shorter and shorter[0]["step_factor"] > 1.0
    )


def test_the_rows_at_rest_after_a_plan_are_independent() -> None:
    # At rest the wheel rows repeat what the node before says: the goal node has its angles
    # (zero rate), on the ICM it was on, and its W speed rows all say rho = 0; a node held at
    # rest after it repeats everything once more. Held by bounds alone those rows were
    # linearly dependent (45 of them on p2p_park), and IPOPT regularised the Hessian in every
    # iteration. At the solution of a plan, the rows that still constrain the goal node, the
    # nodes after it and the node before must be independent where the solver stops.
    import casadi as ca

    from icmplan.planner.geometry import pose_targets
    from icmplan.planner.pose_nlp import POSE_WEIGHTS, SLACK_WEIGHT, PoseNLP, retime
    from icmplan.planner.poses import _baseline_traj

    t = task((0.1, 0.0, 0.0))
    base = baseline(COB, t, 0.0)
    steps, n = base.n, base.n + 5
    targets = np.array(pose_targets(t))
    start = np.asarray(t.start, float)
    nlp = PoseNLP(COB, n, t, False, POSE_WEIGHTS, {}, jerk=True)
    ref = retime(_baseline_traj(base, start, COB.n_wheels), steps, n)
    z0 = nlp.pack(ref, [steps - 1], targets)
    ok, _, z, _, _ = nlp.solve(
        steps, [steps - 1], targets, z0, start, base.steer_init, SLACK_WEIGHT
    )
    assert ok
    lb, ub, lbg, ubg, _ = nlp._rest_bounds(steps, z0)
    par = nlp.params([steps - 1], targets, start, SLACK_WEIGHT)
    g, jac = nlp.solver.get_function("nlp_jac_g")(z, par)
    g, jac = np.asarray(g).ravel(), np.asarray(ca.DM(jac).full())
    tol = 1e-7
    fixed = lb == ub
    free = ~fixed & (z - lb > tol) & (ub - z > tol)
    active = (lbg == ubg) | (np.abs(g - lbg) < tol) | (np.abs(g - ubg) < tol)
    rows = active & (nlp.g_node >= steps - 2)
    a = jac[rows][:, free]
    assert a.shape[0] > 20
    assert np.linalg.matrix_rank(a) == a.shape[0]
    # The plan's last ICM is the one its wheels are on: the node before's.
    np.testing.assert_array_equal(z[nlp.lay.direction[steps - 1]], z[nlp.lay.direction[steps - 2]])


def test_a_second_run_loads_the_solvers_from_the_cache(tmp_path: Path) -> None:
    t = task((0.1, 0.0, 0.3))
    first = plan_poses(COB, t, initial_steer=0.0, cache=tmp_path)
    second = plan_poses(COB, t, initial_steer=0.0, cache=SolverCache(tmp_path))
    assert first.info["cache"]["misses"] >= 1
    assert second.info["cache"] == {"hits": first.info["cache"]["misses"], "misses": 0}
    assert first.run is not None and second.run is not None
    np.testing.assert_array_equal(first.run.steer, second.run.steer)
    # Another obstacle is another structure; a damaged entry is rebuilt, not trusted.
    k1 = SolverCache.key("pose", {"obstacles": []})
    assert k1 != SolverCache.key("pose", {"obstacles": [["circle", [1.0, 0.0, 0.1]]]})
    for f in tmp_path.glob("*.casadi"):
        f.write_bytes(b"not a solver")
    third = plan_poses(COB, t, initial_steer=0.0, cache=tmp_path)
    assert third.info["cache"]["hits"] == 0 and third.duration == first.duration


def test_plan_cli_cache_option(tmp_path: Path) -> None:
    from icmplan.cli import main

    toml = tmp_path / "t.toml"
    toml.write_text("initial_steer = 0.0\n[poses]\nstart = [0, 0, 0]\ngoal = [0.2, 0, 0]\n")
    cache = tmp_path / "cache"
    counts = []
    for _ in range(2):
        assert main(["plan", str(toml), "--cache", str(cache), "--json", str(tmp_path / "s")]) == 0
        counts.append(len(list(cache.glob("pose-*.casadi"))))
    # the coarse solve (no jerk rows) and the solves on the grid; the second run adds none
    assert counts[0] == counts[1] == 2
    assert json.loads((tmp_path / "s").read_text())["plan_success"]


def test_plan_cli_no_jerk(tmp_path: Path) -> None:
    from icmplan.cli import main

    toml = tmp_path / "t.toml"
    toml.write_text("initial_steer = 0.0\n[poses]\nstart = [0, 0, 0]\ngoal = [0.2, 0, 0]\n")
    runs = {}
    for flags in ((), ("--no-jerk",)):
        out = tmp_path / f"plan{len(flags)}.npz"
        assert main(["plan", str(toml), "--out", str(out), *flags]) == 0
        runs[flags] = load_run(out)
    jerky, smooth = runs[("--no-jerk",)], runs[()]
    assert jerky.n < smooth.n
    assert plan_jerk(smooth)[1] <= LIM.drive_jerk * (1 + 1e-6) < plan_jerk(jerky)[1]


def test_plan_cli_cache_option_on_a_command_scenario(tmp_path: Path) -> None:
    from icmplan.cli import main

    toml = tmp_path / "c.toml"
    toml.write_text(
        'duration = 0.6\n[commands]\ninterp = "hold"\n'
        "points = [[0.0, 0.2, 0.0, 0.0], [0.3, 0.2, 0.0, 0.3]]\n"
    )
    cache = tmp_path / "cache"
    for _ in range(2):
        assert main(["plan", str(toml), "--cache", str(cache), "--json", str(tmp_path / "s")]) == 0
    assert len(list(cache.glob("track-*.casadi"))) == 1
    assert json.loads((tmp_path / "s").read_text())["plan_success"]


def test_goal_equal_to_start_is_a_single_row_at_rest() -> None:
    res = plan_poses(COB, task((0.0, 0.0, 0.0)), initial_steer=0.0)
    assert res.success and res.run is not None and res.run.n == 1
    assert np.all(res.run.wheel_speed == 0.0)


def test_plan_run_file_round_trip_and_summary(tmp_path: Path) -> None:
    sc = Scenario(name="short", poses=task((0.2, 0.0, 0.0)), initial_steer=0.0)
    res = plan(COB, sc)
    assert res.success and res.run is not None
    path = tmp_path / "plan.npz"
    res.run.save(path)
    back = load_run(path)
    np.testing.assert_array_equal(back.steer, res.run.steer)
    assert back.meta["controller"]["name"] == "plan"
    assert back.meta["plan"]["mode"] == "pose"
    assert summarize(back)["violations"] == 0
    s = res.summary()
    json.dumps(s)  # JSON-serialisable
    for key in ("plan_duration", "plan_solve_s", "plan_iterations", "baseline_duration"):
        assert key in s
    assert s["plan_duration"] == pytest.approx(res.duration)
    assert "PlanResult(success=True" in repr(res)


def test_a_plan_file_is_a_reference_for_the_simulator(tmp_path: Path) -> None:
    from icmplan.controllers import make_controller
    from icmplan.sim import simulate

    t = task((1.0, 2.15, 0.5), start=(1.0, 2.0, 0.5))
    res = plan_poses(COB, t, initial_steer=None)
    assert res.success and res.run is not None
    res.run.save(tmp_path / "plan.npz")
    ref = reference(load_run(tmp_path / "plan.npz"))
    np.testing.assert_array_equal(ref.commands, res.run.twist)
    np.testing.assert_allclose(ref.initial_steer, res.run.initial_steer)
    np.testing.assert_allclose(ref.start_pose, t.start)
    # The plan starts at the task's start pose, in the world frame.
    np.testing.assert_allclose(res.run.pose[-1], t.goal, atol=1e-3)
    run = simulate(COB, ref.commands, make_controller("pid", COB), initial_steer=ref.initial_steer)
    assert run.n == res.run.n


def test_the_default_mpc_executes_a_default_plan_exactly() -> None:
    """Plan, then execute the plan as ``icmplan sim TASK --reference PLAN`` does: the MPC with
    its defaults (jerk rows, preview of the plan) behind the Ruckig smoother. The plan keeps
    the jerk limits, so the MPC follows it exactly: the same twist every step, the same end.
    (A plan without jerk rows jumps in acceleration; the same MPC then ended 82-129 mm from
    it.) The plan reaches the drive-speed limit and brakes from it at the jerk limit: the
    MPC's continuous room-to-brake test a·|a|/(2J) rejected that (tracking 0.016 m/s here).
    The budget is unlimited so that a late solve on a busy machine cannot interfere."""
    t = task((1.0, 0.3, 0.8))  # far enough to reach the drive-speed limit
    res = plan_poses(COB, t, initial_steer=0.0)
    assert_valid_pose_plan(res, t)
    assert res.run is not None
    assert summarize(res.run)["peak_wheel_speed_ratio"] > 0.99
    run, _ = execute(res.run)
    assert np.all(run.mode == 0)
    assert summarize(run)["tracking_rms"] < 1e-9
    np.testing.assert_allclose(run.pose[-1], res.run.pose[-1], atol=1e-6)


def test_sim_reference_starts_at_the_plans_start_pose(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Issue 14.8: `icmplan sim --reference` integrated the pose from the origin and compared
    # it with the plan's world pose. A plan that starts away from the origin shows it.
    from icmplan.cli import main

    t = task((1.0, 2.15, 0.5), start=(1.0, 2.0, 0.5))
    res = plan_poses(COB, t, initial_steer=None)
    assert res.success and res.run is not None
    res.run.save(tmp_path / "plan.npz")
    toml = tmp_path / "task.toml"
    toml.write_text("[poses]\nstart = [1.0, 2.0, 0.5]\ngoal = [1.0, 2.15, 0.5]\n")
    out = tmp_path / "exec.npz"
    argv = ["sim", str(toml), "--reference", str(tmp_path / "plan.npz"), "--no-smooth"]
    assert main([*argv, "--out", str(out)]) == 0
    run = load_run(out)
    np.testing.assert_allclose(run.meta["start_pose"], t.start)
    # The first step moves a few mm at most: the executed path starts at the plan's start ...
    assert np.hypot(*(run.pose[0, :2] - np.asarray(t.start[:2]))) < 0.01
    # ... and ends at the plan's end, in the same (world) frame (from the origin it would end
    # 2.4 m away). Exactly so with an unlimited budget (the test above); here a solve that
    # runs out of time on a busy machine may leave the plan for a few steps.
    assert np.hypot(*(run.pose[-1, :2] - res.run.pose[-1, :2])) < 0.1
    assert abs(run.pose[-1, 2] - res.run.pose[-1, 2]) < 0.05
    line = [ln for ln in capsys.readouterr().out.splitlines() if "final pose vs plan" in ln]
    assert line and float(line[0].split(":")[1].split("mm")[0]) < 100.0


def test_progress_is_reported() -> None:
    calls: list[tuple[int, int]] = []
    res = plan_poses(
        COB, task((0.2, 0.0, 0.0)), initial_steer=0.0, progress=lambda d, n: calls.append((d, n))
    )
    assert res.success
    assert calls and all(0 < d <= n for d, n in calls)


# --------------------------------------------------------------------------- bad input
def test_goal_inside_an_obstacle_is_an_input_error(tmp_path: Path) -> None:
    ob = Obstacle("circle", (1.0, 0.0, 0.3))
    with pytest.raises(InputError, match="goal lies inside obstacles"):
        plan_poses(COB, task((1.0, 0.1, 0.0), obstacles=(ob,)))
    f = tmp_path / "bad.toml"
    f.write_text(
        "[poses]\nstart = [0.0, 0.0, 0.0]\ngoal = [1.0, 0.1, 0.0]\n"
        "obstacles = [{ circle = [1.0, 0.0, 0.3] }]\n"
    )
    with pytest.raises(InputError, match="inside obstacles"):
        load_scenario(f)


def test_unreachable_goal_is_reported_not_planned() -> None:
    # A ring of boxes around the goal: no collision-free path gets in.
    walls = (
        Obstacle("box", (0.8, -0.4, 1.6, -0.3)),
        Obstacle("box", (0.8, 0.3, 1.6, 0.4)),
        Obstacle("box", (0.8, -0.4, 0.9, 0.4)),
        Obstacle("box", (1.5, -0.4, 1.6, 0.4)),
    )
    res = plan_poses(COB, task((1.2, 0.0, 0.0), obstacles=walls, clearance=0.1))
    assert not res.success
    assert res.status == "unreachable"
    assert "no collision-free path reaches the goal" in res.message
    assert res.run is None
    assert res.summary()["plan_success"] is False


def test_too_short_max_duration_is_an_infeasibility_report() -> None:
    res = plan_poses(COB, task((0.5, 0.0, 0.0)), initial_steer=0.0, max_duration=0.5)
    assert not res.success
    assert res.status == "infeasible"
    assert "max_duration" in res.message and res.run is None
    with pytest.raises(InputError, match="max_duration"):
        plan_poses(COB, task((0.5, 0.0, 0.0)), max_duration=-1.0)


@pytest.mark.parametrize(
    ("via", "match"),
    [
        (((0.0, 0.0, 0.0),), "coincides with the start pose"),
        (((0.5, 0.0, 2 * math.pi),), "coincides with the goal"),
        (((0.2, 0.0, 0.0), (0.2, 0.0005, 0.0)), r"via\[1\] coincides with via\[0\]"),
    ],
)
def test_inconsistent_via_poses_are_input_errors(via: tuple, match: str) -> None:
    with pytest.raises(InputError, match=match):
        plan_poses(COB, task((0.5, 0.0, 0.0), via=via))


def test_initial_angles_must_agree_on_one_icm() -> None:
    with pytest.raises(InputError, match="do not agree on one ICM"):
        plan_poses(COB, task((0.5, 0.0, 0.0)), initial_steer=[0.0, 1.0, 0.0, 0.0])
    with pytest.raises(InputError, match="initial_steer"):
        plan_poses(COB, task((0.5, 0.0, 0.0)), initial_steer=[0.0, 0.0])


def test_non_finite_poses_are_input_errors() -> None:
    with pytest.raises(InputError, match="finite"):
        plan_poses(COB, task((math.nan, 0.0, 0.0)))


@pytest.mark.parametrize(
    "text",
    [
        "[poses]\nstart = [0.0, 0.0, 0.0]\n",  # no goal
        "[poses]\nstart = [0.0, 0.0]\ngoal = [1.0, 0.0, 0.0]\n",  # start of 2 numbers
        "duration = 2.0\n[poses]\nstart = [0.0, 0.0, 0.0]\ngoal = [1.0, 0.0, 0.0]\n",
        "[poses]\nstart = [0.0, 0.0, 0.0]\ngoal = [1.0, 0.0, 0.0]\nvia = [0.5, 0.0, 0.0]\n",
        "[poses]\nstart = [0.0, 0.0, 0.0]\ngoal = [1.0, 0.0, 0.0]\nclearance = -0.1\n",
        "[poses]\nstart = [0.0, 0.0, 0.0]\ngoal = [1.0, 0.0, 0.0]\n[commands]\n",
        "[poses\nstart = [0.0, 0.0, 0.0]\n",  # malformed TOML
    ],
)
def test_malformed_pose_scenarios_are_input_errors(tmp_path: Path, text: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(InputError):
        load_scenario(f)


def test_bad_commands_are_input_errors() -> None:
    cmd = np.zeros((20, 3))
    cmd[5, 1] = np.nan
    with pytest.raises(InputError, match="row 5"):
        plan_commands(COB, cmd)
    with pytest.raises(InputError, match="shape"):
        plan_commands(COB, np.zeros((20, 2)))
    with pytest.raises(InputError, match="window"):
        plan_commands(COB, np.zeros((20, 3)), window=10, lookahead=10)


# --------------------------------------------------------------------------- command tracking
def test_tracking_plan_is_within_limits_and_tracks() -> None:
    cmd = step_command(80, 40, (0.3, 0.0, 0.0), (0.3, 0.0, 0.5))
    res = plan_commands(COB, cmd, scenario="step")
    assert res.success, res.message
    assert res.mode == "track" and res.run is not None
    s = res.summary()
    assert s["violations"] == 0 and s["execution_error"] <= 1e-9
    np.testing.assert_array_equal(res.run.cmd, cmd)
    assert s["tracking_rms"] < 0.03
    assert res.duration == pytest.approx(80 * DT)


def test_tracking_plan_anticipates_a_change_of_command() -> None:
    # Forward, then sideways at row 40: the wheels must turn by pi/2. Knowing it, the plan
    # starts turning them before the change.
    cmd = step_command(80, 40, (0.2, 0.0, 0.0), (0.0, 0.2, 0.0))
    res = plan_commands(COB, cmd)
    assert res.success and res.run is not None
    assert np.abs(res.run.steer_rate[:40]).max() > 1.0


def test_windows_give_the_same_plan_as_one_solve() -> None:
    cmd = step_command(150, 70, (0.3, 0.0, 0.3), (0.2, 0.1, -0.3))
    one = plan_commands(COB, cmd, method="windows")
    win = plan_commands(COB, cmd, method="windows", window=60, lookahead=25)
    assert one.success and win.success
    assert win.info["windows"] == 4
    assert win.summary()["violations"] == 0
    assert one.run is not None and win.run is not None
    assert win.summary()["tracking_rms"] == pytest.approx(
        one.summary()["tracking_rms"], rel=0.05, abs=1e-4
    )


def test_splice_follows_exactly_and_solves_only_around_the_change() -> None:
    # Forward with rotation, then a sudden change at row 150 that the wheels cannot follow
    # exactly: the splice method follows the command exactly up to its window (starting
    # `lookahead` steps before the first step exact following cannot make), solves around
    # the change only, and follows exactly again after it.
    from icmplan.exact import follow
    from icmplan.kinematics import clamp_command
    from icmplan.state import WheelState

    # A start the wheels can follow within the jerk limits too (a linear ramp over 10 rows
    # jumps in acceleration: 75 m/s³ of drive jerk against 20).
    cmd = step_command(300, 150, (0.3, 0.0, 0.3), (0.2, 0.1, -0.3), ramp=50, smooth=True)
    steer0 = follow_start(cmd)
    res = plan_commands(COB, cmd, initial_steer=steer0, window=80, lookahead=20)
    assert res.success, res.message
    s = res.summary()
    assert s["violations"] == 0 and s["execution_error"] <= 1e-9
    assert s["peak_steer_jerk_ratio"] <= 1 + 1e-6 and s["peak_wheel_jerk_ratio"] <= 1 + 1e-6
    assert res.run is not None and 0 < res.info["exact_steps"] < 300
    at_rest = WheelState.at_rest(COB, steer0)
    exact = follow(COB, at_rest, clamp_command(COB, cmd)[0], accel=np.zeros(4))
    k0 = round(res.info["log"][0]["t0"] / DT)
    assert 140 < exact.feasible <= 150 and k0 == exact.feasible - 20
    np.testing.assert_array_equal(res.run.steer[:k0], exact.steer[:k0])
    # Exact again at the end: the wheels' twist is the command's.
    assert res.run.steer_actual is not None and res.run.speed_actual is not None
    twist, _ = estimate_twist(COB, res.run.steer_actual[-50:], res.run.speed_actual[-50:])
    np.testing.assert_allclose(twist, cmd[-50:], atol=1e-9)
    # No worse than optimising every step in windows.
    win = plan_commands(COB, cmd, initial_steer=steer0, method="windows", window=80, lookahead=20)
    assert s["tracking_rms"] <= win.summary()["tracking_rms"] * 1.05 + 1e-6


@pytest.mark.integration
def test_the_default_mpc_executes_a_default_command_plan_exactly() -> None:
    """A command plan, executed as ``icmplan sim SCENARIO --reference PLAN`` does (the default
    MPC behind the Ruckig smoother, the plan previewed): the plan keeps the jerk limits, so
    the MPC follows it exactly, step for step. The command's sudden change is beyond them:
    the plan without jerk rows has 8.9 times the steering jerk limit, and the same MPC tracked
    that plan to 0.0067 m/s and ended 0.7 mm from its end. The budget is unlimited so that a
    late solve on a busy machine cannot interfere."""
    cmd = step_command(150, 70, (0.3, 0.0, 0.3), (0.2, 0.1, -0.3), ramp=50, smooth=True)
    res = plan_commands(COB, cmd, initial_steer=follow_start(cmd))
    assert res.success and res.run is not None
    s = res.summary()
    assert s["peak_steer_jerk_ratio"] <= 1 + 1e-6 and s["peak_wheel_jerk_ratio"] <= 1 + 1e-6
    loose = plan_commands(COB, cmd, initial_steer=follow_start(cmd), jerk=False)
    assert loose.summary()["peak_steer_jerk_ratio"] > 2
    run, _ = execute(res.run)
    assert np.all(run.mode == 0)
    assert summarize(run)["tracking_rms"] < 1e-9
    np.testing.assert_allclose(run.pose[-1], res.run.pose[-1], atol=1e-6)


def test_the_check_flags_a_command_plans_jerk_from_rest_only() -> None:
    """A command plan's jerk is counted from rest at the start, not back to rest after its end
    (the command may end in motion): a plan that ends accelerating passes; the jerk-free plan
    of a sudden change is flagged with jerk=True, and only measured without."""
    from icmplan.planner.check import check_plan

    cmd = step_command(150, 70, (0.3, 0.0, 0.3), (0.2, 0.1, -0.3), ramp=50, smooth=True)
    loose = plan_commands(COB, cmd, initial_steer=follow_start(cmd), jerk=False)
    assert loose.run is not None
    probs, vals = check_plan(COB, loose.run, jerk=True)
    assert any("steering jerk" in p for p in probs)
    probs_off, vals_off = check_plan(COB, loose.run)
    assert not probs_off and vals_off["peak_steer_jerk"] == vals["peak_steer_jerk"]
    # Ending mid-ramp: back to rest after the last row would count a jerk the plan never has.
    # (0.6 m/s along 3s² − 2s³ over 40 rows, cut at its middle: 1.1 m/s² there)
    ramp = step_command(80, 80, (0.6, 0.0, 0.0), (0.6, 0.0, 0.0), ramp=40, smooth=True)[:20]
    res = plan_commands(COB, ramp, initial_steer=0.0)
    assert res.success and res.run is not None and res.solves == 0
    assert plan_jerk(res.run, to_rest=False)[1] <= LIM.drive_jerk < plan_jerk(res.run)[1]


@pytest.mark.integration
def test_the_mpc_follows_a_plan_that_steers_at_a_standstill_with_its_angles() -> None:
    """A plan that turns the wheels before the base moves (19 steps of zero twist): the twist
    alone does not say where they turn to, so the MPC given only the plan's twist lags it.
    With the plan's angles too (``set_reference_angles``, what ``icmplan sim --reference``
    does) it follows the plan exactly, standstill included."""
    cmd = np.zeros((150, 3))
    cmd[20:] = step_command(130, 130, (0.0, 0.3, 0.0), (0.0, 0.3, 0.0), ramp=50, smooth=True)
    res = plan_commands(COB, cmd, initial_steer=0.0)
    assert res.success and res.run is not None
    still = (np.abs(res.run.twist).max(axis=1) < 1e-9) & (
        np.abs(res.run.steer_rate).max(axis=1) > 0.1
    )
    assert still.sum() > 10
    twist_only, _ = execute(res.run, angles=False)
    assert np.abs(twist_only.steer - res.run.steer).max() > 0.1
    run, mpc = execute(res.run)
    np.testing.assert_allclose(run.steer, res.run.steer, atol=1e-6)
    assert summarize(run)["tracking_rms"] < 1e-9
    np.testing.assert_allclose(run.pose[-1], res.run.pose[-1], atol=1e-6)
    with pytest.raises(InputError, match="reference angles"):
        mpc.set_reference_angles(np.zeros((5, 3)))


def test_the_mpc_follows_a_plan_that_ends_steering_to_its_last_row() -> None:
    """A plan that ends with its wheels turning at 1 rad/s (here the exact following of a
    command whose direction turns; no solve): past its end the preview holds its last twist,
    which the wheels cannot follow from there (they would stop turning within a step). Given
    the plan's angles, the MPC knows where the plan ends and follows it exactly to its last
    row; with its twist only it hands the last 19 steps to the optimiser."""
    n = 120
    k = np.arange(n)
    s = np.clip(k / 50.0, 0.0, 1.0)
    q = np.clip((k - 50) / 50.0, 0.0, 1.0)
    heading = np.cumsum(3 * q**2 - 2 * q**3) * DT  # turning at up to 1 rad/s
    speed = 0.3 * (3 * s**2 - 2 * s**3)
    cmd = np.column_stack([speed * np.cos(heading), speed * np.sin(heading), np.zeros(n)])
    res = plan_commands(COB, cmd, initial_steer=0.0)
    assert res.success and res.solves == 0 and res.run is not None
    assert np.abs(res.run.steer_rate[-1]).min() > 0.9
    run, mpc = execute(res.run)
    np.testing.assert_allclose(run.steer, res.run.steer, atol=1e-9)
    assert summarize(run)["tracking_rms"] < 1e-9
    # The rows checked: the whole horizon within the plan, what is left near its end, the
    # whole horizon again past it (a longer command: the plan no longer says anything).
    rows = [mpc._reference_ahead(i * DT, 20)[1] for i in (0, 100, 101, 119, 120, 200)]
    assert rows == [20, 20, 19, 1, 20, 20]
    twist_only, _ = execute(res.run, angles=False)
    off = np.abs(twist_only.steer - res.run.steer).max(axis=1) > 1e-6
    assert not off[:100].any() and off[-10:].all()


def test_a_short_stretch_gets_the_short_window() -> None:
    # With the default window, a window before a stretch beyond the limits that ends soon
    # after it starts has lookahead + SPLICE_SHORT_KEEP nodes (its own solver); a long
    # stretch gets the full window.
    from icmplan.planner.tracking import SPLICE_SHORT_KEEP, splice_window

    window, lookahead = splice_window(COB)
    cmd = step_command(400, 200, (0.3, 0.0, 0.3), (0.2, 0.1, -0.3), ramp=50, smooth=True)
    res = plan_commands(COB, cmd, initial_steer=follow_start(cmd))
    assert res.success, res.message
    assert [e["nodes"] for e in res.info["log"]] == [lookahead + SPLICE_SHORT_KEEP]
    assert res.summary()["violations"] == 0 and res.info["exact_steps"] > 250
    assert window > lookahead + SPLICE_SHORT_KEEP


def test_a_command_the_wheels_can_follow_needs_no_solver() -> None:
    t = np.arange(400) * DT
    cmd = np.column_stack([0.3 + 0.05 * np.sin(t), 0.05 * np.sin(0.5 * t), 0.2 * np.cos(t)])
    s = np.arange(50) / 50.0
    cmd[:50] *= (3 * s**2 - 2 * s**3)[:, None]  # a gentle start from rest, jerk included
    res = plan_commands(COB, cmd, initial_steer=follow_start(cmd))
    assert res.success, res.message
    assert res.solves == 0 and res.build_time == 0.0 and res.info["exact_steps"] == 400
    assert res.summary()["tracking_rms"] < 1e-12 and res.summary()["violations"] == 0
    with pytest.raises(InputError, match="tracking method"):
        plan_commands(COB, cmd, method="both")  # type: ignore[arg-type]


def test_a_failed_splice_plan_is_planned_again_by_windows(monkeypatch: pytest.MonkeyPatch) -> None:
    # Exact following that lies (claims every step feasible, jumps the wheels by 1 rad each
    # step): the independent check rejects the splice plan, and the default falls back to
    # optimising every step; an explicit method does not.
    from icmplan import exact
    from icmplan.planner import tracking

    def lying_follow(
        platform: Platform, state: Any, commands: np.ndarray, accel: Any = None
    ) -> exact.Following:
        n = len(commands)
        steer = np.cumsum(np.ones((n, platform.n_wheels)), axis=0)
        return exact.Following(steer, np.zeros_like(steer), np.zeros((n, 3)), np.zeros(n, bool))

    monkeypatch.setattr(tracking, "follow", lying_follow)
    cmd = step_command(40, 20, (0.3, 0.0, 0.0), (0.3, 0.0, 0.4))
    spliced = plan_commands(COB, cmd, method="splice")
    assert not spliced.success and spliced.status == "check_failed"
    res = plan_commands(COB, cmd)
    assert res.success and "splice method failed" in res.message
    assert res.run is not None and res.run.meta["controller"]["settings"]["method"] == "windows"


def test_a_failed_window_is_a_result_not_an_exception() -> None:
    cmd = step_command(60, 30, (0.3, 0.0, 0.0), (0.0, 0.3, 0.4))  # needs a window
    for method in ("windows", None):
        res = plan_commands(COB, cmd, method=method, options={"max_iter": 1})
        assert not res.success and res.status == "solver_failed" and res.run is None
        assert res.message.startswith("window 1 (t = ") and res.mode == "track"


def follow_start(cmd: np.ndarray) -> np.ndarray:
    """The steering angles of the first moving row of ``cmd`` (so that no wheel must turn at
    the start)."""
    from icmplan.kinematics import twist_to_icm, wheel_setpoints

    k = int(np.argmax(np.abs(cmd).sum(axis=1) > 0))
    steer, _ = wheel_setpoints(COB, np.asarray(twist_to_icm(cmd[k], COB.d_max)), np.zeros(4))
    return np.asarray(steer)


def test_tracking_windows_share_one_solver_build() -> None:
    from icmplan.planner import tracking

    cmd = step_command(150, 70, (0.3, 0.0, 0.3), (0.2, 0.1, -0.3))
    before = tracking.BUILDS
    # 4 windows, the last one short
    res = plan_commands(COB, cmd, method="windows", window=60, lookahead=25)
    assert res.success and res.info["windows"] == 4
    assert tracking.BUILDS - before == 1
    assert res.info["cached"] is False


def test_ocp_shares_a_solver_of_the_same_structure() -> None:
    from icmplan.ocp import OCP, OCPSpec
    from icmplan.state import WheelState

    cmd = np.tile([0.2, 0.0, 0.1], (12, 1))
    spec = OCPSpec(COB, horizon=12)
    built = OCP(spec)
    deferred = OCP(spec, solver=False)
    assert deferred.solver is None and deferred.layout.n_x == built.layout.n_x
    st = WheelState.at_rest(COB, np.zeros(COB.n_wheels))
    np.testing.assert_array_equal(deferred.guess_hold(st, cmd).x, built.guess_hold(st, cmd).x)
    with pytest.raises(RuntimeError, match="solver=False"):
        deferred.solve(st, cmd)
    assert built.solver is not None
    shared = OCP(spec, solver=built.solver)
    a, b = built.solve(st, cmd), shared.solve(st, cmd)
    assert a.success and b.success
    np.testing.assert_allclose(a.guess.x, b.guess.x, atol=1e-9)
    with pytest.raises(ValueError, match="another structure"):
        OCP(OCPSpec(COB, horizon=13), solver=built.solver)
    # From the solver and the stored bounds: no symbolic build, the same layout and solve.
    light = OCP(spec, solver=built.solver, bounds=built.bounds())
    np.testing.assert_array_equal(light.layout.ubg, built.layout.ubg)
    assert light.layout.g_stage == built.layout.g_stage
    np.testing.assert_allclose(light.solve(st, cmd).guess.x, a.guess.x, atol=1e-9)
    with pytest.raises(RuntimeError, match="no symbolic NLP"):
        light.nlp()


def test_a_second_tracking_run_loads_its_solver_from_the_cache(tmp_path: Path) -> None:
    from icmplan.planner import tracking

    cmd = step_command(60, 30, (0.3, 0.0, 0.0), (0.3, 0.0, 0.4))
    kw: dict[str, Any] = {"method": "windows", "window": 40, "lookahead": 15}
    first = plan_commands(COB, cmd, cache=tmp_path, **kw)
    before = tracking.BUILDS
    second = plan_commands(COB, cmd, cache=SolverCache(tmp_path), **kw)
    assert tracking.BUILDS == before  # nothing built: the solver came from disk
    assert first.info["cached"] is False and second.info["cached"] is True
    assert len(list(tmp_path.glob("track-*.casadi"))) == 1
    assert first.run is not None and second.run is not None
    np.testing.assert_allclose(first.run.steer, second.run.steer, atol=1e-9)
    assert second.summary()["violations"] == 0
    # Another window size is another structure; a damaged entry is rebuilt.
    other = plan_commands(COB, cmd, method="windows", window=30, lookahead=10, cache=tmp_path)
    assert other.info["cached"] is False
    for f in tmp_path.glob("track-*.casadi"):
        f.write_bytes(b"not a solver")
    third = plan_commands(COB, cmd, cache=tmp_path, **kw)
    assert third.success and third.info["cached"] is False


def test_fatrop_tracks_as_ipopt_does_in_windows() -> None:
    # The same NLP on the OCP's stage structure (fatrop): a plan that passes the independent
    # check, with IPOPT's tracking, over windows that share one build.
    from icmplan.planner import tracking

    cmd = step_command(150, 70, (0.3, 0.0, 0.3), (0.2, 0.1, -0.3))
    kw: dict[str, Any] = {"method": "windows", "window": 60, "lookahead": 25}
    ref = plan_commands(COB, cmd, **kw)
    before = tracking.BUILDS
    fat = plan_commands(COB, cmd, solver="fatrop", **kw)
    assert fat.success, fat.message
    assert tracking.BUILDS - before == 1 and fat.info["windows"] == 4
    s = fat.summary()
    assert s["violations"] == 0 and s["execution_error"] <= 1e-9
    assert fat.run is not None and fat.run.meta["controller"]["settings"]["solver"] == "fatrop"
    assert s["tracking_rms"] == pytest.approx(ref.summary()["tracking_rms"], rel=0.02, abs=1e-5)


def test_tracking_solvers_are_separate_cache_entries(tmp_path: Path) -> None:
    cmd = step_command(40, 20, (0.3, 0.0, 0.0), (0.3, 0.0, 0.4))
    a = plan_commands(COB, cmd, method="windows", cache=tmp_path, solver="fatrop")
    b = plan_commands(COB, cmd, method="windows", cache=tmp_path)  # IPOPT: not fatrop's entry
    c = plan_commands(COB, cmd, method="windows", cache=tmp_path, solver="fatrop")
    assert a.success and b.success and c.success
    assert a.info["cached"] is False and b.info["cached"] is False
    assert c.info["cached"] is True
    assert len(list(tmp_path.glob("track-*.casadi"))) == 2
    with pytest.raises(InputError, match="tracking solver"):
        plan_commands(COB, cmd, solver="sqpmethod")  # type: ignore[arg-type]


def test_plan_dispatches_on_the_scenario() -> None:
    sc = Scenario(
        name="cmd",
        duration=1.0,
        times=np.array([0.0, 0.5]),
        values=np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]),
        interp="linear",
    )
    res = plan(COB, sc)
    assert res.success and res.mode == "track" and res.run is not None
    assert res.run.n == 50 and res.run.meta["scenario"] == "cmd"


# --------------------------------------------------------------------------- integration
@pytest.mark.integration
def test_p2p_translate_matches_the_analytic_minimum_time() -> None:
    """Jerk-limited (the default): within 0.5 % of Ruckig's continuous optimum, 2.2056 s (the
    plan on the 20 ms grid is 2.200 s: finite differences can gain a little of a period).
    Without jerk rows: within 1 % of the bang-bang time, 2.1096 s."""
    sc = load_scenario(ROOT / "problems/p2p_translate.toml")
    assert sc.poses is not None
    res = plan(COB, sc)
    assert_valid_pose_plan(res, sc.poses)
    t = jerk_time(1.5, LIM.drive_speed, LIM.drive_accel, LIM.drive_jerk)
    assert abs(res.duration - t) / t < 0.005
    fast = plan(COB, sc, jerk=False)
    assert_valid_pose_plan(fast, sc.poses, jerk=False)
    t = bang_bang_time(1.5, LIM.drive_speed, LIM.drive_accel)
    assert t == pytest.approx(2.1096, abs=1e-4)
    assert fast.duration >= t
    assert (fast.duration - t) / t < 0.01


@pytest.mark.integration
def test_tracking_plan_beats_the_mpc_on_the_same_command() -> None:
    from icmplan.controllers import make_controller
    from icmplan.sim import simulate

    cmd = step_command(100, 50, (0.3, 0.0, 0.0), (0.0, 0.2, 0.5))
    res = plan_commands(COB, cmd)
    assert res.success
    mpc = summarize(simulate(COB, cmd, make_controller("mpc", COB, budget_ms=1e6)))
    s = res.summary()
    assert s["violations"] == 0
    assert s["tracking_rms"] < mpc["tracking_rms"]


@pytest.mark.integration
def test_obstacle_is_kept_at_its_clearance() -> None:
    ob = Obstacle("circle", (0.3, 0.02, 0.05))
    t = task((0.6, 0.0, 0.0), obstacles=(ob,), clearance=0.1)
    res = plan_poses(COB, t, initial_steer=0.0)
    assert_valid_pose_plan(res, t)
    assert res.run is not None
    assert ob.distance(res.run.pose[:, :2]).min() >= 0.1 - 1e-6
    assert res.info["min_clearance_m"] >= 0.1 - 1e-6
