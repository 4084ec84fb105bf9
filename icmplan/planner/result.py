"""What the planner returns (:class:`PlanResult` with a typed :class:`PlanStatus`), the run of a
plan's ideal execution, and the reference a closed-loop execution of a plan needs."""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from icmplan.kinematics import clamp_command
from icmplan.platform import Platform
from icmplan.runfile import Run, summarize
from icmplan.sim import WheelModules, record_run

if TYPE_CHECKING:
    from icmplan.controllers.mpc import MPCController

__all__ = [
    "PlanMode",
    "PlanResult",
    "PlanStatus",
    "Progress",
    "Reference",
    "plan_run",
    "reference",
]

PlanMode = Literal["track", "pose"]
#: ``progress(done, total)``: solves (or windows) done and the expected total.
Progress = Callable[[int, int], None]


class PlanStatus(enum.StrEnum):
    """Outcome of a plan (a ``str``, so ``status == "optimal"`` holds for ``OPTIMAL``)."""

    #: Pose: the shortest plan found (see ``PlanResult.info["method"]``); track: solved.
    OPTIMAL = "optimal"
    #: Pose: no collision-free path reaches a via pose or the goal.
    UNREACHABLE = "unreachable"
    #: Pose: no plan within ``max_duration``.
    INFEASIBLE = "infeasible"
    #: Track: a window's solve failed.
    SOLVER_FAILED = "solver_failed"
    #: Track: the solution failed :func:`~icmplan.planner.check_plan`.
    CHECK_FAILED = "check_failed"


@dataclass(frozen=True, kw_only=True)
class PlanResult:
    """An offline plan. A planner that finds no valid plan returns this with ``success=False``.

    Attributes
    ----------
    success : bool
        A plan was found and passed :func:`check_plan`.
    status : PlanStatus
        :class:`PlanStatus` (a ``str``).
    message : str
    mode : "track" | "pose"
    solve_time : float
        Wall time of all NLP solves, s.
    build_time : float
        Wall time of building the NLPs, s.
    iterations : int
        Solver iterations, summed over all solves.
    solves : int
        Number of NLP solves (bisection steps or windows).
    duration : float
        Duration of the plan ``n·dt``, s (0 without a plan).
    run : Run or None
        The ideal execution of the plan (SPEC §7), None without a plan.
    baseline_duration : float or None
        Pose mode: duration of the baseline, s.
    info : dict
        Diagnostics: per-solve log, goal errors, windows, options.
    """

    success: bool
    status: PlanStatus
    message: str
    mode: PlanMode
    solve_time: float
    build_time: float
    iterations: int
    solves: int
    duration: float
    run: Run | None = field(repr=False)
    baseline_duration: float | None = None
    info: dict[str, Any] = field(default_factory=dict, repr=False)

    def summary(self) -> dict[str, Any]:
        """The run's metrics (:func:`icmplan.runfile.summarize`) with the plan's duration, the
        solver statistics and the checks; JSON-serialisable. Without a run only the latter."""
        out: dict[str, Any] = summarize(self.run) if self.run is not None else {}
        out.update(
            {
                "plan_mode": self.mode,
                "plan_success": self.success,
                "plan_status": self.status.value,
                "plan_message": self.message,
                "plan_duration": self.duration,
                "plan_solve_s": self.solve_time,
                "plan_build_s": self.build_time,
                "plan_iterations": self.iterations,
                "plan_solves": self.solves,
            }
        )
        if self.baseline_duration is not None:
            out["baseline_duration"] = self.baseline_duration
        for key in (
            "goal_error_m",
            "goal_error_rad",
            "via_error_m",
            "via_error_rad",
            "min_clearance_m",
            "peak_steer_jerk",  # every plan (checked unless jerk=False), with their ratios
            "peak_steer_jerk_ratio",
            "peak_wheel_jerk",
            "peak_wheel_jerk_ratio",
            "execution_error",
            "windows",
        ):
            if key in self.info:
                out[key] = self.info[key]
        return out

    def __repr__(self) -> str:
        base = (
            f", baseline={self.baseline_duration:.3f} s"
            if self.baseline_duration is not None
            else ""
        )
        return (
            f"PlanResult(success={self.success}, status={self.status.value!r}, mode={self.mode!r}, "
            f"duration={self.duration:.3f} s{base}, solves={self.solves}, "
            f"solve_time={self.solve_time:.2f} s, iterations={self.iterations})"
        )


@dataclass(frozen=True)
class Reference:
    """What a closed-loop execution of a plan needs (``icmplan sim --reference PLAN.npz``).

    Attributes
    ----------
    commands : ndarray, shape (n, 3)
        The plan's twist per control step, robot frame: the command (and preview) for the MPC.
    initial_steer : ndarray, shape (W,)
        Steering angles before the first step (the plan may have chosen them), rad.
    start_pose : ndarray, shape (3,)
        World pose the plan starts from (the simulator starts at the origin), m, m, rad.
    steer : ndarray, shape (n, W)
        The plan's steering angles per control step, rad: the twist does not show where a
        plan turns its wheels at a standstill.
    """

    commands: np.ndarray
    initial_steer: np.ndarray
    start_pose: np.ndarray
    steer: np.ndarray

    def controller(self, platform: Platform, **settings: Any) -> MPCController:
        """The MPC that executes the plan, as ``icmplan sim --reference`` runs it: the plan's
        twist previewed (pass :attr:`commands` as ``simulate``'s ``preview``) and its angles
        given (:meth:`~icmplan.controllers.mpc.MPCController.set_reference_angles`);
        ``settings`` are further ``MPCSettings`` fields. Bad settings raise
        :class:`~icmplan.errors.InputError`."""
        from icmplan.controllers import make_controller
        from icmplan.controllers.mpc import MPCController

        mpc = make_controller("mpc", platform, preview=True, **settings)
        assert isinstance(mpc, MPCController)
        mpc.set_reference_angles(self.steer)
        return mpc

    def place(self, run: Run) -> Run:
        """``run`` (simulated from the origin, as :func:`icmplan.sim.simulate` does) with its
        poses moved to start at :attr:`start_pose`, in the plan's world frame, and the start
        pose recorded in its meta. Exact: integrating the robot-frame twist from another start
        is the same rigid motion of the integrated path."""
        x0, y0, h0 = (float(v) for v in self.start_pose)
        q = np.asarray(run.pose, float)
        c, s = np.cos(h0), np.sin(h0)
        pose = np.stack(
            [x0 + c * q[:, 0] - s * q[:, 1], y0 + s * q[:, 0] + c * q[:, 1], h0 + q[:, 2]], axis=1
        )
        meta = {**run.meta, "start_pose": [x0, y0, h0]}
        return Run(**{**run.arrays(), "pose": pose, "meta": meta})  # type: ignore[arg-type]


def reference(run: Run) -> Reference:
    """The command profile, initial angles, start pose and steering angles of a planned run
    (from :func:`plan` or a plan file read by :func:`icmplan.runfile.load_run`)."""
    start = run.meta.get("start_pose", [0.0, 0.0, 0.0])
    return Reference(
        np.asarray(run.twist, float).copy(),
        np.asarray(run.initial_steer, float).copy(),
        np.asarray(start, float).reshape(3),
        np.asarray(run.steer, float).copy(),
    )


def plan_run(
    platform: Platform,
    steer: np.ndarray,
    speed: np.ndarray,
    icm: np.ndarray,
    steer0: np.ndarray,
    *,
    cmd: np.ndarray | None,
    cmd_raw: np.ndarray | None,
    pose0: np.ndarray,
    scenario: str,
    settings: dict[str, Any],
    extra_meta: dict[str, Any],
) -> tuple[Run, float]:
    """The run of the ideal execution of a plan, and the execution error (max |actual −
    setpoint| of the wheel modules, rad or m/s)."""
    n, w = steer.shape
    modules = WheelModules.at_rest(platform, steer0)
    act_s = np.zeros((n, w))
    act_v = np.zeros((n, w))
    for k in range(n):
        modules.step(steer[k], speed[k])
        act_s[k] = modules.steer
        act_v[k] = modules.speed
    err = float(max(np.abs(act_s - steer).max(), np.abs(act_v - speed).max())) if n else 0.0
    scaled = 0
    if cmd_raw is not None:
        _, sc = clamp_command(platform, cmd_raw)
        scaled = int(np.count_nonzero(sc))
    run = record_run(
        platform,
        steer=steer,
        speed=speed,
        icm=icm,
        steer_actual=act_s,
        speed_actual=act_v,
        steer0=steer0,
        cmd=cmd,
        cmd_raw=cmd_raw,
        mode=np.zeros(n, dtype=np.int64),
        solve_ms=np.zeros(n),
        controller={"name": "plan", "settings": settings},
        smoother=None,
        scenario=scenario,
        meta={
            "nan_steps": 0,
            "scaled_steps": scaled,
            "start_pose": [float(v) for v in pose0],
            "initial_steer": steer0.tolist(),
            **extra_meta,
        },
        pose0=pose0,
    )
    return run, err
