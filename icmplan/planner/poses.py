"""Pose to pose in minimum time.

The output grid stays the control period, so the limits are exactly the ones the modules see.
The plan with ``N`` steps is one solve of :class:`~icmplan.planner.pose_nlp.PoseNLP`: node
``N − 1`` pinned at rest (steering rates, speeds and rho zero, by bounds), the goal asked for
there and each via pose at its node, **elastically**: the pose may miss its target by a slack
priced at :data:`~icmplan.planner.pose_nlp.SLACK_WEIGHT` per m, an exact penalty (zero miss
whenever the target is reachable). So every solve has a solution, and an ``N`` that is too
short shows as a converged solve that misses, instead of IPOPT's slow and unreliable proof of
infeasibility. The nodes after ``N − 1`` are at rest; one build serves every
``N ≤ N_max``. The rest of the cost is the OCP's with small weights
(:data:`~icmplan.planner.pose_nlp.POSE_WEIGHTS`): a regulariser.

**Jerk-limited** (``jerk=True``, the default): the plan also keeps the platform's steering and
drive jerk limits (``steer_jerk``, ``drive_jerk``; SPEC names them the smoother's), from rest to
rest. The default MPC and the Ruckig smoother keep them too, so they execute such a plan
exactly (``icmplan sim TASK --reference PLAN``); a plan without them has accelerations that jump,
and a jerk-limited executor lags behind it. The baseline is jerk-limited too, the check checks
the jerk, and so does every solve except the coarse free-time estimate (below). ``jerk=False``
gives the rate- and acceleration-limited plans of earlier versions: shorter by a few periods,
found faster.

**Free time** (the default, :func:`free_time_steps`): the same NLP with a free step ``c·dt``
(:class:`~icmplan.planner.pose_nlp.PoseNLP` with ``free_time``) and the plan's duration in
the cost. A solution with ``c ≤ 1`` is a plan on the control grid as it stands (the same nodes
at step ``dt``, slowed by ``c``: every limit and equality still holds, the poses are the same),
so the executed plan is the optimiser's own nodes, checked by the independent check
(:func:`~icmplan.planner.check.check_plan`). One coarse free-time solve from the baseline
estimates ``N = ceil(n·c)``, and the solve over ``N`` nodes, repeated with ``N ← ceil(N·c)``
until ``N`` stays, gives the plan: usually two or three solves in all. With jerk limits the
coarse solve has no jerk rows (with them it did not converge) and starts from the baseline
without jerk limits; the estimate then grows by one ramp of the acceleration at the jerk limit
and the solves on the grid start from the coarse solution averaged over that ramp.

**Bisection** (the fallback when no free-time solution with ``c ≤ 1`` passes the check, and
``free_time=False``): feasibility is monotone in ``N`` (a plan can always wait at rest at the
goal), so the fewest steps are found by bisection on ``N`` (:func:`bisect_steps`). The upper
end is the baseline (:func:`~icmplan.planner.baseline.baseline`), feasible by construction and
checked; its length is ``N_max`` and it is the first warm start. Each further solve is
warm-started from the best plan so far (or the closest approach of the last solve), retimed to
the new ``N``. The lower end is 0.8 × a bound from the limits (the bang-bang time of the
straight-line distance, the rotation at the command limit). A probe is feasible when its plan
passes the check, and infeasible when its solve converged with a miss; a solve that did not
converge proves nothing and is retried once after a probe closer to the feasible end.

Either way the result is the shortest plan that passed the check, never longer than the
baseline (which is the plan itself when no shorter one is found:
``info["source"] == "baseline"``; ``info["method"]`` says which method found it).

Via poses are met at nodes placed in proportion to the baseline's arrival times at them (the
baseline is at rest at each via; the plan passes through them moving). Given that placement the
plan is minimum time; a free placement would need a combinatorial search and is not done.
Headings are angles: a goal or via heading is reached modulo 2·pi, by the shorter turn.

Steering angles at the start: ``initial_steer`` None leaves them free (the optimiser chooses
them; the run records them as ``steer_init``), a value fixes them. The OCP keeps every wheel on
one ICM also at standstill, so given angles must agree on one ICM (a pure translation or
rotation pattern does); otherwise :class:`~icmplan.errors.InputError`.

Bad input: a pose inside an obstacle, via poses that coincide with the start, the goal or the
preceding via (within 1 mm and 1 mrad: nothing to pass through, almost surely a mistake),
non-finite poses, inconsistent given angles: :class:`~icmplan.errors.InputError`. A goal or
via that no collision-free polyline reaches (enclosed by obstacles), or a ``max_duration``
shorter than any plan found: ``success=False`` with the reason, and no run.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icmplan.errors import InputError
from icmplan.ocp import Weights
from icmplan.planner.baseline import Baseline, Unreachable, baseline
from icmplan.planner.cache import SolverCache, as_cache
from icmplan.planner.check import GOAL_TOL_HEADING, GOAL_TOL_XY, check_plan
from icmplan.planner.geometry import icm_rows, pose_targets, wrap
from icmplan.planner.pose_nlp import POSE_WEIGHTS, SLACK_WEIGHT, PoseNLP, retime
from icmplan.planner.profiles import bang_bang_steps
from icmplan.planner.result import PlanResult, PlanStatus, Progress, plan_run
from icmplan.platform import Platform
from icmplan.runfile import Run
from icmplan.scenario import PoseTask

__all__ = ["bisect_steps", "plan_poses"]

#: The pose NLP is rebuilt for the shortest feasible N once that is below this fraction of its
#: nodes (a build costs about as much as a few dozen iterations of the longer NLP).
REBUILD_FRACTION = 0.75
REBUILD_MIN_NODES = 60

Traj = Mapping[str, np.ndarray]


def _validate_task(task: PoseTask) -> None:
    poses = [("start", task.start), *[(f"via[{i}]", v) for i, v in enumerate(task.via)]]
    poses.append(("goal", task.goal))
    for label, pose in poses:
        if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
            raise InputError(f"poses.{label} must be 3 finite numbers (x, y, heading)")
        for j, ob in enumerate(task.obstacles):
            if float(ob.distance(np.array(pose[:2], float))) < task.clearance:
                raise InputError(
                    f"poses.{label} lies inside obstacles[{j}] (clearance {task.clearance:g} m)"
                )
    if not math.isfinite(task.clearance) or task.clearance < 0:
        raise InputError("poses.clearance must be non-negative")

    def same(a: Sequence[float], b: Sequence[float]) -> bool:
        return bool(
            math.hypot(a[0] - b[0], a[1] - b[1]) <= GOAL_TOL_XY
            and abs(wrap(a[2] - b[2])) <= GOAL_TOL_HEADING
        )

    for i, v in enumerate(task.via):
        prev = ("the start pose", task.start) if i == 0 else (f"via[{i - 1}]", task.via[i - 1])
        if same(v, prev[1]):
            raise InputError(f"poses.via[{i}] coincides with {prev[0]}: nothing to pass through")
        if same(v, task.goal):
            raise InputError(f"poses.via[{i}] coincides with the goal: nothing to pass through")


def _lower_bound(platform: Platform, task: PoseTask, dt: float) -> int:
    """Nodes below which no plan is expected (0.8 × simple bounds from the limits)."""
    lim = platform.limits
    pts = [np.asarray(task.start[:2])] + [np.asarray(t[:2]) for t in pose_targets(task)]
    dist = sum(float(np.hypot(*(b - a))) for a, b in itertools.pairwise(pts))
    speed = (
        lim.drive_speed
        if lim.max_translation is None
        else min(lim.drive_speed, lim.max_translation)
    )
    nt = bang_bang_steps(dist, speed, lim.drive_accel, dt)
    turn = abs(float(pose_targets(task)[-1][2] - task.start[2]))
    wmax = lim.max_rotation if lim.max_rotation is not None else lim.drive_speed / platform.d_max
    nr = int(turn / (wmax * dt))
    return max(0, int(0.8 * max(nt, nr)) - 1)


@dataclass(frozen=True)
class PoseProblem:
    """The fixed data of one pose task: what every solve of a search shares.

    ``frac`` are the baseline's arrival fractions at the via poses (their nodes in a plan of
    any length, :meth:`nodes_for`); ``steer_init`` the given start angles (None: free).
    """

    platform: Platform
    task: PoseTask
    targets: np.ndarray
    frac: tuple[float, ...]
    steer_init: np.ndarray | None
    scenario: str
    settings: Mapping[str, Any]
    weights: Weights
    options: Mapping[str, Any]
    slack_weight: float
    cache: SolverCache | None = None
    jerk: bool = True

    @property
    def start(self) -> np.ndarray:
        return np.asarray(self.task.start, float)

    def nodes_for(self, steps: int) -> list[int]:
        """Nodes of the via poses (in proportion to the baseline's) and of the goal."""
        out: list[int] = []
        frac = self.frac
        for j, fr in enumerate(frac):
            lo_k = out[-1] + 1 if out else 0
            hi_k = steps - 2 - (len(frac) - 1 - j)
            out.append(min(max(lo_k, round(fr * steps) - 1), hi_k))
        return [*out, steps - 1]

    def verify(self, traj: Traj, steps: int) -> tuple[Run, list[str], dict[str, Any]]:
        """The run of the first ``steps`` nodes of ``traj`` and its independent check."""
        run, err = plan_run(
            self.platform,
            traj["steer"][:steps],
            traj["speed"][:steps],
            icm_rows(traj["rho"][:steps], traj["u"][:steps]),
            np.asarray(traj["s_init"], float),
            cmd=None,
            cmd_raw=None,
            pose0=self.start,
            scenario=self.scenario,
            settings=dict(self.settings),
            extra_meta={},
        )
        probs, vals = check_plan(
            self.platform,
            run,
            task=self.task,
            via_nodes=self.nodes_for(steps)[:-1],
            execution_error=err,
            jerk=self.jerk,
        )
        return run, probs, vals

    def build(self, n: int) -> PoseNLP:
        return PoseNLP(
            self.platform,
            n,
            self.task,
            self.steer_init is None,
            self.weights,
            self.options,
            jerk=self.jerk,
            cache=self.cache,
        )


@dataclass
class Search:
    """State and outcome of a search for the fewest steps: the best plan found (steps,
    trajectory, source), the largest N found infeasible, the per-solve log and the totals."""

    best: tuple[int, Traj, str] | None
    lo: int
    log: list[dict[str, Any]] = field(default_factory=list)
    solve_s: float = 0.0
    build_s: float = 0.0
    iterations: int = 0
    solves: int = 0

    def record(self, entry: dict[str, Any], elapsed: float, iterations: int) -> None:
        self.solve_s += elapsed
        self.iterations += iterations
        self.solves += 1
        self.log.append(entry)


def probe(
    prob: PoseProblem, nlp: PoseNLP, steps: int, ref: Traj, search: Search
) -> tuple[bool, bool, dict[str, np.ndarray], dict[str, Any]]:
    """One elastic solve with ``steps`` nodes warm-started from ``ref`` retimed; returns
    (the plan passed the check, the solver converged, the trajectory, the log entry; the entry
    is recorded in ``search``). The independent check decides, not the solver's status: a
    solve stopped at its iteration limit a few microns short of the goal is a valid plan, a
    "successful" one with a miss is not."""
    nodes = prob.nodes_for(steps)
    z0 = nlp.pack(retime(ref, steps, nlp.n), nodes, prob.targets)
    ok, status, z, it, el = nlp.solve(
        steps, nodes, prob.targets, z0, prob.start, prob.steer_init, prob.slack_weight
    )
    miss = nlp.slack(z)
    entry: dict[str, Any] = {
        "steps": steps,
        "status": status,
        "iterations": it,
        "solve_s": el,
        "miss": miss,
    }
    traj = nlp.unpack(z, steps)
    good = False
    if np.all(np.isfinite(z)) and miss <= GOAL_TOL_XY:
        _, probs, _ = prob.verify(traj, steps)
        entry["check"] = probs
        good = not probs
    search.record(entry, el, it)
    return good, ok, traj, entry


#: The free-time solve has the lower bound's nodes (at least this many): its step ``c·dt``
#: then comes out a little longer than the control period.
FREE_TIME_MIN_NODES = 10
#: IPOPT's iteration limit of the coarse free-time solve (the pose solves' is 150): Care-O-bot
#: 4's p2p_park needs 252 iterations there; at 150 it failed and bisection took 98 s instead
#: of 10 s for the same plan. The caller's ``options`` win.
COARSE_MAX_ITER = 400
#: Cost per second of plan in the free-time solve: small against the price of a miss (1 mm
#: costs as much as 1 s at the default slack weight × 10), large against the regulariser.
TIME_WEIGHT = 10.0
#: Free-time solves on the final grid at most (each moves the number of steps to ceil(n·c)).
FREE_TIME_SOLVES = 4
#: Nodes of the final free-time NLP beyond the first estimate (room for a longer plan).
FREE_TIME_MARGIN = 0.04


def free_time_solve(
    prob: PoseProblem, search: Search, base_traj: Traj, n_base: int
) -> tuple[int, dict[str, np.ndarray]] | None:
    """Minimum time in one solve: the plan on ``n`` nodes with a free step ``c·dt``
    (:class:`PoseNLP` with ``free_time``), warm-started from the baseline squeezed onto them.
    Returns the number of control steps it needs, ``ceil(n·c)``, and its trajectory mapped
    onto the control period (rates and speeds × c: the same motion on the same path, ``c``
    times faster, which :func:`~icmplan.planner.pose_nlp.retime` then stretches onto the
    steps); None when the solve failed (not converged, a miss, ``c`` at its bound)."""
    n = max(FREE_TIME_MIN_NODES, search.lo + 1)
    if n >= n_base:
        return None
    c0 = n_base / n
    c_hi = max(2.0, 1.5 * c0)
    t0 = time.perf_counter()
    nlp = PoseNLP(
        prob.platform,
        n,
        prob.task,
        prob.steer_init is None,
        prob.weights,
        {"max_iter": COARSE_MAX_ITER, **prob.options},
        free_time=True,
        c_bounds=(0.5, c_hi),
        time_weight=TIME_WEIGHT,
        jerk=False,
        cache=prob.cache,
    )
    search.build_s += time.perf_counter() - t0
    nodes = prob.nodes_for(n)
    guess = retime(base_traj, n, n)
    guess["rho"] = guess["rho"] / c0
    guess["speed"] = guess["speed"] / c0
    z0 = nlp.pack(guess, nodes, prob.targets, c=c0)
    weight = 10.0 * prob.slack_weight
    ok, status, z, it, el = nlp.solve(
        n, nodes, prob.targets, z0, prob.start, prob.steer_init, weight
    )
    c = nlp.step_factor(z)
    miss = nlp.slack(z)
    entry: dict[str, Any] = {
        "steps": n,
        "free_time": True,
        "step_factor": c,
        "duration": n * c * prob.platform.dt,
        "status": status,
        "iterations": it,
        "solve_s": el,
        "miss": miss,
    }
    search.record(entry, el, it)
    if not (ok and np.all(np.isfinite(z)) and miss <= GOAL_TOL_XY and c < 0.999 * c_hi):
        entry["verdict"] = "failed: bisection"
        return None
    traj = nlp.unpack(z, n)
    traj["rho"] = traj["rho"] * c
    traj["speed"] = traj["speed"] * c
    steps = math.ceil(n * c - 1e-6)
    entry["verdict"] = f"{steps} steps"
    return steps, traj


def _free_time_nlp(prob: PoseProblem, n: int, c_hi: float) -> PoseNLP:
    return PoseNLP(
        prob.platform,
        n,
        prob.task,
        prob.steer_init is None,
        prob.weights,
        prob.options,
        free_time=True,
        c_bounds=(0.5, c_hi),
        time_weight=TIME_WEIGHT,
        jerk=prob.jerk,
        cache=prob.cache,
    )


def free_time_steps(
    prob: PoseProblem,
    search: Search,
    guess: tuple[Traj, int],
    n_max: int,
    progress: Progress | None = None,
) -> bool:
    """Minimum time by free-time solves instead of a search over N.

    A plan on ``N`` nodes with step ``c·dt`` and ``c ≤ 1`` *is* a plan on the control grid:
    the same nodes (angles, directions, poses) at step ``dt``, i.e. slowed by ``c``, with
    rates, speeds and rho × c and normalised accelerations × c², which keeps every limit and
    every equality of the OCP (the coordination rows are linear in rho or free of it), and the
    poses (rho·dt per step is unchanged). So the executed plan is the free-time solution itself,
    mapped exactly, and then checked by the independent check. The jerk rows hold on the grid
    too (:func:`~icmplan.planner.pose_nlp._jerk_rows`: the grid's jerk is ``c²`` times the
    rows' value). One coarse solve without jerk rows (:func:`free_time_solve` from ``guess``,
    the baseline without jerk limits, and its number of steps) estimates ``N = ceil(n·c)``,
    plus one ramp of the acceleration at the jerk limit; then the free-time NLP with the jerk
    rows over ``N`` nodes (plus :data:`FREE_TIME_MARGIN`) is solved with the goal at node
    ``N − 1``, and ``N`` moves to ``ceil(N·c)`` until it stays (at most
    :data:`FREE_TIME_SOLVES` solves); every solution with ``c ≤ 1`` that passes the check is a
    plan, the shortest is kept. At the fixed point ``(N − 1)/N < c ≤ 1``: the free-time optimum
    needs more than ``N − 1`` periods. (With jerk rows, which bound the grid's jerk at ``c²``
    times their value, a ``c`` below ``(N − 1)/N`` does not mean that ``N − 1`` steps suffice;
    the solve on them says whether they do, with ``c ≤ 1`` or not.)
    Updates ``search``; False when bisection has to take over."""
    est = free_time_solve(prob, search, *guess)
    if progress is not None:
        progress(1, 3)
    if est is None:
        return False
    steps, ref = est
    if steps >= n_max:  # nothing shorter than the baseline (or max_duration) expected
        return search.best is not None
    # The estimate has no jerk rows (with them the coarse solve does not converge); the
    # jerk-limited plan is longer, by about one ramp of the acceleration at the jerk limit.
    if prob.jerk:
        m = _jerk_steps(prob.platform)
        steps = min(n_max - 1, steps + m)
        ref = _averaged(ref, m + 1, prob.start)
    n = min(n_max, steps + max(2, math.ceil(FREE_TIME_MARGIN * steps)))
    nlp = _free_time_nlp(prob, n, 1.5 * n_max / steps)
    search.build_s += nlp.build_s
    found: int | None = None
    for _ in range(FREE_TIME_SOLVES):
        nodes = prob.nodes_for(steps)
        z0 = nlp.pack(retime(ref, steps, n), nodes, prob.targets, c=1.0)
        _, status, z, it, el = nlp.solve(
            steps, nodes, prob.targets, z0, prob.start, prob.steer_init, 10 * prob.slack_weight
        )
        c = nlp.step_factor(z)
        entry: dict[str, Any] = {
            "steps": steps,
            "free_time": True,
            "step_factor": c,
            "duration": steps * c * prob.platform.dt,
            "status": status,
            "iterations": it,
            "solve_s": el,
            "miss": nlp.slack(z),
        }
        search.record(entry, el, it)
        if not (np.all(np.isfinite(z)) and entry["miss"] <= GOAL_TOL_XY):
            entry["verdict"] = "failed"
            break
        traj = nlp.unpack(z, n)
        traj["rho"] = traj["rho"] * c  # the same motion on the step dt: slowed (c ≤ 1)
        traj["speed"] = traj["speed"] * c
        if c <= 1.0:
            _, probs, _ = prob.verify(traj, steps)
            entry["check"] = probs
            if not probs and (found is None or steps < found):
                search.best = (steps, traj, "optimiser")
                found = steps
        entry["verdict"] = "feasible" if found == steps else "not a plan"
        nxt = math.ceil(steps * c - 1e-9)
        if nxt == steps or nxt > n or (found is not None and nxt >= found):
            break
        steps, ref = nxt, {k: v[:steps] if k != "s_init" else v for k, v in traj.items()}
    if progress is not None:
        progress(2, 3)
    return found is not None


def _averaged(traj: Traj, m: int, start: np.ndarray) -> dict[str, np.ndarray]:
    """``traj`` (from rest to rest) averaged over windows of ``m`` nodes, ``m − 1`` nodes
    longer: the warm start of the solves with jerk rows. The coarse solution's accelerations
    jump (it has no jerk rows); averaged, they ramp, as :func:`~icmplan.planner.profiles.
    jerk_limited` does for the baseline. The averaged nodes are off their ICMs by a little:
    a guess, not a plan. (p2p_park's first solve on the grid: 150 iterations without the
    average or over 11 nodes, 125 over the ramp's 6.)"""
    box = np.full(m, 1.0 / m)

    def avg(a: np.ndarray, before: np.ndarray) -> np.ndarray:
        a2 = a.reshape(len(a), -1)
        pad = np.vstack(
            [np.repeat(before.reshape(1, -1), m - 1, 0), a2, np.repeat(a2[-1:], m - 1, 0)]
        )
        out = np.stack([np.convolve(pad[:, j], box, "valid") for j in range(a2.shape[1])], axis=1)
        return out.reshape((len(out), *a.shape[1:]))

    w = traj["steer"].shape[1]
    u = avg(traj["u"], traj["u"][0])
    return {
        "steer": avg(traj["steer"], np.asarray(traj["s_init"], float)),
        "speed": avg(traj["speed"], np.zeros(w)),
        "rho": avg(traj["rho"], np.zeros(1)),
        "u": u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12),
        "pose": avg(traj["pose"], np.asarray(start, float)),
        "s_init": traj["s_init"],
    }


def _jerk_steps(platform: Platform) -> int:
    """Periods to ramp the steering or the drive acceleration from zero to its limit at the
    jerk limit, the longer of the two."""
    lim = platform.limits
    ramp_s = max(lim.steer_accel / lim.steer_jerk, lim.drive_accel / lim.drive_jerk)
    return math.ceil(ramp_s / platform.dt - 1e-9)


#: Start of bisection's verdict on an N whose solve did not converge twice (counted infeasible).
_UNCONVERGED = "infeasible (solver did not converge"


def bisect_steps(
    prob: PoseProblem,
    search: Search,
    hi: int,
    n_max: int,
    ref: Traj,
    progress: Progress | None = None,
) -> Search:
    """Bisection on the number of steps between ``search.lo`` (infeasible) and ``hi``
    (feasible: ``search.best``, or ``n_max + 1`` when nothing is known), warm-started from
    ``ref``. A probe is feasible when its plan passes the check, infeasible when the elastic
    solve converged with a miss; a solve that did not converge proves nothing: the next probe
    goes halfway to the feasible end (a closer warm start) and the undecided N is tried once
    more later, then counted infeasible. Updates and returns ``search``."""
    t_build = time.perf_counter()
    nlp = prob.build(n_max)
    search.build_s += time.perf_counter() - t_build
    lo = search.lo
    total = max(1, math.ceil(math.log2(max(hi - lo, 2))))
    undecided: dict[int, int] = {}
    pending: int | None = None
    while hi - lo > 1:
        if search.best is None:
            mid = n_max
        elif pending is not None:
            mid, pending = pending, None
        else:
            mid = (lo + hi) // 2
        good, ok, traj, entry = probe(prob, nlp, mid, ref, search)
        if good:
            entry["verdict"] = "feasible"
            hi = mid
            search.best = (mid, traj, "optimiser")
            ref = traj
            if hi < REBUILD_FRACTION * nlp.n and nlp.n - hi >= REBUILD_MIN_NODES:
                # Every node costs in every iteration: drop the idle tail.
                t_build = time.perf_counter()
                nlp = prob.build(hi)
                search.build_s += time.perf_counter() - t_build
                entry["rebuilt"] = hi
        elif ok or search.best is None:
            entry["verdict"] = "infeasible"
            lo = mid
            if search.best is None:
                break
            if ok:  # the closest approach in mid steps: a fair guess for the next N too
                ref = traj
        else:
            undecided[mid] = undecided.get(mid, 0) + 1
            closer = (mid + hi) // 2
            if undecided[mid] >= 2 or closer <= mid:
                entry["verdict"] = f"{_UNCONVERGED} twice)"
                lo = mid
            else:
                entry["verdict"] = "undecided"
                pending = closer
        if progress is not None:
            progress(min(search.solves, total), total)
    search.lo = lo
    return search


def _baseline_traj(base: Baseline, start: np.ndarray, w: int) -> dict[str, np.ndarray]:
    """The baseline as a trajectory (one row at rest when it is empty: already there)."""
    if base.n == 0:
        return {
            "steer": base.steer_init[None],
            "speed": np.zeros((1, w)),
            "rho": np.zeros(1),
            "u": np.array([[1.0, 0.0, 0.0]]),
            "pose": start[None],
            "s_init": base.steer_init,
        }
    return {
        "steer": base.steer,
        "speed": base.speed,
        "rho": base.rho,
        "u": base.direction,
        "pose": base.pose,
        "s_init": base.steer_init,
    }


def plan_poses(
    platform: Platform,
    task: PoseTask,
    *,
    initial_steer: Any = None,
    scenario: str = "",
    progress: Progress | None = None,
    max_duration: float | None = None,
    weights: Weights | None = None,
    options: Mapping[str, Any] | None = None,
    slack_weight: float = SLACK_WEIGHT,
    free_time: bool = True,
    jerk: bool = True,
    cache: SolverCache | str | Path | None = None,
) -> PlanResult:
    """Minimum-time motion from ``task.start`` through ``task.via`` to ``task.goal``, at rest at
    both ends, within the wheel limits, jerk included (see the module docstring for the
    formulation). (Long
    only by this documentation: the body validates, builds the baseline and the
    :class:`PoseProblem`, and hands over to :func:`free_time_steps` or :func:`bisect_steps`.)

    Parameters
    ----------
    platform : Platform
    task : PoseTask
        Poses ``(x, y, heading)``, m, m, rad, world frame; obstacles and clearance, m.
    initial_steer : None, float or array_like (W,)
        Steering angles at the start, rad; None = free (chosen by the planner).
    scenario : str
        Name recorded in the run's meta.
    progress : callable(done, total), optional
        Called after each solve with the solves done and the expected total.
    max_duration : float, optional
        Longest plan considered, s (default and at most: the baseline's duration).
    weights : Weights, optional
        Cost weights of the OCP (default :data:`POSE_WEIGHTS`).
    options : mapping, optional
        IPOPT options for the solves.
    slack_weight : float
        Price of missing a target, per m (heading × d_max), in the elastic solves.
    free_time : bool
        Find the number of steps with one free-time solve (:func:`free_time_steps`), with
        bisection as the fallback; False: bisection only (the method of earlier versions).
    jerk : bool
        Keep the platform's steering and drive jerk limits too (the default); False: rate and
        acceleration limits only (shorter plans, found faster, whose accelerations jump).
    cache : SolverCache, path or None
        Built solvers are loaded from and stored in this directory
        (:class:`~icmplan.planner.cache.SolverCache`); None builds every solver.

    Returns
    -------
    PlanResult
        ``mode="pose"``, ``baseline_duration`` set; ``info["source"]`` says whether the plan
        came from the optimiser or is the baseline itself, ``info["method"]`` how the number
        of steps was found (``"free_time"``, ``"bisection"``, ``"baseline"``).

    Raises
    ------
    InputError
        A pose inside an obstacle, non-finite poses, via poses coinciding with their neighbour
        or the goal, initial angles that do not agree on one ICM, a non-positive max_duration.
    """
    _validate_task(task)
    if max_duration is not None and not (math.isfinite(max_duration) and max_duration > 0):
        raise InputError(f"max_duration must be positive, got {max_duration!r}")
    dt = platform.dt
    weights = weights or POSE_WEIGHTS
    options = dict(options or {})
    free = initial_steer is None
    settings = {
        "mode": "pose",
        "max_duration": max_duration,
        "weights": asdict(weights),
        "options": options,
        "slack_weight": slack_weight,
        "initial_steer": "free" if free else "given",
        "jerk": jerk,
    }
    try:
        base = baseline(platform, task, initial_steer, jerk=jerk)
    except Unreachable as exc:
        return PlanResult(
            success=False,
            status=PlanStatus.UNREACHABLE,
            message=str(exc),
            mode="pose",
            solve_time=0.0,
            build_time=0.0,
            iterations=0,
            solves=0,
            duration=0.0,
            run=None,
        )
    n_base = max(base.n, 1)
    prob = PoseProblem(
        platform=platform,
        task=task,
        targets=np.array(pose_targets(task)),
        frac=tuple((k + 1) / n_base for k in base.via_nodes),
        steer_init=None if free else base.steer_init,
        scenario=scenario,
        settings=settings,
        weights=weights,
        options=options,
        slack_weight=slack_weight,
        cache=as_cache(cache),
        jerk=jerk,
    )
    base_traj = _baseline_traj(base, prob.start, platform.n_wheels)
    _, probs_b, _ = prob.verify(base_traj, n_base)
    if probs_b:  # a bug in the baseline, not bad input: say so loudly
        raise RuntimeError(f"planner: the baseline fails its own check: {'; '.join(probs_b)}")
    n_max = n_base
    if max_duration is not None:
        n_max = min(n_base, math.floor(max_duration / dt + 1e-9))
    best = (n_base, base_traj, "baseline") if n_max == n_base else None
    search = Search(best=best, lo=min(_lower_bound(platform, task, dt), n_max - 1))
    hi = n_max if best is not None else n_max + 1
    method = "baseline"
    if n_max >= 2 and hi - search.lo > 1:
        method = "free_time"
        # The coarse solve starts from the baseline without jerk limits (shorter, and the
        # solve from it converges; from the jerk-limited one it did not within 150 iterations).
        guess = (base_traj, n_base)
        if jerk:
            quick = baseline(platform, task, initial_steer, jerk=False)
            guess = (_baseline_traj(quick, prob.start, platform.n_wheels), quick.n)
        if not (free_time and free_time_steps(prob, search, guess, n_max, progress)):
            method = "bisection"
            bisect_steps(prob, search, hi, n_max, base_traj, progress)
    if progress is not None:
        progress(1, 1)
    return _pose_result(prob, base, search, max_duration, method)


def _pose_result(
    prob: PoseProblem,
    base: Baseline,
    search: Search,
    max_duration: float | None,
    method: str,
) -> PlanResult:
    """The :class:`PlanResult` of a finished search (its best plan checked once more)."""
    dt = prob.platform.dt
    log = search.log
    if search.best is None:
        last = log[-1] if log else {"status": "none", "miss": math.nan}
        return PlanResult(
            success=False,
            status=PlanStatus.INFEASIBLE,
            message=f"no plan within max_duration={max_duration:g} s reaches the goal (closest "
            f"miss {last['miss']:.3g} m, solver status {last['status']}; the baseline "
            f"takes {base.duration:.3f} s)",
            duration=0.0,
            run=None,
            info={"log": log, "method": method},
            mode="pose",
            solve_time=search.solve_s,
            build_time=search.build_s,
            iterations=search.iterations,
            solves=search.solves,
            baseline_duration=base.duration,
        )
    steps, best_traj, source = search.best
    run, probs, vals = prob.verify(best_traj, steps)
    assert not probs
    via_nodes = prob.nodes_for(steps)[:-1]
    plan_meta = {
        "mode": "pose",
        "source": source,
        "method": method,
        "baseline_duration": base.duration,
        "via_nodes": via_nodes,
        "solves": log,
        "obstacles": [{ob.kind: list(ob.values)} for ob in prob.task.obstacles],
        "clearance": prob.task.clearance,
        "goal": prob.targets[-1].tolist(),
    }
    run = Run(**{**run.arrays(), "meta": {**run.meta, "plan": plan_meta}})  # type: ignore[arg-type]
    proven = ""
    if search.lo == steps - 1 and log:
        # One step less is infeasible by the lower bound, a converged miss or the free-time
        # estimate, unless bisection only counted it so after two solves that did not converge.
        less = {e.get("verdict", "") for e in log if e.get("steps") == steps - 1}
        guessed = "infeasible" not in less and any(v.startswith(_UNCONVERGED) for v in less)
        proven = (
            "; one step less: the solver did not converge (not proven infeasible)"
            if guessed
            else "; one step less found infeasible"
        )
    if source == "baseline":
        msg = f"the baseline ({base.duration:.3f} s, {steps} steps) is the plan{proven}"
    else:
        msg = (
            f"minimum time {steps * dt:.3f} s ({steps} steps; baseline {base.duration:.3f} s)"
            f"{proven}"
        )
    info = {**vals, "source": source, "method": method, "log": log, "via_nodes": via_nodes}
    if prob.cache is not None:
        info["cache"] = {"hits": prob.cache.hits, "misses": prob.cache.misses}
    info["lower_bound"] = search.lo
    return PlanResult(
        success=True,
        status=PlanStatus.OPTIMAL,
        message=msg,
        duration=steps * dt,
        run=run,
        info=info,
        mode="pose",
        solve_time=search.solve_s,
        build_time=search.build_s,
        iterations=search.iterations,
        solves=search.solves,
        baseline_duration=base.duration,
    )
