"""The optimal-control problem shared by the MPC and the offline planner.

One problem, described by a frozen :class:`OCPSpec` and built once into an :class:`OCP` (a
CasADi ``nlpsol`` Function), then solved many times with new parameters and a warm start.

Formulation
-----------
The grid is the output grid of the wheel modules (``dt`` = control period). Node ``k`` =
0..N−1 is the setpoint sent at step k; node −1 is the measured state (the previous setpoint).
Per node the decision variables are

* the spherical ICM as a **signed magnitude and a unit direction**: ``t*_k = rho_k·u_k`` with
  ``|u_k| = 1`` (``u`` is the direction of the scaled twist on the unit sphere, ``rho`` may be
  negative). The direction is defined at standstill (rho = 0), at pure rotation (where phi is
  not) and across phi's wrap-around; reversing is ``rho`` passing through zero with ``u`` and
  the wheels fixed. (``parametrisation="spherical"`` uses ``(phi, theta)`` for ``u`` instead:
  kept for comparison, see ``notes/ocp.md``.)
* per wheel the steering angle ``s_k`` (continuous, not wrapped), its rate ``r_k`` and the
  contact-point speed ``v_k``, as a discrete double integrator (steering) and integrator
  (speed) driven by normalised accelerations: ``r_k = r_{k−1} + dt·a_max·α_k``,
  ``s_k = s_{k−1} + dt·r_k``, ``v_k = v_{k−1} + dt·b_max·β_k``. So the rates and
  accelerations are exactly the finite differences the modules see on the output grid, and their
  bounds are simple bounds: ``|α|, |β| ≤ 1``, ``|r| ≤ rate limit``, ``|v| ≤ speed limit``.

Wheel coupling, for each wheel i with axis velocity ``(a_i, b_i)`` of the *direction* twist
(``kinematics.axis_velocities`` of ``u``):

* parallel: ``a_i sin s_i − b_i cos s_i = 0`` — the rolling direction is parallel to the axis
  velocity. Smooth, blind to the two branches (s and s + pi), independent of rho (so it is
  regular at standstill), and harmless where the ICM crosses the steering axis (a = b = 0: the
  angle is free there and its rate is still bounded);
* speed: ``v_i = rho·(a_i cos s_i + b_i sin s_i + omega_u·d_i)``, the contact-point speed of
  :func:`icmplan.kinematics.wheel_setpoints` at the chosen branch.

For IPOPT both equalities carry exact-L1 slacks (``OCPSpec.slip_penalty``), fixed at zero
unless a solve asks for ``soft=True``: from wheels that agree on no ICM (after a fallback step
clipped wheel by wheel) the steering-acceleration limit cannot coordinate them within one
step, and the hard problem is infeasible.

Inequalities per wheel and node: drive-motor limit with the compensation term (SPEC §2),
``|v + R·(d/R − kappa)·r| ≤ drive_speed``; optionally the lateral (centripetal) acceleration
``|v·r| ≤ lateral_accel``; and the platform's command limits on ``t*``.

Cost: the tracking error of the scaled twist ``‖rho·u − t*_cmd‖²`` relative to the command,
plus small penalties on the normalised steering and drive accelerations and on the lateral
acceleration ``v·r`` (without it the optimiser steers a moving wheel to shed speed faster than
the drive may brake, e.g. swings the wheels by pi to reverse).

Variables are ordered stage by stage (``u_0, x_1, u_1, …, x_N``) and the constraints as
"dynamics, then path constraints" per stage, so structure-exploiting solvers (fatrop) see the
OCP structure; IPOPT does not care. Solvers: IPOPT (the default and the reference), fatrop,
and CasADi's ``sqpmethod`` with a Gauss-Newton Hessian and HPIPM on the stage structure,
iterated to convergence or, with ``OCPSpec(rti=True)``, one step per solve (real-time
iteration; the fastest option). Every solve goes through ``Function.buffer`` (no numpy/DM
conversion per call).

For the planner: build an :class:`OCPSpec` with ``horizon`` = the number of steps of the whole
scenario, pass the known command profile to :meth:`OCP.solve` and optionally a terminal
condition (``terminal="rest"``: wheels stopped, speeds zero at the end).

The package: :mod:`~icmplan.ocp.spec` (what the problem is: :class:`OCPSpec`, :class:`Weights`,
the solver option defaults), :mod:`~icmplan.ocp.layout` (where everything sits in the NLP:
:class:`OCPLayout`, :class:`NLP`; what a solve returns: :class:`OCPResult`, :class:`Guess`,
:class:`SolveStatus`), :mod:`~icmplan.ocp.build` (the symbolic NLP and its ``nlpsol``) and
:mod:`~icmplan.ocp.problem` (:class:`OCP`: build once, guess, shift, solve). Import from
``icmplan.ocp``.
"""

from icmplan.ocp.build import SOLVE_LOCK
from icmplan.ocp.layout import NLP, Guess, OCPLayout, OCPResult, SolveStatus
from icmplan.ocp.problem import OCP, ShiftTail
from icmplan.ocp.spec import FATROP_DEFAULTS as FATROP_DEFAULTS
from icmplan.ocp.spec import HPIPM_DEFAULTS as HPIPM_DEFAULTS
from icmplan.ocp.spec import IPOPT_DEFAULTS as IPOPT_DEFAULTS
from icmplan.ocp.spec import RTI_DEFAULTS as RTI_DEFAULTS
from icmplan.ocp.spec import RTI_TOL as RTI_TOL
from icmplan.ocp.spec import SQP_DEFAULTS as SQP_DEFAULTS
from icmplan.ocp.spec import (
    OCPSpec,
    Parametrisation,
    Solver,
    Terminal,
    Weights,
    check_options_taken,
    ipopt_receding,
)

__all__ = [
    "NLP",
    "OCP",
    "SOLVE_LOCK",
    "Guess",
    "OCPLayout",
    "OCPResult",
    "OCPSpec",
    "Parametrisation",
    "ShiftTail",
    "SolveStatus",
    "Solver",
    "Terminal",
    "Weights",
    "check_options_taken",
    "ipopt_receding",
]
