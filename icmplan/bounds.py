"""How well can any coordinated controller track a command from rest? A lower bound.

A controller whose wheels never slip executes, at every step, a twist whose ICM all its wheels
agree on: every wheel's steering angle is the direction of its axis velocity under that twist,
modulo pi (a wheel may roll backwards). Starting at rest, a steering module limited in rate
``r`` and acceleration ``a`` has turned by at most ``reach_k = sum_{j<=k+1} min(r, a·j·dt)·dt``
after ``k + 1`` control periods (the simulator's :class:`~icmplan.sim.WheelModules` reach exactly
that turning at the limits; a jerk limit only shrinks it). So at step ``k`` the executed scaled
twist lies on a line ``lambda·u`` through a direction ``u`` whose wheel angles are each within
``reach_k`` of the initial angles, and its error against the command ``c*`` is at least
``|c*|·sin(angle(c*, u))`` for the best such ``u``. :func:`tracking_lower_bound` takes that
minimum over every direction on the unit sphere of scaled twists.

The minimum is taken over a grid, made conservative: a grid point stands for every direction
within ``h`` (half the grid spacing in both angles) of it, so it counts as reachable when some
direction within ``h`` could be (its wheel angles move by at most ``asin(|M_i|·h/|v_i|)``,
``v_i = M_i·u`` the wheel's axis velocity; a wheel whose axis speed could vanish within ``h``
is unconstrained there), and its error is taken at the angle ``angle(c*, u) − h``. The result
therefore never exceeds the error of any zero-slip execution within the steering limits (the
drive limits, which would raise it further, are not used). Once ``reach`` exceeds pi/2 every
direction is reachable and the bound is zero: it bounds the start from rest, where a
coordinated base must turn its wheels before it can move as commanded, while a controller that
lets its wheels disagree (slip) can move at once.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from icmplan.errors import InputError
from icmplan.kinematics import clamp_command
from icmplan.platform import Platform

__all__ = ["tracking_lower_bound"]


def tracking_lower_bound(
    platform: Platform,
    commands: Any,
    initial_steer: Any = None,
    *,
    grid: tuple[int, int] = (801, 1600),
) -> tuple[float, np.ndarray]:
    """Lower bound on the tracking error of any zero-slip execution of ``commands`` from rest.

    Parameters
    ----------
    platform : Platform
    commands : array_like, shape (n, 3)
        ``(vx, vy, omega)`` per control period, clamped to the command limits as the simulator
        clamps them.
    initial_steer : float or array_like, shape (W,), optional
        The wheels' angles at rest before the first step: one for all wheels or one per wheel
        (default zero), as the simulator takes them.
    grid : (int, int)
        Points in polar and azimuthal angle of the sphere of ICM directions (the bound changes
        by ~1e-3 of itself between 801 x 1600 and 1601 x 3200 on the bundled scenarios).

    Returns
    -------
    rms : float
        Lower bound on the run's ``tracking_rms`` (SPEC §7), m/s.
    per_step : ndarray, shape (n,)
        Lower bound on each row's error ``‖t*_achieved − t*_cmd‖``, m/s.

    Raises
    ------
    InputError
        ``commands`` is not finite of shape (n, 3), ``initial_steer`` not one or one per wheel
        finite angles, or the grid smaller than 3 x 4.
    """
    cmd = np.asarray(commands, dtype=float)
    if cmd.ndim != 2 or cmd.shape[1] != 3 or not np.all(np.isfinite(cmd)):
        raise InputError(
            f"tracking_lower_bound: commands must be finite, shape (n, 3), got {cmd.shape}"
        )
    w = platform.n_wheels
    bad = InputError(f"tracking_lower_bound: initial_steer must be one or {w} finite angles")
    try:
        s0 = np.broadcast_to(
            np.asarray(0.0 if initial_steer is None else initial_steer, float), (w,)
        )
    except ValueError:
        raise bad from None
    if not np.all(np.isfinite(s0)):
        raise bad
    n_th, n_ph = grid
    if n_th < 3 or n_ph < 4:
        raise InputError(f"tracking_lower_bound: grid must be at least 3 x 4, got {grid}")
    cmd, _ = clamp_command(platform, cmd)
    d_max = platform.d_max
    th = np.linspace(0.0, np.pi, n_th)
    ph = np.linspace(-np.pi, np.pi, n_ph, endpoint=False)
    h = (th[1] - th[0]) / 2 + (ph[1] - ph[0]) / 2
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    u = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
    gap = _turn_needed(platform, u, s0, h)
    order = np.argsort(gap, kind="stable")
    gap, u = gap[order], u[order]

    lim = platform.limits
    dt = platform.dt
    per_step = np.zeros(len(cmd))
    rate = reach = 0.0
    for k, c in enumerate(cmd):
        rate = min(lim.steer_rate, rate + lim.steer_accel * dt)
        reach += rate * dt  # the turn after k + 1 periods at the limits
        cs = np.array([c[0], c[1], c[2] * d_max])
        nc = float(np.linalg.norm(cs))
        if nc == 0.0 or reach >= np.pi / 2:
            continue
        m = int(np.searchsorted(gap, reach, side="right"))
        if m == 0:
            per_step[k] = nc  # no direction reachable: only standing still
            continue
        cos = float(np.max(np.abs(u[:m] @ (cs / nc))))
        per_step[k] = nc * np.sin(max(0.0, float(np.arccos(min(1.0, cos))) - h))
    rms = float(np.sqrt(np.mean(per_step**2))) if len(per_step) else 0.0
    return rms, per_step


def _turn_needed(platform: Platform, u: np.ndarray, s0: np.ndarray, h: float) -> np.ndarray:
    """Per scaled-twist direction (rows of ``u``), the least turn from ``s0`` (mod pi) that the
    wheel farthest from its ICM angle needs, over all directions within ``h`` of the row."""
    need = np.zeros(len(u))
    om = u[:, 2] / platform.d_max
    for (x, y), s in zip(np.asarray(platform.axes, dtype=float), s0, strict=True):
        vx, vy = u[:, 0] - om * y, u[:, 1] + om * x
        # |M|: the axis velocity's sensitivity to u (M = [[1, 0, -y/d], [0, 1, x/d]])
        m_norm = np.sqrt(1.0 + (x * x + y * y) / platform.d_max**2)
        with np.errstate(divide="ignore"):
            slack = np.arcsin(np.minimum(1.0, m_norm * h / np.hypot(vx, vy)))
        off = np.abs((np.arctan2(vy, vx) - s + np.pi / 2) % np.pi - np.pi / 2)
        need = np.maximum(need, np.maximum(off - slack, 0.0))
    return need
