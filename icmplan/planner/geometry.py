"""Geometry shared by the planner's parts: angle wrapping, ICM directions and the wheels that
agree on them, great-circle interpolation, the pose targets of a task."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from icmplan.kinematics import slerp, wheel_setpoints, wrap_angle
from icmplan.platform import Platform
from icmplan.scenario import PoseTask

__all__ = [
    "icm_of",
    "icm_rows",
    "pose_targets",
    "slerp",
    "wheels_for",
    "wrap",
]


def wrap(a: float) -> float:
    """``a`` wrapped to (−pi, pi] (:func:`icmplan.kinematics.wrap_angle`), as a float."""
    return float(wrap_angle(a))


def icm_of(u: np.ndarray) -> np.ndarray:
    """Unit-rho spherical ICM of a unit scaled-twist direction ``u``."""
    return np.array([1.0, math.atan2(u[1], u[0]), math.asin(float(np.clip(u[2], -1.0, 1.0)))])


def wheels_for(platform: Platform, u: np.ndarray, steer: np.ndarray) -> tuple[Any, Any]:
    """Steering angles (branch nearest ``steer``) and speeds per unit rho for direction ``u``."""
    s, f = wheel_setpoints(platform, icm_of(u), steer)
    return np.asarray(s, float), np.asarray(f, float)


def icm_rows(rho: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.stack([rho, np.arctan2(u[:, 1], u[:, 0]), np.arcsin(np.clip(u[:, 2], -1, 1))], 1)


def pose_targets(task: PoseTask) -> list[np.ndarray]:
    """Via poses and goal with headings unwrapped along the shorter turns from the start."""
    out = []
    h = float(task.start[2])
    for pose in [*task.via, task.goal]:
        h = h + wrap(float(pose[2]) - h)
        out.append(np.array([float(pose[0]), float(pose[1]), h]))
    return out
