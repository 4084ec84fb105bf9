"""Offline plans: a whole command profile tracked with the future known, or a minimum-time
motion from one pose to another, both on the optimal-control problem of :mod:`icmplan.ocp`.

:func:`plan` takes a platform and a :class:`~icmplan.scenario.Scenario` and returns a
:class:`PlanResult` whose ``run`` is a run file (SPEC §7) of the ideal execution of the plan: the
plan's wheel setpoints fed to the simulator's wheel modules (:class:`icmplan.sim.WheelModules`),
which follow a feasible sequence exactly, the achieved twist fitted from their motion
(:func:`~icmplan.kinematics.estimate_twist`) and the pose integrated from it
(:func:`~icmplan.kinematics.integrate_poses`); its metrics come from
:func:`icmplan.runfile.summarize`, as for a simulated run. Every row has mode 0 (optimiser).

The parts, each with the job its name says (imports go down this list, never up):

* :mod:`~icmplan.planner.profiles` — 1-D rest-to-rest bang-bang profiles;
* :mod:`~icmplan.planner.geometry` — angle wrap, ICM directions, pose targets;
* :mod:`~icmplan.planner.result` — :class:`PlanResult`, :class:`PlanStatus`, the run of a plan,
  :func:`reference`;
* :mod:`~icmplan.planner.cache` — built solvers on disk, keyed by their structure;
* :mod:`~icmplan.planner.check` — the independent check every plan passes;
* :mod:`~icmplan.planner.baseline` — the simple feasible motion and its path search;
* :mod:`~icmplan.planner.pose_nlp` — the pose-to-pose NLP built on the OCP;
* :mod:`~icmplan.planner.poses` — minimum time from pose to pose (:func:`plan_poses`);
* :mod:`~icmplan.planner.tracking` — command tracking (:func:`plan_commands`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from icmplan.kinematics import wheel_direction
from icmplan.ocp import Weights
from icmplan.planner.baseline import Baseline, Unreachable, baseline
from icmplan.planner.cache import SolverCache, default_cache_dir
from icmplan.planner.check import check_plan
from icmplan.planner.pose_nlp import POSE_WEIGHTS, SLACK_WEIGHT
from icmplan.planner.poses import plan_poses
from icmplan.planner.profiles import bang_bang_steps, bang_bang_time
from icmplan.planner.result import (
    PlanMode,
    PlanResult,
    PlanStatus,
    Progress,
    Reference,
    reference,
)
from icmplan.planner.tracking import TRACK_FLOOR, TRACK_WEIGHTS, TrackMethod, plan_commands
from icmplan.platform import Platform
from icmplan.scenario import Scenario

__all__ = [
    "POSE_WEIGHTS",
    "SLACK_WEIGHT",
    "TRACK_FLOOR",
    "TRACK_WEIGHTS",
    "Baseline",
    "PlanMode",
    "PlanResult",
    "PlanStatus",
    "Progress",
    "Reference",
    "SolverCache",
    "Unreachable",
    "bang_bang_steps",
    "bang_bang_time",
    "baseline",
    "check_plan",
    "default_cache_dir",
    "plan",
    "plan_commands",
    "plan_poses",
    "reference",
    "wheel_direction",
]


def plan(
    platform: Platform,
    scenario: Scenario,
    *,
    progress: Progress | None = None,
    method: TrackMethod | None = None,
    window: int | None = None,
    lookahead: int | None = None,
    max_duration: float | None = None,
    jerk: bool = True,
    weights: Weights | None = None,
    options: Mapping[str, Any] | None = None,
    cache: SolverCache | str | Path | None = None,
) -> PlanResult:
    """Plan a scenario offline: a ``[poses]`` task by :func:`plan_poses` (minimum time), a
    command profile by :func:`plan_commands` (tracked with the future known).

    ``method``, ``window`` and ``lookahead`` apply to command tracking, ``max_duration`` to
    pose tasks, ``jerk`` (jerk-limited plans, the default) to both;
    ``progress(done, total)`` is called as solves finish; ``cache`` (a directory) keeps the
    built solvers (pose tasks and command tracking) on disk for the next run. Bad input raises
    :class:`~icmplan.errors.InputError`; a plan that cannot be found is a result with
    ``success=False``.
    """
    if scenario.poses is not None:
        return plan_poses(
            platform,
            scenario.poses,
            initial_steer=scenario.initial_steer,
            scenario=scenario.name,
            progress=progress,
            max_duration=max_duration,
            jerk=jerk,
            weights=weights,
            options=options,
            cache=cache,
        )
    _, commands = scenario.sample(platform.dt)
    return plan_commands(
        platform,
        commands,
        initial_steer=scenario.initial_steer,
        scenario=scenario.name,
        progress=progress,
        method=method,
        window=window,
        lookahead=lookahead,
        weights=weights,
        options=options,
        cache=cache,
        jerk=jerk,
    )
