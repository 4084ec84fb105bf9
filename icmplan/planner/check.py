"""The independent check of a plan: what every plan must pass before it is returned."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from icmplan.planner.geometry import pose_targets, wrap
from icmplan.planner.profiles import rest_to_rest_jerk
from icmplan.platform import Platform
from icmplan.runfile import Run, summarize
from icmplan.scenario import PoseTask

__all__ = ["EXEC_TOL", "GOAL_TOL_HEADING", "GOAL_TOL_XY", "REST_TOL", "check_plan", "plan_jerk"]

#: The goal is reached when the final pose is within these of it: m and rad.
GOAL_TOL_XY = 1e-3
GOAL_TOL_HEADING = 1e-3
#: At rest: |speed setpoint| (m/s) and |steering rate| (rad/s) of the last row below these.
REST_TOL = 1e-6
#: The wheel modules execute a plan exactly when they land within this of every setpoint.
EXEC_TOL = 1e-6


def check_plan(
    platform: Platform,
    run: Run,
    *,
    task: PoseTask | None = None,
    via_nodes: Sequence[int] = (),
    execution_error: float = 0.0,
    jerk: bool = False,
) -> tuple[list[str], dict[str, Any]]:
    """Independent check of a planned run; returns (problems, measured values).

    Always: finite arrays, zero limit violations (:func:`summarize`), the drive-motor limit
    with the compensation term, exact execution by the wheel modules. The peak steering and
    drive jerks are measured (:func:`plan_jerk`: from rest before the first row, and for pose
    tasks back to rest after the last); with ``jerk`` they must be within the platform's jerk
    limits. Pose tasks also: the final
    pose within 1 mm and 1 mrad of the goal (heading modulo 2·pi), at rest in the last row,
    the via poses at ``via_nodes``, every node's position ``clearance`` from each obstacle.
    """
    problems: list[str] = []
    vals: dict[str, Any] = {"execution_error": execution_error}
    for key, arr in run.arrays().items():
        if not np.all(np.isfinite(arr)):
            problems.append(f"non-finite values in '{key}'")
    s = summarize(run)
    if s["violations"]:
        kinds = [k[len("violations_") :] for k in s if k.startswith("violations_") and s[k] > 0]
        problems.append(f"{s['violations']} limit violations ({', '.join(kinds)})")
    lim = platform.limits
    motor = np.abs(run.wheel_speed + platform.radii * platform.comp_factors * run.steer_rate)
    if motor.size and motor.max() > lim.drive_speed * (1 + 1e-6):
        problems.append(f"drive motor limit exceeded ({motor.max():.4g} m/s)")
    if run.n:
        peaks = plan_jerk(run, to_rest=task is not None)
        for peak, bound, what, key in zip(
            peaks,
            (lim.steer_jerk, lim.drive_jerk),
            ("steering", "drive"),
            ("peak_steer_jerk", "peak_wheel_jerk"),
            strict=True,
        ):
            vals[key], vals[f"{key}_ratio"] = peak, peak / bound
            if jerk and peak > bound * (1 + 1e-6):
                problems.append(f"{what} jerk {peak:.4g} above the limit {bound:g}")
    if execution_error > EXEC_TOL:
        problems.append(f"wheel modules do not execute the plan exactly ({execution_error:.3g})")
    if task is not None and run.n:
        goal = pose_targets(task)[-1]
        end = run.pose[-1]
        e_xy = float(np.hypot(*(end[:2] - goal[:2])))
        e_h = abs(wrap(float(end[2] - goal[2])))
        vals["goal_error_m"] = e_xy
        vals["goal_error_rad"] = e_h
        if e_xy > GOAL_TOL_XY or e_h > GOAL_TOL_HEADING:
            problems.append(f"goal missed by {e_xy * 1e3:.3g} mm and {e_h * 1e3:.3g} mrad")
        if np.abs(run.wheel_speed[-1]).max() > REST_TOL or (
            np.abs(run.steer_rate[-1]).max() > REST_TOL
        ):
            problems.append("not at rest at the end")
        vias = pose_targets(task)[:-1]
        if vias:
            ev = [
                float(np.hypot(*(run.pose[k, :2] - v[:2])))
                for k, v in zip(via_nodes, vias, strict=True)
            ]
            eh = [
                abs(wrap(float(run.pose[k, 2] - v[2])))
                for k, v in zip(via_nodes, vias, strict=True)
            ]
            vals["via_error_m"] = max(ev)
            vals["via_error_rad"] = max(eh)
            if max(ev) > GOAL_TOL_XY or max(eh) > GOAL_TOL_HEADING:
                problems.append(
                    f"via pose missed by {max(ev) * 1e3:.3g} mm / {max(eh) * 1e3:.3g} mrad"
                )
        if task.obstacles:
            pts = np.vstack([np.asarray(task.start[:2])[None], run.pose[:, :2]])
            dmin = min(float(ob.distance(pts).min()) for ob in task.obstacles)
            vals["min_clearance_m"] = dmin
            if dmin < task.clearance - 1e-6:
                problems.append(
                    f"comes within {dmin:.4g} m of an obstacle (clearance {task.clearance:g} m)"
                )
    return problems, vals


def plan_jerk(run: Run, *, to_rest: bool = True) -> tuple[float, float]:
    """Peak steering jerk (rad/s³) and drive jerk (m/s³) of a run that starts at rest: second
    differences of its steering rates and wheel speeds over ``dt²``, with zero rate and
    acceleration before the first row and, with ``to_rest`` (a pose plan, at rest after its
    end), zero acceleration after the last row; without (a command plan, whose command may
    end in motion), nothing after it."""
    steer, drive = (
        float(np.abs(rest_to_rest_jerk(r, run.dt)[: None if to_rest else -1]).max())
        for r in (run.steer_rate, run.wheel_speed)
    )
    return steer, drive
