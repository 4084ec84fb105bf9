"""Closed-loop simulation: controller (→ smoother) → limited wheel modules → achieved motion.

:func:`simulate` runs any :class:`~icmplan.controllers.base.Controller` on a command sequence
and returns a :class:`~icmplan.runfile.Run`. The plant is :class:`WheelModules`: each wheel's
steering is a profiled position controller within its steering-rate and -acceleration limits,
each drive follows its speed setpoint within the drive-acceleration and -speed limits. The
achieved twist is the least-squares fit of the modules' motion (:func:`estimate_twist`), its
residual is the slip, and the pose integrates the achieved twist. The simulation models
kinematics and actuator limits, not forces: wheels that disagree on the ICM show as slip.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

import icmplan
from icmplan.controllers.base import Controller
from icmplan.errors import InputError, check_interrupt
from icmplan.kinematics import clamp_command, estimate_twist, integrate_poses, twist_to_icm
from icmplan.platform import Platform
from icmplan.runfile import Run
from icmplan.state import Mode, Setpoint, WheelState

__all__ = ["Smoother", "WheelModules", "initial_angles", "record_run", "safe_stop", "simulate"]

#: Relative slack on the limits when deciding that a setpoint is feasible and executed exactly:
#: finite differences of a sequence planned at the limit land a few ulps either side of it.
_FEASIBLE_RTOL = 1e-9
#: A module within this (relative) distance of its previous setpoint is on it, rad.
_SYNC_TOL = 1e-9


class Smoother(Protocol):
    """Optional stage between controller and wheel modules (e.g. Ruckig jerk limiting)."""

    def reset(self, state: WheelState) -> None: ...

    def step(self, setpoint: Setpoint, state: WheelState) -> Setpoint: ...


@dataclass
class WheelModules:
    """The wheel modules of a platform: steering and drive actuators with limits.

    Steering: a profiled position controller per wheel. Given the setpoint ``s_k`` for the end
    of the period and the previous setpoint ``s_{k−1}``, it takes the rate
    ``(s_k − s)/dt`` when that is within ``steer_rate`` and changes the current rate by no more
    than ``steer_accel·dt`` (then it lands on the setpoint exactly); otherwise it commands the
    feed-forward rate ``(s_k − s_{k−1})/dt`` plus an approach rate towards the setpoint capped so
    that it can brake in time (the discrete form of ``sqrt(2·a·|e|)``), and clips that to the
    acceleration and rate limits: a module asked for more saturates and catches up without
    overshooting a stationary target. The rate is held over the period (angles change linearly).

    Drive: the speed moves towards its setpoint by at most ``drive_accel·dt`` per period and
    stays within ``±drive_speed``.

    Attributes (state, each shape (W,))
    -----------------------------------
    steer : rad, continuous;  steer_rate : rad/s;  speed : m/s;  speed_rate : m/s²;
    last_steer_setpoint : rad (for the feed-forward).
    """

    platform: Platform
    steer: np.ndarray
    steer_rate: np.ndarray
    speed: np.ndarray
    speed_rate: np.ndarray
    last_steer_setpoint: np.ndarray

    @classmethod
    def at_rest(cls, platform: Platform, steer: Any = None) -> WheelModules:
        s = WheelState.at_rest(platform, steer)
        return cls(
            platform,
            s.steer.copy(),
            s.steer_rate.copy(),
            s.speed.copy(),
            s.speed_rate.copy(),
            s.steer.copy(),
        )

    def state(self) -> WheelState:
        """The measured state (copies)."""
        return WheelState(
            self.steer.copy(), self.steer_rate.copy(), self.speed.copy(), self.speed_rate.copy()
        )

    def step(self, steer_setpoint: np.ndarray, speed_setpoint: np.ndarray) -> None:
        """Advance one control period towards the setpoints (shape (W,) each)."""
        lim = self.platform.limits
        dt = self.platform.dt
        target = np.asarray(steer_setpoint, dtype=float)
        s, r = self.steer, self.steer_rate
        vmax, amax = lim.steer_rate, lim.steer_accel
        dv = amax * dt

        exact_rate = (target - s) / dt
        # Exact execution while the module is on its previous setpoint (a feasible sequence
        # keeps it there); a module that lags catches up on the braking-limited profile below,
        # which also lands on the setpoint, so that it never arrives faster than it can stop.
        synced = np.abs(s - self.last_steer_setpoint) <= _SYNC_TOL * (1.0 + np.abs(s))
        exact = (
            synced
            & (np.abs(exact_rate) <= vmax * (1.0 + _FEASIBLE_RTOL))
            & (np.abs(exact_rate - r) <= dv * (1.0 + _FEASIBLE_RTOL))
        )

        if np.all(exact):
            new_rate, new_steer = exact_rate, target.copy()
        else:
            # Feed-forward: the setpoint's own rate. What remains is the lag behind the previous
            # setpoint, closed at the largest approach rate from which braking by a·dt per
            # period still stops within the lag (the discrete sqrt(2·a·|lag|); _braking_rate).
            ff = (target - self.last_steer_setpoint) / dt
            lag = self.last_steer_setpoint - s
            approach = _braking_rate(np.abs(lag), amax, dt)
            want = ff + np.sign(lag) * approach
            want = np.clip(want, r - dv, r + dv)
            want = np.clip(want, -vmax, vmax)
            new_rate = np.where(exact, exact_rate, want)
            new_steer = np.where(exact, target, s + want * dt)

        v = self.speed
        vs = np.asarray(speed_setpoint, dtype=float)
        ddv = lim.drive_accel * dt
        new_speed = np.clip(vs, v - ddv, v + ddv)
        new_speed = np.clip(new_speed, -lim.drive_speed, lim.drive_speed)

        self.steer_rate = new_rate
        self.steer = new_steer
        self.speed_rate = (new_speed - v) / dt
        self.speed = new_speed
        self.last_steer_setpoint = target.copy()


def _braking_rate(distance: np.ndarray, accel: float, dt: float) -> np.ndarray:
    """Largest rate for this period from which a stop within ``distance`` (≥ 0) is possible.

    With rates held over periods of ``dt`` and changed by at most ``accel·dt`` per period, the
    shortest stop from ``m·accel·dt`` covers ``accel·dt²·((K+1)·m − K(K+1)/2)``, ``K =
    ceil(m) − 1`` (this period included). Solved for m: with ``E = distance/(accel·dt²)`` and
    ``K = floor((sqrt(1 + 8E) − 1)/2)``, ``m = min(K + 1, E/(K + 1) + K/2)``. About
    ``sqrt(2·accel·distance)`` for a long distance; ``distance/dt`` (landing) for a short one.
    Following it never overshoots: the cap one period later is at least this rate − accel·dt.
    """
    e = distance / (accel * dt * dt)
    k = np.floor(0.5 * (np.sqrt(1.0 + 8.0 * e) - 1.0))
    m = np.minimum(k + 1.0, e / (k + 1.0) + 0.5 * k)
    return m * accel * dt


def safe_stop(platform: Platform, state: WheelState, icm: np.ndarray | None = None) -> Setpoint:
    """Setpoints that bring the base to standstill within the limits while the wheels agree.

    The steering angles are held (a steering rate still running is braked by one common factor
    at no more than ``steer_accel``); all wheel speeds are scaled down by one common factor so
    the largest falls by at most ``drive_accel·dt``: the wheels keep agreeing on one ICM and
    stop together. Mode OTHER.
    """
    lim = platform.limits
    dt = platform.dt
    r = np.asarray(state.steer_rate, dtype=float)
    rmax = float(np.max(np.abs(r))) if r.size else 0.0
    rf = max(0.0, 1.0 - lim.steer_accel * dt / rmax) if rmax > 0.0 else 0.0
    steer = state.steer + rf * r * dt
    v = np.asarray(state.speed, dtype=float)
    vmax = float(np.max(np.abs(v))) if v.size else 0.0
    vf = max(0.0, 1.0 - lim.drive_accel * dt / vmax) if vmax > 0.0 else 0.0
    speed = vf * v
    if icm is None:
        twist, _ = estimate_twist(platform, steer, speed)
        icm = twist_to_icm(twist, platform.d_max)
    else:
        icm = np.array([vf * float(icm[0]), float(icm[1]), float(icm[2])])
    return Setpoint(
        steer, speed, np.asarray(icm, dtype=float), Mode.OTHER, 0.0, {"safe_stop": True}
    )


def _settings_of(obj: Any) -> Any:
    settings = getattr(obj, "settings", None)
    if callable(settings):
        try:
            return settings()
        except Exception:  # a smoother's settings() is optional; its repr is enough
            return repr(obj)
    return repr(obj)


def _finite_setpoint(sp: Setpoint, w: int) -> bool:
    steer = np.asarray(sp.steer, dtype=float)
    speed = np.asarray(sp.speed, dtype=float)
    return (
        steer.shape == (w,)
        and speed.shape == (w,)
        and bool(np.all(np.isfinite(steer)))
        and bool(np.all(np.isfinite(speed)))
    )


def _preview_table(platform: Platform, src: np.ndarray, rows: int) -> np.ndarray:
    """The commands a controller may preview, clamped (non-finite rows zero), padded with the
    last row to at least ``rows`` rows so that every window exists."""
    if src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 1:
        raise InputError(f"simulate: preview must have shape (m, 3), got {src.shape}")
    ok = np.all(np.isfinite(src), axis=1)
    table = np.zeros_like(src)
    if np.any(ok):
        table[ok], _ = clamp_command(platform, src[ok])
    need = rows - table.shape[0]
    if need > 0:
        table = np.vstack([table, np.repeat(table[-1:], need, axis=0)])
    return table


def _window(table: np.ndarray | None, command: np.ndarray, k: int, steps: int) -> np.ndarray | None:
    """The preview of step ``k``: rows k..k+steps−1 of ``table`` with row 0 the clamped
    command; without a table, the command held (no future known); None without preview."""
    if table is not None:
        window = table[k : k + steps].copy()
        window[0] = command
        return window
    if steps > 0:
        return np.repeat(command[None], steps, axis=0)
    return None


def _controller_step(
    controller: Controller,
    smoother: Smoother | None,
    t: float,
    command: np.ndarray,
    state: WheelState,
    window: np.ndarray | None,
) -> tuple[Setpoint | None, Setpoint | None, float]:
    """One step of the controller (→ smoother): the setpoint to send (None when it is not
    finite: a controller must never emit NaN; if one does, the base stops safely), the
    controller's own setpoint (None when not finite), and the solve time, ms (the
    controller's own figure, or the wall time of its step where it reports 0)."""
    w = len(state.steer)
    t0 = time.perf_counter()
    raw = controller.step(t, command, state, window)
    elapsed = (time.perf_counter() - t0) * 1e3
    solve_ms = raw.solve_ms if raw.solve_ms > 0.0 else elapsed
    own = raw if _finite_setpoint(raw, w) else None
    sp = smoother.step(raw, state) if smoother is not None and own is not None else raw
    return (sp if _finite_setpoint(sp, w) else None), own, solve_ms


def initial_angles(platform: Platform, initial_steer: Any, where: str) -> np.ndarray:
    """Steering angles before the first step, shape (W,), rad: None = every wheel at 0, one
    angle for all wheels, or one per wheel. Raises InputError (naming ``where``) otherwise."""
    w = platform.n_wheels
    if initial_steer is None:
        return np.zeros(w)
    try:
        steer0 = np.broadcast_to(np.asarray(initial_steer, dtype=float), (w,)).copy()
    except ValueError:
        raise InputError(
            f"{where}: initial_steer must be one angle or {w} angles, got {np.shape(initial_steer)}"
        ) from None
    if not np.all(np.isfinite(steer0)):
        raise InputError(f"{where}: initial_steer must be finite")
    # Two contact points in one place (offsets reaching across axes closer than twice the
    # offset): the wheels would stand in each other and the start is not a state of the base.
    cp = platform.axes + platform.offsets[:, None] * np.stack([np.sin(steer0), -np.cos(steer0)], 1)
    for i in range(w):
        for j in range(i):
            if float(np.hypot(*(cp[i] - cp[j]))) < 1e-6:
                names = platform.wheels[j].name, platform.wheels[i].name
                raise InputError(
                    f"{where}: initial_steer puts the contact points of wheels '{names[0]}' "
                    f"and '{names[1]}' in one place"
                )
    return steer0


def simulate(
    platform: Platform,
    commands: Any,
    controller: Controller,
    *,
    initial_steer: Any = None,
    smoother: Smoother | None = None,
    scenario: str = "",
    preview: Any = None,
    progress: Callable[[int, int], None] | None = None,
) -> Run:
    """Run ``controller`` in closed loop on ``commands`` and record the run (SPEC §7).

    One loop over the steps with its recording arrays in view (longer than most functions
    for that reason); what stands alone is a function of its own: the preview table and
    window, the controller's step, the safe stop and the run record (:func:`record_run`).

    Parameters
    ----------
    platform : Platform
    commands : array_like, shape (n, 3)
        Commanded twists ``(vx, vy, omega)``, robot frame, one per control period
        ``platform.dt``, held over it: row k is the command at ``t = k·dt``. Each row is
        clamped to the command limits (:func:`clamp_command`). A row that is not finite (NaN or
        inf) is not given to the controller: a safe stop (:func:`safe_stop`) holds the steering
        and brings the wheels to rest together within ``drive_accel``; such rows get mode 2 and
        are counted as ``nan_steps``. When finite commands resume, controller and smoother are
        reset to the wheel state then (their memory is stale).
    controller : Controller
    initial_steer : array_like, shape (W,) or scalar, optional
        Steering angles at the start, rad; default 0 (rolling along +x). The base starts at rest.
    smoother : optional
        ``reset(state)`` and ``step(setpoint, state) -> Setpoint``, applied between controller
        and wheel modules (not to safe-stop rows).
    scenario : str
        Name recorded in ``meta``.
    preview : array_like, shape (m, 3), or True, optional
        Commands the controller may preview (``True``: ``commands`` themselves); a controller
        with ``preview_steps = p`` gets rows k..k+p−1 (clamped; padded with the last row;
        non-finite rows replaced by zero), with row 0 replaced by the clamped command of step
        k. Default None: no controller sees the future (SPEC §6); one that asks for a
        preview gets the current command held over its window.
    progress : callable(k, n), optional
        Called after each step with the number of steps done and the total.

    Returns
    -------
    Run
        Setpoint rates and accelerations are backward differences of the setpoints; row 0's
        are taken from the initial state at rest. ``solve_ms`` is the controller's own figure,
        or the wall time of ``controller.step`` where it reports 0.
    """
    cmd_raw = np.asarray(commands, dtype=float)
    if cmd_raw.ndim != 2 or cmd_raw.shape[1] != 3 or cmd_raw.shape[0] < 1:
        raise InputError(
            f"simulate: commands must have shape (n, 3) with n ≥ 1, got {cmd_raw.shape}"
        )
    n = cmd_raw.shape[0]
    w = platform.n_wheels
    dt = platform.dt
    steer0 = initial_angles(platform, initial_steer, "simulate")

    finite = np.all(np.isfinite(cmd_raw), axis=1)
    cmd = np.zeros_like(cmd_raw)
    scaled = np.zeros(n, dtype=bool)
    if np.any(finite):
        cmd[finite], scaled[finite] = clamp_command(platform, cmd_raw[finite])

    p_steps = int(getattr(controller, "preview_steps", 0) or 0)
    prev_all = None
    if p_steps > 0 and preview is not None and preview is not False:
        src = cmd_raw if preview is True else np.asarray(preview, dtype=float)
        prev_all = _preview_table(platform, src, n + p_steps)

    modules = WheelModules.at_rest(platform, steer0)
    state = modules.state()
    controller.reset(state)
    if smoother is not None:
        smoother.reset(state)

    out_steer = np.zeros((n, w))
    out_speed = np.zeros((n, w))
    out_icm = np.zeros((n, 3))
    act_steer = np.zeros((n, w))
    act_speed = np.zeros((n, w))
    ctrl_steer = np.full((n, w), np.nan)  # the controller's own setpoints (NaN: none)
    ctrl_speed = np.full((n, w), np.nan)
    mode = np.zeros(n, dtype=np.int64)
    solve_ms = np.zeros(n)
    nan_steps = 0
    bad_setpoints = 0
    stopping = False
    last_icm: np.ndarray | None = None

    for k in range(n):
        # A signal that arrived inside a solver (which swallowed the exception) stops here.
        check_interrupt()
        t = k * dt
        sp: Setpoint | None = None
        if finite[k]:
            if stopping:
                controller.reset(state)
                if smoother is not None:
                    smoother.reset(state)
                stopping = False
            window = _window(prev_all, cmd[k], k, p_steps)
            sp, own, solve_ms[k] = _controller_step(
                controller, smoother, t, cmd[k].copy(), state, window
            )
            if own is not None:
                ctrl_steer[k] = own.steer
                ctrl_speed[k] = own.speed
            if sp is None:
                bad_setpoints += 1
        else:
            nan_steps += 1
        if sp is None:
            sp = safe_stop(platform, state, last_icm)
            stopping = True
            mode[k] = int(Mode.OTHER)
            ctrl_steer[k] = sp.steer
            ctrl_speed[k] = sp.speed
        else:
            mode[k] = int(sp.mode)
        out_steer[k] = sp.steer
        out_speed[k] = sp.speed
        icm_k = np.asarray(sp.icm, dtype=float).reshape(3)
        out_icm[k] = icm_k if np.all(np.isfinite(icm_k)) else 0.0
        last_icm = out_icm[k].copy()
        modules.step(out_steer[k], out_speed[k])
        act_steer[k] = modules.steer
        act_speed[k] = modules.speed
        state = modules.state()
        if progress is not None:
            progress(k + 1, n)

    return record_run(
        platform,
        steer=out_steer,
        speed=out_speed,
        icm=out_icm,
        steer_actual=act_steer,
        speed_actual=act_speed,
        steer0=steer0,
        cmd=cmd,
        cmd_raw=cmd_raw,
        mode=mode,
        solve_ms=solve_ms,
        controller={"name": controller.name, "settings": controller.settings()},
        smoother=None
        if smoother is None
        else {"name": type(smoother).__name__, "settings": _settings_of(smoother)},
        scenario=scenario,
        meta={
            "nan_steps": nan_steps,
            "scaled_steps": int(np.count_nonzero(scaled)),
            "bad_setpoints": bad_setpoints,
        },
        ctrl_steer=ctrl_steer,
        ctrl_speed=ctrl_speed,
    )


def record_run(
    platform: Platform,
    *,
    steer: np.ndarray,
    speed: np.ndarray,
    icm: np.ndarray,
    steer_actual: np.ndarray,
    speed_actual: np.ndarray,
    steer0: np.ndarray,
    cmd: np.ndarray | None,
    cmd_raw: np.ndarray | None,
    mode: np.ndarray,
    solve_ms: np.ndarray,
    controller: dict[str, Any],
    smoother: dict[str, Any] | None,
    scenario: str,
    meta: dict[str, Any],
    pose0: Any = (0.0, 0.0, 0.0),
    ctrl_steer: np.ndarray | None = None,
    ctrl_speed: np.ndarray | None = None,
) -> Run:
    """The :class:`~icmplan.runfile.Run` of setpoints the wheel modules executed (the one place
    a run is assembled: :func:`simulate` and the planner's ideal execution).

    ``steer``, ``speed`` (n, W) and ``icm`` (n, 3) are the setpoints sent, ``steer_actual`` and
    ``speed_actual`` (n, W) what the modules reached, ``steer0`` (W,) the angles before row 0
    (the base starts at rest), ``pose0`` the pose before row 0. The achieved twist and slip are
    fitted to the modules' motion, the pose integrates the twist; setpoint rates and
    accelerations are backward differences, row 0's from the initial state at rest.
    ``cmd`` None records the achieved twist as the command. ``controller`` and ``smoother``
    (name and settings) and ``scenario`` open ``meta``; the keys of ``meta`` follow.
    """
    dt = platform.dt
    n, w = steer.shape
    twist, slip = estimate_twist(platform, steer_actual, speed_actual)
    pose = integrate_poses(twist, dt, pose0)
    prev_steer = np.vstack([steer0[None, :], steer[:-1]])
    steer_rate = (steer - prev_steer) / dt
    steer_accel = np.diff(np.vstack([np.zeros((1, w)), steer_rate]), axis=0) / dt
    prev_speed = np.vstack([np.zeros((1, w)), speed[:-1]])
    wheel_accel = (speed - prev_speed) / dt
    full: dict[str, Any] = {
        "platform": platform.to_dict(),
        "limits": asdict(platform.limits),
        "controller": controller,
        "smoother": smoother,
        "scenario": scenario,
        "icmplan": icmplan.__version__,
        "dt": dt,
        "n_steps": n,
        **meta,
    }
    return Run(
        t=np.arange(n) * dt,
        cmd=twist.copy() if cmd is None else cmd,
        twist=twist,
        icm=icm,
        steer=steer,
        steer_rate=steer_rate,
        steer_accel=steer_accel,
        wheel_speed=speed,
        wheel_accel=wheel_accel,
        pose=pose,
        slip=slip,
        mode=mode,
        solve_ms=solve_ms,
        meta=full,
        cmd_raw=cmd_raw,
        steer_init=steer0,
        steer_actual=steer_actual,
        speed_actual=speed_actual,
        ctrl_steer=ctrl_steer,
        ctrl_speed=ctrl_speed,
    )
