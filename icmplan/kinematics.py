"""Exact kinematics: twist <-> spherical ICM <-> wheel ICM <-> wheel setpoints (paper eqs. 1–25).

Every function here is pure. The forward path (twist, ICM, wheel setpoints) accepts numpy arrays,
vectorised over leading dimensions, *and* CasADi symbols (``SX``/``MX``/``DM`` column vectors of
length 3 for a twist or ICM, length W for per-wheel values), so the optimiser is built from the
same formulas that the simulator and the plots use.

Conventions (SPEC §2): twist ``t = (vx, vy, omega)`` in the robot frame, m/s and rad/s; scaled
twist ``t* = (vx, vy, omega·d_max)``; spherical ICM ``(rho, phi, theta)``; steering angle ``s`` =
direction of rolling, counter-clockwise from +x; wheel speed ``v`` = signed speed along
``(cos s, sin s)`` of the platform point at the wheel's contact point, m/s.

Notes on the paper
------------------
* Eq. 5 prints ``v_abs = (vx² + vy²)^(-1/2)``; the exponent is +1/2 (a speed, as eq. 7 uses it).
* Eq. 23 compares steering angles without wrapping them; we choose, among ``s0 + k·pi``, the
  candidate nearest the measured angle. That is eq. 23 for |Δ| ≤ pi and also keeps the setpoint
  continuous (unwrapped) across any number of turns.
* Eqs. 18–20 and 22 use ``rho ≥ 0`` and ``|·|``; with an off-centred wheel the speed of the two
  branches differs (``±|v_axis| + omega·d``), which ``k2·sqrt(...)`` in eq. 22 does not show.
  We compute the speed at the chosen branch's contact point (SPEC §2).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from icmplan.errors import InputError
from icmplan.platform import Platform

__all__ = [
    "axis_velocities",
    "canonical_icm",
    "clamp_command",
    "drive_command",
    "estimate_twist",
    "flip_icm",
    "icm_to_twist",
    "integrate_poses",
    "nearest_branch",
    "planar_icm",
    "polar_icm",
    "scaled_twist",
    "setpoint_jacobian",
    "slerp",
    "steering_directions",
    "twist_to_icm",
    "unscaled_twist",
    "wheel_direction",
    "wheel_icm",
    "wheel_rates",
    "wheel_setpoints",
    "wrap_angle",
]

#: Below this axis speed, m/s, a wheel's steering angle is undefined (the ICM sits on its
#: steering axis, or the platform stands still) and the measured angle is kept.
SINGULAR_SPEED = 1e-9

_CASADI = (ca.SX, ca.MX, ca.DM)


def _is_casadi(x: Any) -> bool:
    return isinstance(x, _CASADI)


class _Np:
    sin, cos, sqrt, arctan2, arctan, floor, abs = (
        np.sin,
        np.cos,
        np.sqrt,
        np.arctan2,
        np.arctan,
        np.floor,
        np.abs,
    )

    @staticmethod
    def where(c: Any, a: Any, b: Any) -> Any:
        return np.where(c, a, b)


class _Ca:
    sin, cos, sqrt, arctan2, arctan, floor, abs = (
        ca.sin,
        ca.cos,
        ca.sqrt,
        ca.atan2,
        ca.atan,
        ca.floor,
        ca.fabs,
    )

    @staticmethod
    def where(c: Any, a: Any, b: Any) -> Any:
        return ca.if_else(c, a, b)


# --------------------------------------------------------------------------- input checks
# The public functions below check numpy input (CasADi symbols pass untouched): NaN or
# infinite entries, a non-positive d_max and a wrong wheel count raise InputError instead of
# giving silent NaN or numpy's broadcast error. One isfinite pass per argument: about a
# microsecond on the simulator's (W,)-sized calls.
def _finite(x: Any, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    # Small arrays (every per-step call): a Python pass is 5x cheaper than np.isfinite here.
    ok = all(map(math.isfinite, a.ravel().tolist())) if a.size <= 64 else np.isfinite(a).all()
    if not ok:
        raise InputError(f"{what}: NaN or infinite value")
    return a


def _check_d_max(d_max: Any, where: str) -> None:
    if type(d_max) is float and 0.0 < d_max < math.inf:
        return
    if _is_casadi(d_max):
        return
    if isinstance(d_max, bool) or not isinstance(d_max, int | float | np.floating | np.integer):
        raise InputError(f"{where}: d_max must be a number, got {d_max!r}")
    if not (math.isfinite(d_max) and d_max > 0.0):
        raise InputError(f"{where}: d_max must be positive and finite, got {d_max!r}")


def _wheel_array(x: Any, w: int, what: str) -> np.ndarray:
    a = _finite(x, what)
    if a.ndim and a.shape[-1] not in (1, w):
        raise InputError(f"{what}: expected {w} values (one per wheel), got shape {a.shape}")
    return a


def _split3(v: Any) -> tuple[Any, Any, Any, Any]:
    """Components of a 3-vector: numpy (..., 3) or a CasADi column of length 3."""
    if _is_casadi(v):
        if v.numel() != 3:
            raise ValueError(f"expected a CasADi 3-vector, got shape {v.shape}")
        return v[0], v[1], v[2], _Ca
    a = np.asarray(v, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected an array of shape (..., 3), got {a.shape}")
    return a[..., 0], a[..., 1], a[..., 2], _Np


def _stack3(a: Any, b: Any, c: Any, ops: Any) -> Any:
    if ops is _Ca:
        return ca.vertcat(a, b, c)
    return np.stack(np.broadcast_arrays(a, b, c), axis=-1)


# --------------------------------------------------------------------------- twist <-> ICM
def scaled_twist(twist: Any, d_max: float) -> Any:
    """``t* = (vx, vy, omega·d_max)`` (paper §III)."""
    vx, vy, w, ops = _split3(twist)
    return _stack3(vx, vy, w * d_max, ops)


def unscaled_twist(tstar: Any, d_max: float) -> Any:
    """Inverse of :func:`scaled_twist`."""
    vx, vy, wd, ops = _split3(tstar)
    return _stack3(vx, vy, wd / d_max, ops)


def twist_to_icm(twist: Any, d_max: float) -> Any:
    """Spherical ICM ``(rho, phi, theta)`` of a twist, paper eqs. 7–9.

    Parameters
    ----------
    twist : array_like, shape (..., 3), or CasADi 3-vector
        ``(vx, vy, omega)``, m/s and rad/s, robot frame.
    d_max : float
        Rotation scale, m.

    Returns
    -------
    icm : shape (..., 3)
        ``rho`` ≥ 0 in m/s (eq. 7); ``phi`` in (−pi, pi] (eq. 8); ``theta`` in [−pi/2, pi/2]
        (eq. 9). At pure rotation phi is undefined and returned as 0 (``atan2(0, 0)``); at
        standstill phi and theta are both returned as 0. Neither changes the twist.

    Raises
    ------
    InputError
        A NaN or infinite numpy entry, or ``d_max`` not positive.
    """
    _check_d_max(d_max, "twist_to_icm")
    if not _is_casadi(twist):
        twist = _finite(twist, "twist_to_icm: twist")
    vx, vy, w, ops = _split3(twist)
    wd = w * d_max
    if ops is _Np:  # hypot: no overflow of the squares for twists beyond 1e154
        vt = np.hypot(vx, vy)
        rho = np.hypot(vt, wd)
    else:  # one sqrt: nested ones would give the optimiser NaN derivatives at vx = vy = 0
        vt = ops.sqrt(vx * vx + vy * vy)
        rho = ops.sqrt(vx * vx + vy * vy + wd * wd)
    phi = ops.arctan2(vy, vx)
    # atan2(wd, vt) with vt ≥ 0 is eq. 9's arctan, and stays defined at vt = 0 (theta = ±pi/2).
    theta = ops.arctan2(wd, vt)
    return _stack3(rho, phi, theta, ops)


def icm_to_twist(icm: Any, d_max: float) -> Any:
    """Twist of a spherical ICM, paper eqs. 10–12. Any sign of rho is accepted (−rho = −t).

    Raises InputError on a NaN or infinite numpy entry or a ``d_max`` that is not positive.
    """
    _check_d_max(d_max, "icm_to_twist")
    if not _is_casadi(icm):
        icm = _finite(icm, "icm_to_twist: icm")
    rho, phi, theta, ops = _split3(icm)
    ct = ops.cos(theta)
    return _stack3(
        rho * ct * ops.cos(phi), rho * ct * ops.sin(phi), rho * ops.sin(theta) / d_max, ops
    )


def planar_icm(twist: Any) -> np.ndarray:
    """Planar ICM ``(x, y)`` in the robot frame, paper eq. 2: ``(−vy/omega, vx/omega)``.

    Returns ±inf (or nan at standstill) where omega = 0: the singularity the paper removes.
    """
    vx, vy, w, _ = _split3(np.asarray(twist, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([-vy / w, vx / w], axis=-1)


def polar_icm(twist: Any) -> np.ndarray:
    """Signed polar ICM ``(r, phi)``, paper eq. 4: ``r = |v|/omega``, ``phi = atan2(vx, −vy)``."""
    vx, vy, w, _ = _split3(np.asarray(twist, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.hypot(vx, vy) / w
    return np.stack([r, np.arctan2(vx, -vy)], axis=-1)


def wrap_angle(a: Any) -> Any:
    """Angle(s) mapped to the half-open interval (−pi, pi], rad.

    The one wrap of the package: (−pi, pi] is the range of ``phi`` from :func:`twist_to_icm`
    (``atan2``'s range), so a wrapped phi and a freshly computed one compare directly; −pi
    maps to +pi. Returns a float for a scalar, an ndarray otherwise (numpy only).
    """
    w = np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)
    # An angle a rounding error above pi lands on −pi (mod rounds up to 2·pi): keep it half-open.
    w = np.where(w <= -np.pi, w + 2.0 * np.pi, w)
    return float(w) if np.ndim(w) == 0 else w


def slerp(a: np.ndarray, b: np.ndarray, t: Any) -> np.ndarray:
    """Points of the great circle from unit vector ``a`` to unit vector ``b``, at fractions ``t``
    (shape (m,), 0..1) of the arc: shape (m, len(a)), each normalised (a straight line when
    ``a`` and ``b`` coincide)."""
    t = np.asarray(t, float)
    dot = float(np.clip(np.dot(a, b), -1.0, 1.0))
    om = math.acos(dot)
    if om < 1e-12:
        out = np.outer(1 - t, a) + np.outer(t, b)
    else:
        out = (np.outer(np.sin((1 - t) * om), a) + np.outer(np.sin(t * om), b)) / math.sin(om)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def flip_icm(icm: Any) -> np.ndarray:
    """``(−rho, phi + pi, −theta)``: the other spherical coordinates of the same twist.

    ``icm_to_twist`` gives the same twist for both (paper eqs. 10–12); phi of the result is
    wrapped to (−pi, pi] (:func:`wrap_angle`).

    Parameters
    ----------
    icm : array_like, shape (..., 3)

    Returns
    -------
    ndarray, shape (..., 3)
    """
    a = np.array(icm, dtype=float, copy=True)
    a[..., 0] = -a[..., 0]
    a[..., 1] = wrap_angle(a[..., 1] + np.pi)
    a[..., 2] = -a[..., 2]
    return a


def canonical_icm(icm: Any) -> np.ndarray:
    """The same twist's ICM with ``rho ≥ 0``, ``phi`` in (−pi, pi], ``theta`` in [−pi/2, pi/2].

    A controller may carry a signed rho or an unwrapped phi to stay continuous; this is the one
    form of paper eqs. 7–9 (what :func:`twist_to_icm` returns), for comparing and showing ICMs:
    :func:`flip_icm` where rho < 0, phi wrapped everywhere. Shapes as :func:`flip_icm`'s.
    """
    a = np.asarray(icm, dtype=float)
    neg = a[..., 0] < 0
    out = np.where(neg[..., None], flip_icm(a), a)
    out[..., 1] = np.where(neg, out[..., 1], wrap_angle(out[..., 1]))  # flip_icm wrapped it
    return out


def clamp_command(platform: Platform, twist: Any) -> tuple[np.ndarray, np.ndarray]:
    """Scale a command down as a whole until the platform's command limits hold (SPEC §4).

    rho shrinks, phi and theta stay, so the ICM stays where the user asked.

    Returns
    -------
    twist : ndarray, shape (..., 3)
    scaled : ndarray of bool, shape (...)
        True where the command was scaled.
    """
    t = np.asarray(twist, dtype=float)
    lim = platform.limits
    factor = np.ones(t.shape[:-1])
    with np.errstate(divide="ignore", invalid="ignore"):
        if lim.max_translation is not None:
            factor = np.minimum(factor, lim.max_translation / np.hypot(t[..., 0], t[..., 1]))
        if lim.max_rotation is not None:
            factor = np.minimum(factor, lim.max_rotation / np.abs(t[..., 2]))
    scaled = factor < 1.0
    return t * np.where(scaled, factor, 1.0)[..., None], scaled


# --------------------------------------------------------------------------- wheels
def _wheel_geometry(platform: Platform) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xy = platform.axes
    return xy[:, 0], xy[:, 1], platform.offsets


def axis_velocities(platform: Platform, twist: Any) -> tuple[Any, Any]:
    """Velocity of each steering axis, paper eqs. 15–16 at the axis position.

    Returns ``(ax, ay)``, each shape (..., W) (numpy) or a CasADi W-vector, m/s, robot frame.
    """
    vx, vy, w, ops = _split3(twist)
    x, y, _ = _wheel_geometry(platform)
    if ops is _Ca:
        ax = ca.vertcat(*[vx - float(yi) * w for yi in y])
        ay = ca.vertcat(*[vy + float(xi) * w for xi in x])
        return ax, ay
    return vx[..., None] - y * w[..., None], vy[..., None] + x * w[..., None]


def steering_directions(platform: Platform, icm: Any) -> tuple[Any, Any]:
    """Unbranched steering direction ``s0 = atan2(ay, ax)`` and axis speed ``|v_axis|``.

    The contact point, the steering axis and the ICM lie on one line, so the axis velocity
    gives the rolling direction of an off-centred wheel too (paper §IV-B, eq. 19 at the axis).
    """
    twist = icm_to_twist(icm, platform.d_max)
    ax, ay = axis_velocities(platform, twist)
    ops = _Ca if _is_casadi(ax) else _Np
    return ops.arctan2(ay, ax), ops.sqrt(ax * ax + ay * ay)


def wheel_setpoints(platform: Platform, icm: Any, measured_steer: Any) -> tuple[Any, Any]:
    """Steering angles and wheel speeds for a spherical ICM, paper eqs. 13–23.

    Parameters
    ----------
    platform : Platform
    icm : array_like, shape (..., 3), or CasADi 3-vector
        ``(rho, phi, theta)``; rho may be negative (the twist reversed).
    measured_steer : array_like, shape (..., W), or CasADi W-vector
        Current steering angles, rad, continuous (not wrapped).

    Returns
    -------
    steer : shape (..., W), rad
        Of the two branches ``s0`` and ``s0 + pi`` (eq. 23) and their 2·pi repeats, the angle
        nearest ``measured_steer``: continuous across wrap-around. Where a wheel's axis does not
        move (standstill, or the ICM on that steering axis) its angle is undefined and the
        measured angle is kept.
    speed : shape (..., W), m/s
        Speed of the platform point at the chosen branch's contact point along the rolling
        direction: ``v_axis·(cos s, sin s) + omega·d`` (eqs. 13–16, 22). An ICM on a steering
        axis gives that wheel ``omega·d``.

    Raises
    ------
    InputError
        A NaN or infinite numpy entry, or ``measured_steer`` not one angle per wheel.
    """
    if not _is_casadi(measured_steer):
        measured_steer = _wheel_array(
            measured_steer, platform.n_wheels, "wheel_setpoints: measured_steer"
        )
    twist = icm_to_twist(icm, platform.d_max)
    ax, ay = axis_velocities(platform, twist)
    _, _, d = _wheel_geometry(platform)
    if _is_casadi(ax):
        ops: Any = _Ca
        w = twist[2]
        meas = measured_steer
        if not _is_casadi(meas):
            meas = ca.DM(np.broadcast_to(np.asarray(meas, dtype=float), (platform.n_wheels,)))
        wd = ca.vertcat(*[w * float(di) for di in d])
    else:
        ops = _Np
        meas = np.asarray(measured_steer, dtype=float)
        wd = twist[..., 2:3] * d
    moving = np.hypot(ax, ay) if ops is _Np else ops.sqrt(ax * ax + ay * ay)
    steer = nearest_branch(ops.arctan2(ay, ax), moving, meas)
    speed = ax * ops.cos(steer) + ay * ops.sin(steer) + wd
    return steer, speed


def nearest_branch(s0: Any, axis_speed: Any, measured: Any) -> Any:
    """Of the steering angles ``s0 + k·pi`` (both branches, eq. 23), the one nearest ``measured``.

    Parameters
    ----------
    s0 : array_like, shape (..., W), or CasADi W-vector
        Unbranched steering direction, rad (e.g. from :func:`steering_directions`).
    axis_speed : like ``s0``
        Speed of each steering axis, m/s. At or below :data:`SINGULAR_SPEED` the direction is
        undefined (the ICM on that steering axis, or standstill) and ``measured`` is kept.
    measured : like ``s0``
        Current steering angles, rad, continuous (not wrapped).

    Returns
    -------
    steer : like ``s0``, rad
        Continuous across wrap-around: within pi/2 of ``measured`` where the wheel moves.
    """
    ops: Any = _Ca if _is_casadi(s0) or _is_casadi(axis_speed) or _is_casadi(measured) else _Np
    k = ops.floor((measured - s0) / np.pi + 0.5)
    return ops.where(axis_speed > SINGULAR_SPEED, s0 + np.pi * k, measured + 0.0 * s0)


def wheel_direction(platform: Platform, steer: Any) -> tuple[np.ndarray, float]:
    """Unit scaled-twist direction the steering angles agree on, and their disagreement.

    Each wheel's no-side-slip condition (velocity along its axle zero) is linear in the scaled
    twist ``u = t* = (vx, vy, omega·d_max)``: ``−sin s·vx + cos s·vy + (x·cos s + y·sin s)·u_z /
    d_max = 0`` (the axle component is the same at the steering axis and at an off-centred
    contact point). The direction is the right singular vector of the smallest singular value
    of these W rows; that singular value measures the disagreement (0: the wheels agree on one
    ICM; 0 for two wheels, which always agree on a line of directions).

    Sign convention (the one for the package): ``u`` is signed so that the wheels roll forward
    on the whole, ``Σ_w (rolling speed of wheel w at u) ≥ 0``, with rolling speed the contact
    point's velocity along ``(cos s, sin s)``.

    Parameters
    ----------
    platform : Platform
    steer : array_like, shape (W,)
        Steering angles, rad.

    Returns
    -------
    u : ndarray, shape (3,)
        Unit vector, ``(vx, vy, omega·d_max)`` per unit speed.
    residual : float
        Smallest singular value, m/s per unit speed (0 with fewer than three wheels).
    """
    s = np.asarray(steer, dtype=float)
    xy = platform.axes
    d = platform.offsets
    cs, sn = np.cos(s), np.sin(s)
    cx = xy[:, 0] + d * sn
    cy = xy[:, 1] - d * cs
    # Lateral (axle) and rolling rows in the scaled twist t* = (vx, vy, omega·d_max).
    lateral = np.stack([-sn, cs, (cx * cs + cy * sn) / platform.d_max], axis=-1)
    rolling = np.stack([cs, sn, (cx * sn - cy * cs) / platform.d_max], axis=-1)
    _, sv, vt = np.linalg.svd(lateral)
    u = vt[-1]
    if np.sum(rolling @ u) < 0.0:
        u = -u
    residual = float(sv[-1]) if len(sv) == 3 else 0.0
    return u, residual


def wheel_icm(platform: Platform, icm: Any, steer: Any) -> np.ndarray:
    """Spherical ICM relative to each contact point, paper eqs. 13–14 and 18–20.

    Parameters
    ----------
    icm : array_like, shape (..., 3)
    steer : array_like, shape (..., W)

    Returns
    -------
    ndarray, shape (..., W, 3)
        ``(rho_w, phi_w, theta_w)``; eq. 18 with the paper's ``rho ≥ 0``.
    """
    icm = np.asarray(icm, dtype=float)
    steer = np.asarray(steer, dtype=float)
    x, y, d = _wheel_geometry(platform)
    xw = x + d * np.sin(steer)  # eq. 13
    yw = y - d * np.cos(steer)  # eq. 14
    rho, phi, theta = (icm[..., i : i + 1] for i in range(3))
    a = np.cos(theta) * np.cos(phi) - yw / platform.d_max * np.sin(theta)
    b = np.cos(theta) * np.sin(phi) + xw / platform.d_max * np.sin(theta)
    c = np.sin(theta) * np.ones_like(a)
    return np.stack(
        [
            rho * np.sqrt(a * a + b * b + c * c),  # eq. 18
            np.arctan2(b, a),  # eq. 19
            np.arctan2(c, np.hypot(a, b)),  # eq. 20
        ],
        axis=-1,
    )


def drive_command(platform: Platform, speed: Any, steer_rate: Any) -> Any:
    """Drive-motor command, wheel rad/s: ``v/R + (d/R − kappa)·steer_rate`` (paper's v_comp).

    The wheel centre swings with the steering rate (``d·ṡ`` along the rolling direction) and the
    gear couples ``kappa`` wheel rad per steering rad; the public Care-O-bot configuration
    writes this as ``dFactorVel = d/R − kappa`` (SPEC §2).
    """
    r = platform.radii
    f = platform.comp_factors
    if _is_casadi(speed) or _is_casadi(steer_rate):
        return ca.vertcat(
            *[speed[i] / float(r[i]) + float(f[i]) * steer_rate[i] for i in range(len(r))]
        )
    return np.asarray(speed) / r + f * np.asarray(steer_rate)


# --------------------------------------------------------------------------- derivatives (eq. 25)
@lru_cache(maxsize=32)
def setpoint_jacobian(platform: Platform) -> ca.Function:
    """CasADi function ``(icm[3], steer[W]) -> (ds_dicm[W×3], dv_dicm[W×3])``, paper eq. 25.

    ``ds_dicm`` is the Jacobian of the steering direction, the same for both branches;
    ``dv_dicm`` is that of the speed at the given (fixed) branch ``steer``. The term
    ``∂v/∂s · ṡ`` vanishes because ``∂v/∂s = v_axis·(−sin s, cos s) = 0`` on the constraint.
    Built by automatic differentiation of :func:`wheel_setpoints`'s formulas.

    The direction is taken from the axis velocity per unit rho, ``atan2(b, a)`` of eq. 19: it
    depends on (phi, theta) only, so ``ds_dicm`` has a zero rho column and stays finite at
    rho = 0 (a start from standstill), where ``atan2(rho·b, rho·a)`` would differentiate to
    0/0. Where the ICM lies on a wheel's steering axis (a = b = 0) its row is meaningless
    (NaN, or huge from rounding); :func:`wheel_rates` returns NaN there.
    """
    icm = ca.SX.sym("icm", 3)
    steer = ca.SX.sym("steer", platform.n_wheels)
    twist = icm_to_twist(icm, platform.d_max)
    ax, ay = axis_velocities(platform, twist)
    a, b = axis_velocities(platform, icm_to_twist(ca.vertcat(1.0, icm[1], icm[2]), platform.d_max))
    s0 = ca.atan2(b, a)
    d = platform.offsets
    speed = ax * ca.cos(steer) + ay * ca.sin(steer) + twist[2] * ca.DM(d)
    return ca.Function(
        "setpoint_jacobian",
        [icm, steer],
        [ca.jacobian(s0, icm), ca.jacobian(speed, icm)],
        ["icm", "steer"],
        ["ds_dicm", "dv_dicm"],
    )


def wheel_rates(
    platform: Platform, icm: Any, icm_rate: Any, steer: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Steering rates and drive accelerations from the ICM and its rate, paper eq. 25.

    Parameters
    ----------
    icm, icm_rate : array_like, shape (3,)
    steer : array_like, shape (W,)
        The branch in use (from :func:`wheel_setpoints`).

    Returns
    -------
    steer_rate : ndarray, shape (W,), rad/s
        Finite at standstill (rho = 0); NaN for a wheel whose steering axis holds the ICM,
        where the direction is undefined.
    speed_rate : ndarray, shape (W,), m/s²
    """
    ds, dv = setpoint_jacobian(platform)(icm, steer)
    q = np.asarray(icm_rate, dtype=float).reshape(3)
    i = np.asarray(icm, dtype=float).reshape(3)
    # Axis speed per unit rho: zero (up to rounding) where the ICM is on the steering axis.
    _, unit_speed = steering_directions(platform, np.array([1.0, i[1], i[2]]))
    steer_rate = np.where(unit_speed > SINGULAR_SPEED, np.asarray(ds).dot(q), np.nan)
    return steer_rate, np.asarray(dv).dot(q)


# --------------------------------------------------------------------------- inverse
def estimate_twist(platform: Platform, steer: Any, speed: Any) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares twist from measured steering angles and wheel speeds (paper §IV, f⁻¹*).

    Each wheel gives two equations in the twist: the platform velocity at its contact point
    (eqs. 13–16) projected on the rolling direction equals its speed, and projected on the
    wheel's axle equals zero (no side slip).

    Parameters
    ----------
    steer, speed : array_like, shape (..., W)
        rad and m/s at the contact point.

    Returns
    -------
    twist : ndarray, shape (..., 3)
        ``(vx, vy, omega)``.
    residual : ndarray, shape (...)
        RMS over wheels of the mismatch between each wheel's velocity and the fitted rigid
        motion, m/s: the measure of wheel disagreement (slip). Zero when all wheels agree on one
        ICM.

    Where the fit is singular (two contact points coincide, and every other wheel leaves the
    rotation about them free) the minimum-norm solution is returned.

    Raises
    ------
    InputError
        A NaN or infinite entry, or not one value per wheel.
    """
    w = platform.n_wheels
    s = _wheel_array(steer, w, "estimate_twist: steer")
    v = _wheel_array(speed, w, "estimate_twist: speed")
    try:
        s, v = np.broadcast_arrays(s, v)
    except ValueError:
        raise InputError(
            f"estimate_twist: steer {s.shape} and speed {v.shape} do not match"
        ) from None
    if s.ndim == 0 or s.shape[-1] != w:
        s, v = (np.broadcast_to(x, (*s.shape[:-1], w)) for x in (s, v))
    x, y, d = _wheel_geometry(platform)
    cs, sn = np.cos(s), np.sin(s)
    cx = x + d * sn
    cy = y - d * cs
    zeros = np.zeros_like(s)
    rows_e = np.stack([cs, sn, cx * sn - cy * cs], axis=-1)
    rows_n = np.stack([-sn, cs, cx * cs + cy * sn], axis=-1)
    a = np.concatenate([rows_e, rows_n], axis=-2)  # (..., 2W, 3)
    b = np.concatenate([v, zeros], axis=-1)  # (..., 2W)
    ata = np.einsum("...ki,...kj->...ij", a, a)
    atb = np.einsum("...ki,...k->...i", a, b)
    try:
        twist = np.linalg.solve(ata, atb[..., None])[..., 0]
    except np.linalg.LinAlgError:
        twist = np.einsum("...ij,...j->...i", np.linalg.pinv(ata), atb)
    r = np.einsum("...ki,...i->...k", a, twist) - b
    residual = np.sqrt(np.sum(r * r, axis=-1) / s.shape[-1])
    return twist, residual


def integrate_poses(twist: Any, dt: float, pose0: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
    """World poses from a sequence of robot-frame twists, each held for ``dt`` (exact on SE(2)).

    Parameters
    ----------
    twist : array_like, shape (n, 3)
    dt : float, s
    pose0 : (x, y, heading) before the first step

    Returns
    -------
    ndarray, shape (n, 3)
        Pose at the end of each step, world frame (x, y in m, heading in rad, unwrapped).
    """
    t = np.asarray(twist, dtype=float).reshape(-1, 3)
    p0 = np.asarray(pose0, dtype=float)
    vx, vy, w = t[:, 0], t[:, 1], t[:, 2]
    a = w * dt
    small = np.abs(a) < 1e-9
    safe = np.where(small, 1.0, a)
    # Body-frame displacement of a constant twist held for dt: the SE(2) exponential.
    sa = np.where(small, 1.0 - a * a / 6.0, np.sin(safe) / safe)
    ca_ = np.where(small, a / 2.0, (1.0 - np.cos(safe)) / safe)
    dxb = (vx * sa - vy * ca_) * dt
    dyb = (vx * ca_ + vy * sa) * dt
    heading_end = p0[2] + np.cumsum(a)
    heading_start = heading_end - a
    ch, sh = np.cos(heading_start), np.sin(heading_start)
    x = p0[0] + np.cumsum(ch * dxb - sh * dyb)
    y = p0[1] + np.cumsum(sh * dxb + ch * dyb)
    return np.stack([x, y, heading_end], axis=-1)
