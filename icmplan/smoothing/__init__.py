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
planned; such a setpoint that misses a limit by a little is clipped to the limits exactly,
jerk included (:func:`icmplan.limits.clip_setpoints` from the previous outputs), not handed to
Ruckig, whose continuous-time restart from a passed stream broke the jerk bound. Streams of
controllers that do not plan from the wheels (the baselines) always go through Ruckig: passed
on whenever they happen to fit, they snapped to the raw stream in one step and chattered.

Modules
-------
:mod:`~icmplan.smoothing.settings` (settings, statistics, shared constants),
:mod:`~icmplan.smoothing.group` (one Ruckig instance over a slice of the DoFs),
:mod:`~icmplan.smoothing.fallback` (braking-aware helpers, :func:`jerk_limited_step`),
:mod:`~icmplan.smoothing.smoother` (:class:`RuckigSmoother`); import from this package.
"""

from icmplan.smoothing.fallback import jerk_limited_step
from icmplan.smoothing.settings import (
    STEP_MS_WINDOW,
    Estimate,
    Grouping,
    IcmSource,
    SmoothingSettings,
    SmoothingStats,
    Synchronize,
)
from icmplan.smoothing.smoother import RuckigSmoother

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
