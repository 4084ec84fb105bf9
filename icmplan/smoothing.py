"""Jerk-limited smoothing of wheel setpoints with Ruckig's online trajectory generation.

:class:`RuckigSmoother` sits between a controller and the wheel modules and is called once per
control period ``dt = platform.dt``. Every wheel contributes two degrees of freedom (DoFs):

* its steering angle, on Ruckig's *position* interface: the target is the controller's angle
  ``s_k`` with the controller's steering rate and acceleration at that sample, within
  ``steer_rate``, ``steer_accel`` and ``steer_jerk``;
* its drive speed, on the *velocity* interface: the target is the controller's speed ``v_k``
  with its rate of change, within ``drive_speed``, ``drive_accel`` and ``drive_jerk``.

By default all ``2·W`` DoFs are one Ruckig instance (``per_dof_control_interface``) with time
synchronisation: steering and drive of every wheel reach their targets at the same instant, so
when one wheel's steering is held back by its limits, the other DoFs are slowed with it and the
wheels stay closer to one ICM than with every DoF smoothed on its own
(``scripts/bench_smoothing.py`` measures the slip each choice adds; ``notes/smoothing.md``).

The online loop
---------------
Each period the smoother asks Ruckig for a trajectory from its own previous output (position,
velocity and acceleration of every DoF) to the new target with a *minimum duration of one
period*, and emits the planned state one period later. Where the raw stream is itself within
the limits, that plan lands on it exactly and the stream passes unchanged; where it is not, the
plan takes longer and the output follows as closely as the limits allow. The concatenated
output is one trajectory with continuous acceleration and bounded jerk, so the finite
differences of the emitted setpoints on the ``dt`` grid (what the wheel modules and the run file
see) respect every velocity, acceleration and jerk limit. (Without the minimum duration Ruckig
reaches a moving target early and runs on past it at the target velocity; with
``Synchronization.No`` on several DoFs it applies the minimum duration only to the slowest one,
so ``synchronize="none"`` uses one Ruckig instance per DoF.)

A controller's output that moves is never "reached": Ruckig re-plans every period. When the
one-period plan does not land on the raw setpoint (it is out of reach within the limits), a
second plan is tried towards the raw angles *at rest* (target steering rates and all target
accelerations 0; drive speeds as before), and the plan whose next state is nearer the raw
setpoint is taken (counted as ``replans``). Under time synchronisation a DoF that has to wait
for a slower one (a drive limited by its jerk, say) would otherwise back up to take a run-up
to the target's rate, and a stale target state can often only be met by a detour
(overshooting and coming back to meet it at its velocity) although the real target has moved
on.

Rate estimates
--------------
The controller gives angles and speeds only. Where the raw stream is within the limits, the
target rates are the derivatives, at the newest sample, of the cubic through the last four raw
setpoints (``estimate="cubic"``; ``"quadratic"``: through three), e.g. for the steering
``ṡ = (11·s_k − 18·s_{k−1} + 9·s_{k−2} − 2·s_{k−3})/(6·dt)``. These are consistent with the
positions, which the exact one-period plan needs: with the plain backward difference
``(s_k − s_{k−1})/dt`` the target velocity lags the target angle by half a period and the exact
plan is infeasible for any curved stream. Where the raw stream moves faster than the limits, a
difference is a jump, not a rate: the target rate is the smaller of the last two backward
differences ``(s_k − s_{k−1})/dt`` and ``(s_{k−1} − s_{k−2})/dt`` if they have the same sign
(a rate that has lasted, e.g. a ramp faster than the limit), else 0 (after a single step: a
target passed at full rate would be overshot, and under synchronisation a DoF that has to wait
for a slower one backs up for a run-up); the target steering acceleration is then 0 (the drive's
target acceleration follows the same rule). Target rates are clipped to the limits and target
accelerations so that the target state can brake within the velocity limit
(``|a| ≤ sqrt(2·j_max·(v_max − |v|))``: Ruckig rejects others, and the velocity interface does
not enforce ``max_velocity`` itself).

Failures
--------
* Ruckig errors (a ``Result.Error*``, ``RuckigError`` on invalid input, a result code the Python
  binding cannot name, e.g. ``-101`` for a target too far away to plan) and outputs that are not
  finite or not within the limits are caught and counted; the step is retried unsynchronised,
  and if that fails too, :func:`jerk_limited_step` (our own braking-aware per-DoF step) takes
  the period. The output is never NaN.
* A setpoint with a NaN or infinite entry is not passed on: the smoother holds, bringing every
  steering rate and drive speed to zero together within the limits, and resumes from that state
  when finite setpoints return (counted as ``hold_steps``).

Working limits and the final clip
---------------------------------
Ruckig is given working limits no higher than the platform's and capped to the scale of the
setpoints seen since ``reset`` (:meth:`RuckigSmoother._grow_limits`): with limits many orders
of magnitude beyond the motion of one period (steering rate 1e3, acceleration 1e6, jerk 1e9)
it fails, and the fallback's coarse jerk grid then emitted 931 m/s for a 0.3 m/s command. Every
output then goes through :func:`icmplan.limits.clip_setpoints` from the previous output, which
also enforces the drive motor's bound with its compensation term (SPEC §2) that Ruckig does not
know; the drive targets are kept within that bound, and where the clip still acts the hard
limits win over the jerk bound for that step (``stats.clipped``; Ruckig continues from the
clipped state).

The measured ``state`` is used by ``reset`` only: the wheel modules execute a feasible stream
exactly, so the smoother's own output is the state Ruckig needs.

Setpoints within the limits
---------------------------
A setpoint its controller planned from the measured state within every limit (marked
``info[WITHIN_LIMITS]``: the MPC with its jerk rows) whose finite differences from the
previous outputs are within every limit (steering rate, acceleration and jerk; drive speed with
the motor bound, acceleration and jerk -- the differences the wheel modules execute and the run
file checks) is passed on unchanged (``SmoothingSettings.pass_within``, counted as
``stats.passed``). Ruckig's continuous-time plan would reshape such a stream wherever its
samples need more jerk between them than their differences show, the controller would replan
from the lagging wheels, and the loop would chatter; the MPC thus reaches its wheels as
planned. Ruckig takes over from the parabola through the last outputs
(:meth:`RuckigSmoother._pass`) at the first setpoint beyond a limit. Streams of controllers
that do not plan from the wheels (the baselines) always go through Ruckig: passed on whenever
they happen to fit, they snapped to the raw stream in one step and chattered.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import ruckig

from icmplan.kinematics import estimate_twist, flip_icm, twist_to_icm
from icmplan.limits import clip_setpoints
from icmplan.platform import Platform
from icmplan.state import WITHIN_LIMITS, Setpoint, WheelState

__all__ = [
    "STEP_MS_WINDOW",
    "Estimate",
    "Grouping",
    "IcmSource",
    "RuckigSmoother",
    "SmoothingSettings",
    "SmoothingStats",
    "Synchronize",
    "jerk_limited_step",
]

#: Ruckig's synchronisation of the DoFs' durations (``ruckig.Synchronization``):
#: ``"time"``: every DoF reaches its target at the same time; ``"phase"``: also on a straight
#: line where Ruckig can (online almost never: current and target states are rarely collinear,
#: and it falls back to ``"time"``); ``"time_if_necessary"``: only DoFs with a non-zero target
#: velocity or acceleration are synchronised; ``"none"``: each DoF on its own (one instance each).
Synchronize = Literal["time", "phase", "time_if_necessary", "none"]

#: ``"joint"``: one Ruckig instance with all 2·W DoFs (steering and drive synchronised with
#: each other); ``"split"``: one instance for the W steering angles and one for the W drives.
Grouping = Literal["joint", "split"]

#: What the smoothed :class:`Setpoint` reports as ``icm``: ``"controller"`` keeps the
#: controller's ICM (SPEC §7's run key ``icm`` is the ICM of the controller's output; the
#: achieved motion is the run's ``twist``); ``"estimate"`` fits the ICM of the smoothed wheels
#: (:func:`estimate_twist`, then :func:`twist_to_icm`, on the controller's sign of rho), which
#: costs about 0.15 ms per step.
IcmSource = Literal["controller", "estimate"]

#: Rates of the raw stream from the last four setpoints (``"cubic"``) or three (``"quadratic"``).
Estimate = Literal["cubic", "quadratic"]

_SYNC: dict[str, ruckig.Synchronization] = {
    "time": ruckig.Synchronization.Time,
    "phase": ruckig.Synchronization.Phase,
    "time_if_necessary": ruckig.Synchronization.TimeIfNecessary,
    "none": ruckig.Synchronization.No,
}

#: Relative slack when comparing planned durations and output states with their bounds.
_RTOL = 1e-9
#: Target velocities and accelerations are clipped a hair inside the limits so that Ruckig's
#: own validation (which rounds differently) never rejects them.
_INSIDE = 1.0 - 1e-12
#: Working limits (RuckigSmoother._grow_limits): velocity this many times the largest rate
#: asked, acceleration and jerk this many times the previous one per period, and a floor of the
#: velocity limit (rad/s, m/s) before anything moved.
_SCALE_V = 4.0
_SCALE_T = 2.0
_SCALE_FLOOR = 1e-6
#: How many of the latest step times :attr:`RuckigSmoother.stats` keeps (``step_ms``): a ring
#: buffer of fixed size, so a smoother running for days holds constant memory; count, mean and
#: maximum run over every step since ``reset``.
STEP_MS_WINDOW = 1 << 14


@dataclass(frozen=True)
class SmoothingSettings:
    """Settings of :class:`RuckigSmoother`.

    Attributes
    ----------
    synchronize : Synchronize
        Ruckig's synchronisation of the DoFs. Default ``"time"``: on the bundled scenarios
        it adds a quarter to a half of the slip that ``"none"`` adds (``"phase"`` behaves as
        ``"time"`` online; ``"time_if_necessary"`` a little worse).
    grouping : Grouping
        ``"joint"`` (default: steering and drive synchronised with each other, which is what
        keeps the slip low) or ``"split"``.
    icm : IcmSource
        ``"controller"`` (default) or ``"estimate"``.
    estimate : Estimate
        ``"cubic"`` (default) or ``"quadratic"`` rate estimates of the raw stream.
    rest_plan : bool
        When the one-period plan does not land on the raw setpoint, also try the plan towards
        the raw angles at rest and keep the nearer next state (default True).
    pass_within : bool
        Pass a setpoint its controller planned within the limits (``info[WITHIN_LIMITS]``)
        on unchanged when its finite differences from the previous output are within every
        limit (default True; see "Setpoints within the limits" in the module docstring).
        False gives every setpoint to Ruckig.
    """

    synchronize: Synchronize = "time"
    grouping: Grouping = "joint"
    icm: IcmSource = "controller"
    estimate: Estimate = "cubic"
    rest_plan: bool = True
    pass_within: bool = True

    def __post_init__(self) -> None:
        if self.synchronize not in _SYNC:
            raise ValueError(
                f"synchronize must be one of {sorted(_SYNC)}, got {self.synchronize!r}"
            )
        if self.grouping not in ("joint", "split"):
            raise ValueError(f"grouping must be 'joint' or 'split', got {self.grouping!r}")
        if self.icm not in ("controller", "estimate"):
            raise ValueError(f"icm must be 'controller' or 'estimate', got {self.icm!r}")
        if self.estimate not in ("cubic", "quadratic"):
            raise ValueError(f"estimate must be 'cubic' or 'quadratic', got {self.estimate!r}")
        for name in ("rest_plan", "pass_within"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SmoothingStats:
    """What a :class:`RuckigSmoother` did since its last ``reset``.

    Attributes
    ----------
    steps : int
        Calls of ``step``.
    replans : int
        Steps that took the at-rest plan instead of the one-period plan.
    ruckig_errors : int
        Ruckig calls that failed (error result, exception, non-finite or out-of-limit output).
    unsynchronized : int
        Steps done by the unsynchronised retry after such a failure.
    fallbacks : int
        Steps done by :func:`jerk_limited_step` because Ruckig failed twice.
    hold_steps : int
        Steps with a non-finite setpoint (held: decelerated to rest within the limits).
    last_result : str
        Ruckig's last result (``"Working"``, ``"Finished"``) or ``"fallback"``.
    last_error : str
        Message of the last Ruckig failure ("" if none).
    passed : int
        Steps whose setpoint was within every limit and passed on unchanged
        (``SmoothingSettings.pass_within``).
    clipped : int
        Steps whose output the final clip (:func:`icmplan.limits.clip_setpoints`) changed:
        the drive-motor bound with its compensation, which Ruckig does not know, or an output
        beyond a limit.
    step_ms : ndarray, shape (min(steps, STEP_MS_WINDOW),)
        Wall time of each of the latest ``step`` calls, ms, oldest first.
    step_ms_mean, step_ms_max : float
        Mean and maximum wall time over every step since ``reset``, ms (0 before any).
    """

    steps: int = 0
    replans: int = 0
    ruckig_errors: int = 0
    unsynchronized: int = 0
    fallbacks: int = 0
    hold_steps: int = 0
    last_result: str = ""
    last_error: str = ""
    passed: int = 0
    clipped: int = 0
    step_ms: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    step_ms_mean: float = 0.0
    step_ms_max: float = 0.0

    def __repr__(self) -> str:
        med = float(np.median(self.step_ms)) if self.step_ms.size else float("nan")
        return (
            f"SmoothingStats(steps={self.steps}, replans={self.replans}, "
            f"ruckig_errors={self.ruckig_errors}, unsynchronized={self.unsynchronized}, "
            f"fallbacks={self.fallbacks}, hold_steps={self.hold_steps}, passed={self.passed}, "
            f"clipped={self.clipped}, "
            f"last_result={self.last_result!r}, step_ms_median={med:.4f})"
        )


class _RuckigFailure(Exception):
    """A Ruckig call that did not give a usable, limit-respecting state."""


_OK_RESULTS = (ruckig.Result.Working, ruckig.Result.Finished)

_State = tuple[list[float], list[float], list[float]]


class _Group:
    """One Ruckig instance over a slice of the smoother's DoFs."""

    def __init__(
        self,
        dofs: slice,
        interfaces: list[ruckig.ControlInterface],
        vmax: list[float],
        amax: list[float],
        jmax: list[float],
        dt: float,
        sync: ruckig.Synchronization,
    ) -> None:
        n = len(interfaces)
        self.dofs = dofs
        self.n = n
        self.sync = sync
        self.otg = ruckig.Ruckig(n, dt)
        self.inp = ruckig.InputParameter(n)
        self.out = ruckig.OutputParameter(n)
        inp = self.inp
        inp.per_dof_control_interface = interfaces
        inp.max_velocity = vmax
        inp.max_acceleration = amax
        inp.max_jerk = jmax
        inp.synchronization = sync
        inp.minimum_duration = dt
        self._horizon = dt
        self._sync_now = sync
        self.vmax = vmax
        self.amax = amax
        self.velocity_dofs = [
            i for i, c in enumerate(interfaces) if c == ruckig.ControlInterface.Velocity
        ]
        # Braking-invariant bound on |a|·|a| / (2·j_max): checked on the output.
        self.inv2j = [0.5 / j for j in jmax]

    def set_limits(self, vmax: list[float], amax: list[float], jmax: list[float]) -> None:
        inp = self.inp
        inp.max_velocity = vmax
        inp.max_acceleration = amax
        inp.max_jerk = jmax
        self.vmax = vmax
        self.amax = amax
        self.inv2j = [0.5 / j for j in jmax]

    def set_current(self, p: list[float], v: list[float], a: list[float]) -> None:
        self.inp.current_position = p
        self.inp.current_velocity = v
        self.inp.current_acceleration = a

    def plan(
        self,
        p: list[float],
        v: list[float],
        a: list[float],
        horizon: float,
        sync: ruckig.Synchronization | None = None,
    ) -> tuple[str, float]:
        """Plan from the current state to the target; returns (result name, duration).

        Raises _RuckigFailure when Ruckig reports an error or raises.
        """
        inp = self.inp
        inp.target_position = p
        inp.target_velocity = v
        inp.target_acceleration = a
        if horizon != self._horizon:
            inp.minimum_duration = horizon
            self._horizon = horizon
        want = self.sync if sync is None else sync
        if want != self._sync_now:
            inp.synchronization = want
            self._sync_now = want
        try:
            result = self.otg.update(inp, self.out)
        except Exception as exc:  # RuckigError, or ValueError for a code the binding lacks
            raise _RuckigFailure(" ".join(str(exc).split())[:300]) from None
        if result not in _OK_RESULTS:
            raise _RuckigFailure(f"ruckig result {getattr(result, 'name', result)}")
        return result.name, self.out.trajectory.duration

    def new_state(self, strict: bool = False) -> _State:
        """The planned state one period ahead; raises _RuckigFailure if it is unusable.

        Checks the velocity-interface DoFs (or, if ``strict``, all of them) against the
        limits: the velocity interface does not enforce ``max_velocity``, and a DoF that
        arrives before the period ends (unsynchronised, without the minimum duration) runs on
        at its target state.
        """
        out = self.out
        p, v, a = out.new_position, out.new_velocity, out.new_acceleration
        if not math.isfinite(sum(p) + sum(v) + sum(a)):
            raise _RuckigFailure("non-finite output")
        tol = 1.0 + _RTOL
        vmax, amax, inv2j = self.vmax, self.amax, self.inv2j
        for i in range(self.n) if strict else self.velocity_dofs:
            # |v| within the limit, now and after braking the acceleration to zero.
            vi, ai = v[i], a[i]
            reach = vi + ai * abs(ai) * inv2j[i]
            if abs(vi) > vmax[i] * tol or abs(reach) > vmax[i] * tol or abs(ai) > amax[i] * tol:
                raise _RuckigFailure(f"DoF {i}: output (v={vi:g}, a={ai:g}) beyond its limits")
        return p, v, a


def _consistent_accel(v: float, a: float, vmax: float, jmax: float) -> float:
    """``a`` clipped so that braking it to zero at ``jmax`` keeps ``|v|`` within ``vmax``.

    Either way in time: Ruckig checks a target state backwards (how it was reached) and our
    invariant forwards (the state after it), so ``|a| ≤ sqrt(2·jmax·(vmax − |v|))``.
    """
    room = vmax - abs(v)
    lim = math.sqrt(2.0 * jmax * room) * _INSIDE if room > 0.0 else 0.0
    return min(max(a, -lim), lim)


def _clip(x: float, lim: float) -> float:
    return min(max(x, -lim), lim)


class RuckigSmoother:
    """Jerk-limited smoothing of a controller's wheel setpoints (see the module docstring).

    Parameters
    ----------
    platform : Platform
        Limits (``steer_rate/accel/jerk``, ``drive_speed/accel/jerk``) and ``dt``.
    settings : SmoothingSettings, optional

    Notes
    -----
    ``reset(state)`` must be called before the first ``step``; it also clears :attr:`stats`.
    """

    name = "ruckig"

    def __init__(self, platform: Platform, settings: SmoothingSettings | None = None) -> None:
        self.platform = platform
        self.settings_ = settings if settings is not None else SmoothingSettings()
        cfg = self.settings_
        lim = platform.limits
        w = platform.n_wheels
        self._w = w
        self._dt = platform.dt
        # The platform's limits; Ruckig is given the working limits _vmax, _amax, _jmax
        # (_working_limits: never above these, capped to the scale of the setpoints).
        self._limits = (
            (lim.steer_rate, lim.steer_accel, lim.steer_jerk),
            (lim.drive_speed, lim.drive_accel, lim.drive_jerk),
        )
        self._vmax = [lim.steer_rate] * w + [lim.drive_speed] * w
        self._amax = [lim.steer_accel] * w + [lim.drive_accel] * w
        self._jmax = [lim.steer_jerk] * w + [lim.drive_jerk] * w
        self._scale = [0.0, 0.0]  # largest steering rate and |speed| asked since reset
        self._limits_set = False
        self._rr = (platform.radii * platform.comp_factors).tolist()
        self._motor_max = lim.drive_speed * _INSIDE
        pos, vel = ruckig.ControlInterface.Position, ruckig.ControlInterface.Velocity
        ifaces = [pos] * w + [vel] * w
        if cfg.synchronize == "none":
            # One instance per DoF, each with "time" (on one DoF that only applies the
            # minimum duration; Synchronization.No would skip it and the DoF arrive early).
            slices = [slice(i, i + 1) for i in range(2 * w)]
            sync = ruckig.Synchronization.Time
        else:
            sync = _SYNC[cfg.synchronize]
            slices = (
                [slice(0, 2 * w)] if cfg.grouping == "joint" else [slice(0, w), slice(w, 2 * w)]
            )
        self._groups = [
            _Group(sl, ifaces[sl], self._vmax[sl], self._amax[sl], self._jmax[sl], self._dt, sync)
            for sl in slices
        ]
        # Hold: every DoF on the velocity interface towards rest, time-synchronised so that the
        # speeds fall together and the ICM is kept while the base stops.
        self._hold = _Group(
            slice(0, 2 * w),
            [vel] * (2 * w),
            self._vmax,
            self._amax,
            self._jmax,
            self._dt,
            ruckig.Synchronization.Time,
        )
        self._ready = False
        self._was_holding = False
        zeros = [0.0] * (2 * w)
        self._p, self._v, self._a = list(zeros), list(zeros), list(zeros)
        # Raw setpoints of the last three periods, oldest first.
        self._raw_steer: list[list[float]] = [[0.0] * w] * 3
        self._raw_speed: list[list[float]] = [[0.0] * w] * 3
        self._ms = np.zeros(STEP_MS_WINDOW)
        self._ms_sum = self._ms_max = 0.0
        self._clipped = 0
        self._reset_stats()

    # ------------------------------------------------------------------ interface
    def __repr__(self) -> str:
        return f"RuckigSmoother(platform={self.platform.name!r}, settings={self.settings_!r})"

    def settings(self) -> dict[str, Any]:
        """The settings, JSON-serialisable (for a run file's ``meta``)."""
        return asdict(self.settings_)

    @property
    def stats(self) -> SmoothingStats:
        """Counters and per-step times since the last ``reset``."""
        return SmoothingStats(
            steps=self._steps,
            replans=self._replans,
            ruckig_errors=self._errors,
            unsynchronized=self._unsync,
            fallbacks=self._fallbacks,
            hold_steps=self._holds,
            last_result=self._last_result,
            last_error=self._last_error,
            passed=self._passed,
            clipped=self._clipped,
            step_ms=self._step_ms_window(),
            step_ms_mean=self._ms_sum / self._steps if self._steps else 0.0,
            step_ms_max=self._ms_max,
        )

    def _step_ms_window(self) -> np.ndarray:
        n, k = self._steps, STEP_MS_WINDOW
        if n <= k:
            return self._ms[:n].copy()
        i = n % k
        return np.concatenate([self._ms[i:], self._ms[:i]])

    def reset(self, state: WheelState) -> None:
        """Start from the measured ``state`` (steering acceleration taken as 0).

        Rates beyond their limits are clipped, and the drive acceleration so that the speed can
        still stop within ``drive_speed``. The raw history is taken as the measured motion.
        """
        w = self._w
        steer = _as_list(state.steer, w, "state.steer")
        rate = _as_list(state.steer_rate, w, "state.steer_rate")
        speed = _as_list(state.speed, w, "state.speed")
        accel = _as_list(state.speed_rate, w, "state.speed_rate")
        if not all(map(math.isfinite, steer + rate + speed + accel)):
            raise ValueError("RuckigSmoother.reset: the wheel state must be finite")
        self._scale = [0.0, 0.0]
        self._limits_set = False
        # The drive's acceleration counts as the speed it adds in one period, so that the
        # reset state is one the working limits can brake from.
        self._grow_limits(
            max(map(abs, rate)),
            max(abs(x) + abs(y) * self._dt for x, y in zip(speed, accel, strict=True)),
        )
        vs, vd = self._vmax[0], self._vmax[w]
        p = list(steer) + [0.0] * w
        v = [_clip(x, vs) for x in rate] + [_clip(x, vd) for x in speed]
        a = [0.0] * w + [
            _consistent_accel(v[w + i], _clip(accel[i], self._amax[w]), vd, self._jmax[w])
            for i in range(w)
        ]
        self._set_state(p, v, a)
        self._out_steer = np.array(steer)
        self._out_rate = np.array(v[:w])
        self._out_speed = np.array(v[w:])
        self._out_accel = np.zeros(w)  # finite differences of the outputs (pass_within)
        self._out_dspeed = np.array(a[w:])
        dt = self._dt
        self._raw_steer = [
            [s - j * r * dt for s, r in zip(steer, v[:w], strict=True)] for j in (2, 1, 0)
        ]
        self._raw_speed = [
            [x - j * y * dt for x, y in zip(v[w:], a[w:], strict=True)] for j in (2, 1, 0)
        ]
        self._ready = True
        self._reset_stats()

    def step(self, setpoint: Setpoint, state: WheelState) -> Setpoint:
        """The smoothed setpoint for this period (the state one ``dt`` after the previous one).

        Parameters
        ----------
        setpoint : Setpoint
            The controller's output: ``steer`` (W,) rad, ``speed`` (W,) m/s.
        state : WheelState
            Measured state (not used; see the module docstring).

        Returns
        -------
        Setpoint
            ``steer`` and ``speed`` smoothed; ``icm`` per ``settings.icm``; ``mode`` and
            ``solve_ms`` of the controller; ``info`` the controller's plus ``"smoothing"``:
            ``{"result", "duration", "replan", "fallback", "hold", "clipped", "ms"}``
            (``duration``: s until the planned trajectory reaches the target; ``clipped``: the
            final clip changed the output, see :attr:`SmoothingStats.clipped`).
        """
        if not self._ready:
            raise RuntimeError("RuckigSmoother.step called before reset")
        t0 = time.perf_counter()
        w = self._w
        steer = _as_list(setpoint.steer, w, "setpoint.steer")
        speed = _as_list(setpoint.speed, w, "setpoint.speed")
        self._steps += 1
        replan = hold = False
        if all(map(math.isfinite, steer)) and all(map(math.isfinite, speed)):
            if self._was_holding:
                # Fresh history: the raw stream's rates across the hold mean nothing.
                self._raw_steer = [steer] * 3
                self._raw_speed = [speed] * 3
                self._was_holding = False
            last = self._raw_steer[2]
            self._grow_limits(
                max(abs(a - b) for a, b in zip(steer, last, strict=True)) / self._dt,
                max(map(abs, speed)),
            )
            if (
                self.settings_.pass_within
                and setpoint.info.get(WITHIN_LIMITS, False)
                and self._within(steer, speed)
            ):
                self._pass(steer, speed)
                result, duration = "passed", 0.0
            else:
                result, duration, replan = self._advance(*self._targets(steer, speed))
                self._no_overshoot(speed)
            rs, rv = self._raw_steer, self._raw_speed
            self._raw_steer = [rs[1], rs[2], steer]
            self._raw_speed = [rv[1], rv[2], speed]
        else:
            hold = True
            self._holds += 1
            self._was_holding = True
            result, duration = self._hold_step()
        self._last_result = result
        clipped = self._clipped
        new_steer, new_speed = self._final_clip(np.array(self._p[:w]), np.array(self._v[w:]))
        clipped = self._clipped > clipped
        icm = np.asarray(setpoint.icm, dtype=float)
        if self.settings_.icm == "estimate":
            icm = _estimate_icm(self.platform, new_steer, new_speed, icm)
        info = dict(setpoint.info)
        ms = (time.perf_counter() - t0) * 1e3
        self._ms[(self._steps - 1) % STEP_MS_WINDOW] = ms
        self._ms_sum += ms
        self._ms_max = max(self._ms_max, ms)
        info["smoothing"] = {
            "result": result,
            "duration": duration,
            "replan": replan,
            "fallback": result == "fallback",
            "hold": hold,
            "clipped": clipped,
            "ms": ms,
        }
        return Setpoint(new_steer, new_speed, icm, setpoint.mode, setpoint.solve_ms, info)

    # ------------------------------------------------------------------ internals
    def _grow_limits(self, rate_scale: float, speed_scale: float) -> None:
        """Raise the working limits to the scale of the setpoints seen (never above the
        platform's): rate ``_SCALE_V`` times the largest steering rate (or speed) asked since
        ``reset``, acceleration ``_SCALE_T/dt`` times that, jerk ``_SCALE_T/dt`` times the
        acceleration.

        Ruckig fails (and our fallback misses by far) when its limits are many orders of
        magnitude beyond the motion it plans in one period: steering rate 1e3, acceleration
        1e6, jerk 1e9 gave 86 errors and 931 m/s wheel speeds for a 0.3 m/s command. The
        working limits stay at least 4× above what any stream within the platform's limits
        needs, so they change nothing where those bind; they only grow, so Ruckig's state
        stays within them.
        """
        grown = False
        for k, x in enumerate((rate_scale, speed_scale)):
            if math.isfinite(x) and x > self._scale[k]:
                self._scale[k] = x
                grown = True
        if not grown and self._limits_set:
            return
        self._limits_set = True
        w, dt = self._w, self._dt
        eff = []
        for (vl, al, jl), x in zip(self._limits, self._scale, strict=True):
            v = min(vl, max(_SCALE_V * x, _SCALE_FLOOR))
            a = min(al, _SCALE_T * v / dt)
            j = min(jl, _SCALE_T * a / dt)
            eff.append((v, a, j))
        (vs, as_, js), (vd, ad, jd) = eff
        self._vmax = [vs] * w + [vd] * w
        self._amax = [as_] * w + [ad] * w
        self._jmax = [js] * w + [jd] * w
        for g in self._groups:
            sl = g.dofs
            g.set_limits(self._vmax[sl], self._amax[sl], self._jmax[sl])
        self._hold.set_limits(self._vmax, self._amax, self._jmax)

    def _reset_stats(self) -> None:
        self._steps = self._replans = self._errors = 0
        self._unsync = self._fallbacks = self._holds = 0
        self._last_result = ""
        self._last_error = ""
        self._ms_sum = self._ms_max = 0.0
        self._clipped = self._passed = 0
        self._was_holding = False

    def _final_clip(self, steer: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The output through :func:`icmplan.limits.clip_setpoints` from the previous output
        (what the wheel modules, executing it exactly, measure); where that changes it, Ruckig
        continues from the clipped state."""
        w, dt = self._w, self._dt
        prev = WheelState(self._out_steer, self._out_rate, self._out_speed, np.zeros(w))
        cs, cv = clip_setpoints(self.platform, prev, steer, speed, _RTOL)
        if not (np.array_equal(cs, steer) and np.array_equal(cv, speed)):
            self._clipped += 1
            rate = (cs - self._out_steer) / dt
            acc = np.clip((rate - self._out_rate) / dt, -self._amax[0], self._amax[0])
            dacc = (cv - self._out_speed) / dt
            p = cs.tolist() + self._p[w:]
            v = rate.tolist() + cv.tolist()
            a = [
                _consistent_accel(rate[i], float(acc[i]), self._vmax[0], self._jmax[0])
                for i in range(w)
            ] + [
                _consistent_accel(
                    cv[i], _clip(float(dacc[i]), self._amax[w]), self._vmax[w], self._jmax[w]
                )
                for i in range(w)
            ]
            self._set_state(p, v, a)
        rate = (cs - self._out_steer) / dt
        self._out_accel = (rate - self._out_rate) / dt
        self._out_dspeed = (cv - self._out_speed) / dt
        self._out_rate = rate
        self._out_steer, self._out_speed = cs, cv
        return cs.copy(), cv.copy()

    def _no_overshoot(self, speed: list[float]) -> None:
        """Keep each drive between its previous output and the controller's speed, as far
        as its jerk allows. Synchronised with a steering that is out of reach, a drive plan
        lasts longer than a period and, aiming at the target's rate at its end, passes the
        target on the way (hypothesis found 5.2 mm/s for 2.1 mm/s asked)."""
        w, dt = self._w, self._dt
        _, ad, jd = self._limits[1]
        for i in range(w):
            prev, target, v = float(self._out_speed[i]), speed[i], self._v[w + i]
            lo, hi = min(prev, target), max(prev, target)
            if lo <= v <= hi:
                continue
            a0 = float(self._out_dspeed[i])
            j_lo = prev + min(max(a0 - jd * dt, -ad), ad) * dt
            j_hi = prev + min(max(a0 + jd * dt, -ad), ad) * dt
            new = min(max(min(max(v, lo), hi), j_lo), j_hi)
            if new == v:
                continue
            vs, as_, js = self._vmax[w], self._amax[w], self._jmax[w]
            acc = _consistent_accel(new, _clip((new - prev) / dt, as_), vs, js)
            self._v[w + i], self._a[w + i] = _clip(new, vs), acc
        self._set_state(self._p, self._v, self._a)

    def _within(self, steer: list[float], speed: list[float]) -> bool:
        """The setpoint's finite differences from the previous outputs -- steering rate,
        acceleration and jerk, drive acceleration and jerk, exactly as the wheel modules and
        the run file take them -- and its speeds (with the motor bound) within the
        platform's limits."""
        dt, tol = self._dt, 1.0 + _RTOL
        (vs, as_, js), (vd, ad, jd) = self._limits
        s, v = np.asarray(steer), np.asarray(speed)
        rate = (s - self._out_steer) / dt
        acc = (rate - self._out_rate) / dt
        dv = (v - self._out_speed) / dt
        motor = np.abs(v + np.asarray(self._rr) * rate)
        return bool(
            np.all(np.abs(rate) <= vs * tol)
            and np.all(np.abs(acc) <= as_ * tol)
            and np.all(np.abs(acc - self._out_accel) <= js * dt * tol)
            and np.all(np.abs(v) <= vd * tol)
            and np.all(motor <= vd * tol)
            and np.all(np.abs(dv) <= ad * tol)
            and np.all(np.abs(dv - self._out_dspeed) <= jd * dt * tol)
        )

    def _pass(self, steer: list[float], speed: list[float]) -> None:
        """Ruckig's state at a setpoint passed on: the angle, and the rate and acceleration at
        this sample of the parabola through the last three outputs (for the speeds: the line
        through the last two), so that a plan from here continues a trajectory with
        continuous acceleration through the samples and its finite differences keep to the
        limits."""
        w, dt = self._w, self._dt
        self._passed += 1
        rate = (np.asarray(steer) - self._out_steer) / dt
        acc = (rate - self._out_rate) / dt
        dv = (np.asarray(speed) - self._out_speed) / dt
        vs, as_, js = self._vmax[0], self._amax[0], self._jmax[0]
        vd, ad, jd = self._vmax[w], self._amax[w], self._jmax[w]
        vel = [_clip(float(r + 0.5 * dt * a), vs) for r, a in zip(rate, acc, strict=True)]
        vel += [_clip(x, vd) for x in speed]
        accel = [_consistent_accel(vel[i], _clip(float(acc[i]), as_), vs, js) for i in range(w)]
        accel += [_consistent_accel(vel[w + i], _clip(float(dv[i]), ad), vd, jd) for i in range(w)]
        self._set_state(list(steer) + self._p[w:], vel, accel)

    def _set_state(self, p: list[float], v: list[float], a: list[float]) -> None:
        self._p, self._v, self._a = p, v, a
        for g in self._groups:
            sl = g.dofs
            g.set_current(p[sl], v[sl], a[sl])

    def _targets(
        self, steer: list[float], speed: list[float]
    ) -> tuple[list[float], list[float], list[float]]:
        """Target position, velocity and acceleration of every DoF for the one-period plan."""
        w, dt = self._w, self._dt
        vs, as_, js = self._vmax[0], self._amax[0], self._jmax[0]
        vd, ad, jd = self._vmax[w], self._amax[w], self._jmax[w]
        sm3, sm2, s1 = self._raw_steer
        vm3, vm2, v1 = self._raw_speed
        cubic = self.settings_.estimate == "cubic"
        vs_in, as_in, vd_in, ad_in = vs * _INSIDE, as_ * _INSIDE, vd * _INSIDE, ad * _INSIDE
        tol = 1.0 + _RTOL
        vstep, astep, jstep = vs * dt * tol, as_ * dt * dt * tol, js * dt**3 * tol
        dvstep, djstep = ad * dt * tol, jd * dt * dt * tol
        idt, idt2 = 1.0 / dt, 1.0 / (dt * dt)
        p_t = list(steer) + [0.0] * w
        v_t = [0.0] * (2 * w)
        a_t = [0.0] * (2 * w)
        for i in range(w):
            # Differences of the raw angles, newest first: d2 = s_k − s_{k−1}, ...
            d2 = steer[i] - s1[i]
            d1 = s1[i] - sm2[i]
            d0 = sm2[i] - sm3[i]
            ok = -vstep <= d2 <= vstep and -vstep <= d1 <= vstep and -astep <= d2 - d1 <= astep
            if ok and cubic:
                ok = (
                    -vstep <= d0 <= vstep
                    and -astep <= d1 - d0 <= astep
                    and -jstep <= d2 - 2.0 * d1 + d0 <= jstep
                )
            if not ok:
                # Faster than the limits. A step is not a rate (aiming to pass the new angle
                # at full rate would overshoot it, and under synchronisation a DoF that has
                # to wait would back up for a run-up): take only the rate the raw stream has
                # kept over the last two periods, 0 after a single step.
                rate = (d2 if abs(d2) < abs(d1) else d1) * idt if d1 * d2 > 0.0 else 0.0
                acc = 0.0
            elif cubic:  # derivatives at s_k of the cubic through the last four samples
                rate = (11.0 * d2 - 7.0 * d1 + 2.0 * d0) * idt / 6.0
                acc = (2.0 * d2 - 3.0 * d1 + d0) * idt2
            else:  # of the quadratic through the last three
                rate = (3.0 * d2 - d1) * 0.5 * idt
                acc = (d2 - d1) * idt2
            rate = vs_in if rate > vs_in else (-vs_in if rate < -vs_in else rate)
            room = vs - (rate if rate >= 0.0 else -rate)
            lim = math.sqrt(2.0 * js * room) * _INSIDE if room > 0.0 else 0.0
            lim = as_in if lim > as_in else lim
            v_t[i] = rate
            a_t[i] = lim if acc > lim else (-lim if acc < -lim else acc)
        for i in range(w):
            e2 = speed[i] - v1[i]
            e1 = v1[i] - vm2[i]
            e0 = vm2[i] - vm3[i]
            ok = (
                -dvstep <= e2 <= dvstep and -dvstep <= e1 <= dvstep and -djstep <= e2 - e1 <= djstep
            )
            if ok and cubic:
                ok = -dvstep <= e0 <= dvstep and -djstep <= e1 - e0 <= djstep
            if not ok:  # as for the steering: only a rate of change that has lasted
                acc = (e2 if abs(e2) < abs(e1) else e1) * idt if e1 * e2 > 0.0 else 0.0
            elif cubic:
                acc = (11.0 * e2 - 7.0 * e1 + 2.0 * e0) * idt / 6.0
            else:
                acc = (3.0 * e2 - e1) * 0.5 * idt
            vel = speed[i]
            vel = vd_in if vel > vd_in else (-vd_in if vel < -vd_in else vel)
            rr = self._rr[i]
            if rr != 0.0:
                # The drive motor's bound with its compensation (SPEC §2), which Ruckig does
                # not know: at the steering rate now and at the target's, so the final clip
                # rarely has to act.
                motor = self._motor_max
                hi = min(motor - rr * self._v[i], motor - rr * v_t[i])
                lo = max(-motor - rr * self._v[i], -motor - rr * v_t[i])
                if lo <= hi:
                    vel = hi if vel > hi else (lo if vel < lo else vel)
            room = vd - (vel if vel >= 0.0 else -vel)
            lim = math.sqrt(2.0 * jd * room) * _INSIDE if room > 0.0 else 0.0
            lim = ad_in if lim > ad_in else lim
            v_t[w + i] = vel
            a_t[w + i] = lim if acc > lim else (-lim if acc < -lim else acc)
        return p_t, v_t, a_t

    def _plan_all(
        self,
        p: list[float],
        v: list[float],
        a: list[float],
        horizon: float,
        sync: ruckig.Synchronization | None = None,
    ) -> tuple[str, float, _State]:
        """Plan every group from the current state.

        Returns (result, longest duration, state one period ahead); raises _RuckigFailure if
        any group fails. ``sync`` overrides the groups' synchronisation (the retry); its
        output is then checked on every DoF.
        """
        strict = sync is not None
        if len(self._groups) == 1:
            g = self._groups[0]
            result, duration = g.plan(p, v, a, horizon, sync)
            return result, duration, g.new_state(strict)
        result, duration = "", 0.0
        np_, nv, na = list(self._p), list(self._v), list(self._a)
        for g in self._groups:
            sl = g.dofs
            result, dur = g.plan(p[sl], v[sl], a[sl], horizon, sync)
            duration = max(duration, dur)
            np_[sl], nv[sl], na[sl] = g.new_state(strict)
        return result, duration, (np_, nv, na)

    def _cost(self, new: _State, p_t: list[float], v_t: list[float]) -> float:
        """Distance of a planned state from the raw setpoint, in periods at full rate/accel."""
        w = self._w
        p, v, _ = new
        cs = 1.0 / (self._vmax[0] * self._dt)
        cd = 1.0 / (self._amax[w] * self._dt)
        c = 0.0
        for i in range(w):
            e = (p[i] - p_t[i]) * cs
            f = (v[w + i] - v_t[w + i]) * cd
            c += e * e + f * f
        return c

    def _advance(
        self, p_t: list[float], v_t: list[float], a_t: list[float]
    ) -> tuple[str, float, bool]:
        """One period towards the target; returns (result, duration, replan)."""
        dt = self._dt
        try:
            result, duration, new = self._plan_all(p_t, v_t, a_t, dt)
            replan = False
            if duration > dt * (1.0 + 1e-6) and self.settings_.rest_plan:
                # Out of reach: also try the raw angles at rest, keep the nearer next state.
                w = self._w
                rest_v = [0.0] * w + v_t[w:]
                r2, d2, new2 = self._plan_all(p_t, rest_v, [0.0] * (2 * w), dt)
                if self._cost(new2, p_t, v_t) < self._cost(new, p_t, v_t):
                    result, duration, new, replan = r2, d2, new2, True
                    self._replans += 1
            self._set_state(*new)
            return result, duration, replan
        except _RuckigFailure as exc:
            self._errors += 1
            self._last_error = str(exc)
        # Retry unsynchronised: each DoF on its own is Ruckig's most robust case.
        try:
            result, duration, new = self._plan_all(p_t, v_t, a_t, dt, ruckig.Synchronization.No)
            self._set_state(*new)
            self._unsync += 1
            return result, duration, False
        except _RuckigFailure as exc:
            self._errors += 1
            self._last_error = str(exc)
        self._fallback(p_t, v_t, position=True)
        return "fallback", dt, False

    def _hold_step(self) -> tuple[str, float]:
        """One period of decelerating every DoF to rest (non-finite setpoint)."""
        g = self._hold
        n = 2 * self._w
        g.set_current(self._p, self._v, self._a)
        try:
            result, duration = g.plan([0.0] * n, [0.0] * n, [0.0] * n, self._dt)
            self._set_state(*g.new_state())
            return result, duration
        except _RuckigFailure as exc:
            self._errors += 1
            self._last_error = str(exc)
        self._fallback([0.0] * n, [0.0] * n, position=False)
        return "fallback", self._dt

    def _fallback(self, p_t: list[float], v_t: list[float], *, position: bool) -> None:
        w = self._w
        is_pos = np.zeros(2 * w, dtype=bool)
        is_pos[:w] = position
        p, v, a = jerk_limited_step(
            np.array(self._p),
            np.array(self._v),
            np.array(self._a),
            np.array(p_t),
            np.array(v_t),
            is_pos,
            np.array(self._vmax),
            np.array(self._amax),
            np.array(self._jmax),
            self._dt,
        )
        self._fallbacks += 1
        self._set_state(p.tolist(), v.tolist(), a.tolist())


def _as_list(x: Any, w: int, what: str) -> list[float]:
    a = np.asarray(x, dtype=float)
    if a.shape != (w,):
        raise ValueError(f"{what} must have shape ({w},), got {a.shape}")
    return a.tolist()


def _estimate_icm(
    platform: Platform, steer: np.ndarray, speed: np.ndarray, like: np.ndarray
) -> np.ndarray:
    """ICM of the smoothed wheels, with the sign of rho of the controller's ICM ``like``."""
    twist, _ = estimate_twist(platform, steer, speed)
    icm = np.asarray(twist_to_icm(twist, platform.d_max), dtype=float)
    if like.shape == (3,) and bool(np.all(np.isfinite(like))) and like[0] < 0.0:
        icm = flip_icm(icm)  # the same twist with the controller's sign of rho
    return icm


# --------------------------------------------------------------------------- own fallback
def jerk_limited_step(
    p: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    target_p: np.ndarray,
    target_v: np.ndarray,
    position: np.ndarray,
    vmax: np.ndarray,
    amax: np.ndarray,
    jmax: np.ndarray,
    dt: float,
    n_candidates: int = 41,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One period of bounded jerk per DoF towards a target, within velocity/accel/jerk limits.

    The fallback when Ruckig fails. Each DoF picks the constant jerk, among ``n_candidates``
    values in ``[−jmax, jmax]``, closest to a braking-aware wish (position DoFs approach
    ``target_p`` at the largest speed from which they can still stop, plus ``target_v``;
    velocity DoFs approach ``target_v``) such that after the period ``|a| ≤ amax`` and the
    velocity reached when braking the acceleration to zero at ``jmax`` stays within ``vmax``,
    and ``|v| ≤ vmax`` within the period. Where none qualifies, it brakes the acceleration to
    zero at full jerk and holds it: from a state that satisfies the conditions (a *safe*
    state) that always stays within the limits, so safe states stay safe; from an unsafe one
    the least-violating candidate is taken. Never NaN for finite input; a non-finite target is
    treated as "stop" (target velocity 0, no position).

    Parameters
    ----------
    p, v, a : ndarray, shape (n,)
        Current position, velocity, acceleration per DoF.
    target_p, target_v : ndarray, shape (n,)
        Target position (used where ``position``) and velocity.
    position : ndarray of bool, shape (n,)
        True for DoFs that track ``target_p`` (steering); False for velocity DoFs (drive).
    vmax, amax, jmax : ndarray, shape (n,)
        Limits (> 0).
    dt : float
        Period, s.

    Returns
    -------
    (p, v, a) : ndarrays, shape (n,), the state one period later.
    """
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    a = np.asarray(a, dtype=float)
    ok_t = np.isfinite(target_p) & np.isfinite(target_v)
    tp = np.where(ok_t, target_p, p)
    tv = np.where(ok_t, np.clip(target_v, -vmax, vmax), 0.0)
    pos = np.asarray(position, dtype=bool) & ok_t

    # Wished velocity: for position DoFs the target's velocity plus an approach speed from
    # which a stop within the error is possible with margin: at amax/2 where the acceleration
    # limit binds (v = sqrt(amax·|e|)), on a jerk ramp where the jerk binds (a stop from v
    # on a triangular acceleration profile needs v^1.5/sqrt(jmax), so v = (jmax·e²)^(1/3),
    # halved), and linear near the target so that it does not chatter.
    e = tp - p
    ae = np.abs(e)
    approach = np.minimum.reduce(
        [np.sqrt(amax * ae), 0.5 * np.cbrt(jmax * ae * ae), ae / (4.0 * dt)]
    )
    v_wish = np.where(pos, np.clip(tv + np.sign(e) * approach, -vmax, vmax), tv)
    # Braking-aware acceleration wish towards v_wish, then the jerk that gets there.
    v_brake = v + a * np.abs(a) / (2.0 * jmax)
    ev = v_wish - v_brake
    a_wish = np.sign(ev) * np.minimum(amax, np.sqrt(2.0 * jmax * np.abs(ev)))
    j_wish = np.clip((a_wish - a) / dt, -jmax, jmax)

    frac = np.linspace(-1.0, 1.0, n_candidates)
    j = np.concatenate([j_wish[:, None], jmax[:, None] * frac[None, :]], axis=1)  # (n, m)
    a0, v0, p0 = a[:, None], v[:, None], p[:, None]
    vm, am, jm = vmax[:, None], amax[:, None], jmax[:, None]
    a1 = a0 + j * dt
    v1 = v0 + a0 * dt + 0.5 * j * dt * dt
    p1 = p0 + v0 * dt + 0.5 * a0 * dt * dt + j * dt**3 / 6.0
    # Velocity extremum inside the period, where the acceleration crosses zero.
    with np.errstate(divide="ignore", invalid="ignore"):
        tz = np.where(j != 0.0, -a0 / j, -1.0)
    inside = (tz > 0.0) & (tz < dt)
    v_ext = np.where(inside, v0 + a0 * tz + 0.5 * j * tz * tz, v1)
    excess = np.maximum.reduce(
        [
            np.abs(a1) - am,
            v1 + np.maximum(a1, 0.0) ** 2 / (2.0 * jm) - vm,
            -vm - (v1 - np.minimum(a1, 0.0) ** 2 / (2.0 * jm)),
            np.abs(v_ext) - vm,
            np.abs(v1) - vm,
        ]
    )
    tol = 1e-12 * (vm + am)
    feasible = excess <= tol
    dist = np.abs(j - j_wish[:, None])
    score = np.where(feasible, dist, np.inf)
    best = np.argmin(score, axis=1)
    none_ok = ~np.any(feasible, axis=1)
    best = np.where(none_ok, np.argmin(excess, axis=1), best)
    rows = np.arange(len(p))
    p_out, v_out, a_out = p1[rows, best], v1[rows, best], a1[rows, best]

    # Where no constant jerk qualifies (full braking for a whole period would overshoot the
    # acceleration bound the other way), brake the acceleration to zero at full jerk and hold
    # it there: the velocity then ends at v + a·|a|/(2·jmax), within vmax from a safe state.
    jb = -np.sign(a) * jmax
    tau = np.minimum(np.abs(a) / jmax, dt)
    rest = dt - tau
    a_b = a + jb * tau
    v_b = v + a * tau + 0.5 * jb * tau * tau
    p_b = p + v * tau + 0.5 * a * tau * tau + jb * tau**3 / 6.0
    p_b, v_b, a_b = p_b + v_b * rest + 0.5 * a_b * rest * rest, v_b + a_b * rest, a_b
    brake_ok = (np.abs(v_b) <= vmax * (1 + 1e-12)) & (np.abs(a_b) <= amax * (1 + 1e-12))
    use_brake = none_ok & brake_ok
    return (
        np.where(use_brake, p_b, p_out),
        np.where(use_brake, v_b, v_out),
        np.where(use_brake, a_b, a_out),
    )
