"""Building the NLP of an :class:`~icmplan.ocp.OCPSpec` (CasADi SX, stage by stage, in the
order of the formulation in :mod:`icmplan.ocp`) and the ``nlpsol`` that solves it."""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from icmplan.kinematics import axis_velocities, unscaled_twist
from icmplan.ocp.layout import NLP, StageDims, make_layout
from icmplan.ocp.spec import (
    FATROP_DEFAULTS,
    HPIPM_DEFAULTS,
    IPOPT_DEFAULTS,
    RTI_DEFAULTS,
    SQP_DEFAULTS,
    OCPSpec,
)

__all__ = ["SOLVE_LOCK", "Symbolic", "build_nlp", "make_solver", "solver_options"]

#: Held around every call of a built solver in this process (the MPC's, the planner's): one
#: solve at a time. IPOPT's linear solver MUMPS is not thread-safe (coin-or/Ipopt#733), and an
#: MPC's solve thread may still run a late solve when the next controller starts solving, e.g.
#: a check running controllers one after another (one such run died with "double free or
#: corruption"; notes/mpc.md, thirteenth session). A controller's own solves never overlap
#: (its solve thread runs one at a time), so it waits only for another one's late solve.
SOLVE_LOCK = threading.Lock()


@dataclass(frozen=True, eq=False)
class Symbolic:
    """The symbolic NLP of an :class:`~icmplan.ocp.OCPSpec` and what its solvers need beyond it.

    Attributes
    ----------
    nlp : NLP
    equality : tuple of bool
        Per row of ``g``: an equality (fatrop's structure).
    residuals : tuple of casadi.SX
        The cost as a sum of squares (the Gauss-Newton Hessian of sqpmethod).
    """

    nlp: NLP
    equality: tuple[bool, ...]
    residuals: tuple[Any, ...]


def _direction(parametrisation: str, d: Any) -> Any:
    if parametrisation == "unit":
        return d
    phi, theta = d[0], d[1]
    return ca.vertcat(ca.cos(theta) * ca.cos(phi), ca.cos(theta) * ca.sin(phi), ca.sin(theta))


def build_nlp(spec: OCPSpec, dims: StageDims) -> Symbolic:
    """The NLP of ``spec``: variables, rows, bounds and cost, stage by stage.

    One pass over the stages writes each stage's variables, its dynamics rows, its path rows
    and its cost terms together, in the order the structure-exploiting solvers are given
    (:class:`~icmplan.ocp.OCPLayout`); split into functions, that order would be spread over
    several of them, so this function is longer than most.
    """
    p = spec.platform
    lim = p.limits
    w, n, dt = dims.n_wheels, dims.horizon, spec.step
    wts = spec.weights
    dmax = p.d_max
    rr = p.radii * p.comp_factors  # m per steering rad: contact-point equivalent of comp
    offs = p.offsets

    x0 = ca.SX.sym("x0", 3 * w)  # measured steer, rate, speed
    acc0 = ca.SX.sym("acc0", 2 * w)  # measured steering and drive accelerations
    cmd = ca.SX.sym("cmd", 3, n)  # scaled command twist per node
    nrm = ca.SX.sym("nrm", n)  # tracking normaliser per node, 1/(m/s)²
    params = ca.vertcat(x0, acc0, ca.vec(cmd), nrm)

    xs: list[Any] = []
    lbx: list[float] = []
    ubx: list[float] = []
    gs: list[Any] = []
    lbg: list[float] = []
    ubg: list[float] = []
    eq: list[bool] = []
    cost: Any = 0
    resid: list[Any] = []
    ng_stage: list[int] = []

    big = 1e3
    # The direction's components are bounded by |u| = 1 (unit) alone: bounds of ±1.5 had a
    # barrier whose minimum on the sphere is the diagonal, and at rho = 0 (where nothing else
    # fixes u) the solves pulled the ICM, and the wheels with it, toward it (notes/mpc.md).
    dir_lb = [-big] * dims.nd
    dir_ub = [big] * dims.nd
    rho_max = 2.0 * math.sqrt(
        (lim.max_translation or lim.drive_speed * 2) ** 2 + ((lim.max_rotation or 1e3) * dmax) ** 2
    )

    def add_g(expr: Any, lo: Any, hi: Any, is_eq: bool) -> int:
        m = expr.numel()
        gs.append(expr)
        lbg.extend(np.broadcast_to(lo, (m,)).tolist())
        ubg.extend(np.broadcast_to(hi, (m,)).tolist())
        eq.extend([is_eq] * m)
        return m

    xk = ca.vertcat(x0, acc0) if dims.acc_states else x0
    acc_prev: tuple[Any, Any] = (acc0[:w], acc0[w:])
    for k in range(n):
        alpha = ca.SX.sym(f"alpha_{k}", w)
        beta = ca.SX.sym(f"beta_{k}", w)
        rho = ca.SX.sym(f"rho_{k}")
        dvar = ca.SX.sym(f"dir_{k}", dims.nd)
        sig = ca.SX.sym(f"slack_{k}", dims.n_slack)
        uk = ca.vertcat(alpha, beta, rho, dvar, sig)
        xs.append(uk)
        lbx += [-1.0] * (2 * w) + [-rho_max] + dir_lb + [0.0] * dims.n_slack
        ubx += [1.0] * (2 * w) + [rho_max] + dir_ub + [0.0] * dims.n_slack
        soft_par: Any = 0.0
        soft_spd: Any = 0.0
        if dims.n_slack:  # violation = slack+ − slack−, both ≥ 0, penalised (exact L1)
            assert spec.slip_penalty is not None
            soft_par = sig[:w] - sig[w : 2 * w]
            soft_spd = sig[2 * w : 3 * w] - sig[3 * w :]
            cost = cost + spec.slip_penalty * ca.sum1(sig)

        s_prev, r_prev, v_prev = xk[:w], xk[w : 2 * w], xk[2 * w : 3 * w]
        r_k = r_prev + dt * lim.steer_accel * alpha
        s_k = s_prev + dt * r_k
        v_k = v_prev + dt * lim.drive_accel * beta
        xnext = ca.SX.sym(f"x_{k + 1}", dims.nx)
        # dynamics (gap-closing) first, then the path constraints of this stage
        m = 0
        acc_s, acc_v = lim.steer_accel * alpha, lim.drive_accel * beta
        js = spec.jerk_scale * lim.steer_jerk * dt
        jv = spec.jerk_scale * lim.drive_jerk * dt
        if dims.acc_states:
            add_g(xnext - ca.vertcat(s_k, r_k, v_k, acc_s, acc_v), 0.0, 0.0, True)
            # Jerk: the change of acceleration from the previous node (the measured one
            # for node 0) within jerk·dt, a linear row on this stage's (x_k, u_k).
            m += add_g(acc_s - xk[3 * w : 4 * w], -js, js, False)
            m += add_g(acc_v - xk[4 * w :], -jv, jv, False)
        else:
            add_g(xnext - ca.vertcat(s_k, r_k, v_k), 0.0, 0.0, True)
            if spec.jerk:  # IPOPT: rows on consecutive controls (no stage structure)
                # normalised like alpha and beta (rows of order 1 for IPOPT's scaling)
                na, nb = 1.0 / lim.steer_accel, 1.0 / lim.drive_accel
                m += add_g(na * (acc_s - acc_prev[0]), -js * na, js * na, False)
                m += add_g(nb * (acc_v - acc_prev[1]), -jv * nb, jv * nb, False)
        acc_prev = (acc_s, acc_v)
        u = _direction(spec.parametrisation, dvar)
        tw_dir = unscaled_twist(u, dmax)  # (vx, vy, omega) of the unit direction
        ax, ay = axis_velocities(p, tw_dir)
        m += add_g(ax * ca.sin(s_k) - ay * ca.cos(s_k) - soft_par, 0.0, 0.0, True)
        speed = rho * (ax * ca.cos(s_k) + ay * ca.sin(s_k) + tw_dir[2] * ca.DM(offs))
        m += add_g(v_k - speed - soft_spd, 0.0, 0.0, True)
        if dims.nd == 3:
            m += add_g(ca.sumsqr(dvar), 1.0, 1.0, True)
        m += add_g(v_k + ca.DM(rr) * r_k, -lim.drive_speed, lim.drive_speed, False)
        if spec.lateral_accel is not None:
            m += add_g(v_k * r_k, -spec.lateral_accel, spec.lateral_accel, False)
        if lim.max_translation is not None:
            m += add_g(
                rho * rho * (u[0] * u[0] + u[1] * u[1]), -ca.inf, lim.max_translation**2, False
            )
        if lim.max_rotation is not None:
            m += add_g(rho * u[2], -lim.max_rotation * dmax, lim.max_rotation * dmax, False)
        ng_stage.append(m)

        tstar = rho * u
        err = tstar - cmd[:, k]
        w_track = wts.track * (wts.track_first if k == 0 else 1.0)
        cost += w_track * ca.sumsqr(err) * nrm[k]
        cost += wts.steer_accel * ca.sumsqr(alpha) + wts.drive_accel * ca.sumsqr(beta)
        cost += wts.lateral * ca.sumsqr(v_k * r_k) / lim.drive_accel**2
        cost += wts.steer_rate * ca.sumsqr(r_k) / lim.steer_rate**2
        # The same cost as a sum of squares (Gauss-Newton Hessian of the fast option).
        resid.append(math.sqrt(w_track) * ca.sqrt(nrm[k]) * err)
        resid.append(math.sqrt(wts.steer_accel) * alpha)
        resid.append(math.sqrt(wts.drive_accel) * beta)
        resid.append(math.sqrt(wts.lateral) / lim.drive_accel * v_k * r_k)
        resid.append(math.sqrt(wts.steer_rate) / lim.steer_rate * r_k)

        xs.append(xnext)
        sb = 1e4  # steering angle itself is unbounded (continuous); keep finite for fatrop
        lbx += [-sb] * w + [-lim.steer_rate] * w + [-lim.drive_speed] * w
        ubx += [sb] * w + [lim.steer_rate] * w + [lim.drive_speed] * w
        if dims.acc_states:
            lbx += [-lim.steer_accel] * w + [-lim.drive_accel] * w
            ubx += [lim.steer_accel] * w + [lim.drive_accel] * w
        xk = xnext

    m = 0
    if spec.terminal in ("steer_stop", "rest"):
        m += add_g(xk[w : 2 * w], 0.0, 0.0, True)
    if spec.terminal == "rest":
        m += add_g(xk[2 * w : 3 * w], 0.0, 0.0, True)
    ng_stage.append(m)

    x = ca.vertcat(*xs)
    g = ca.vertcat(*gs) if gs else ca.SX(0, 1)
    layout = make_layout(dims, lbx, ubx, lbg, ubg, ng_stage, params.numel())
    return Symbolic(NLP(x, params, cost, g, layout), tuple(eq), tuple(resid))


def solver_options(spec: OCPSpec, dims: StageDims, sym: Symbolic) -> dict[str, Any]:
    """The ``nlpsol`` options of ``spec``'s solver over the defaults of :mod:`icmplan.ocp.spec`
    (with the stage structure for fatrop and HPIPM, the Gauss-Newton Hessian for sqpmethod)."""
    nlp = sym.nlp
    x, params, g = nlp.x, nlp.p, nlp.g
    n, ng_stage = dims.horizon, list(nlp.layout.ng_stage)
    eq, resid = list(sym.equality), sym.residuals
    opts: dict[str, Any] = {"expand": True, "print_time": False, "error_on_fail": False}
    if spec.solver == "ipopt":
        opts["ipopt"] = {**IPOPT_DEFAULTS, **spec.options}
    elif spec.solver == "fatrop":
        nxs = [0] + [dims.nx] * n
        nus = [dims.nu] * n + [0]
        opts.update(
            {
                "structure_detection": "manual",
                "N": n,
                "nx": nxs,
                "nu": nus,
                "ng": ng_stage,
                "equality": eq,
                "fatrop": {**FATROP_DEFAULTS, **spec.options},
            }
        )
    else:
        sqp = {**SQP_DEFAULTS, **(RTI_DEFAULTS if spec.rti else {}), **spec.options}
        qpo: dict[str, Any] = {"error_on_fail": False}
        if sqp["qpsol"] == "hpipm":
            # The stage layout of the module docstring is HPIPM's: [x0 u0 x1 u1 ...] with
            # x0 empty (the measured state is a parameter), rows [gap0 con0 gap1 con1 ...].
            qpo.update(
                {
                    "N": n,
                    "nx": [0] + [dims.nx] * n,
                    "nu": [dims.nu] * n + [0],
                    "ng": ng_stage,
                    "hpipm": dict(HPIPM_DEFAULTS),
                }
            )
        elif sqp["qpsol"] == "qrqp":
            qpo.update({"print_iter": False, "print_header": False})
        if sqp.pop("gauss_newton", True) and sqp.get("hessian_approximation") != "limited-memory":
            # Gauss-Newton Hessian 2·JᵀJ of the residuals: positive semidefinite, so every
            # QP is convex (the exact Lagrangian Hessian is indefinite near rho = 0 and
            # HPIPM's steps then blow up the multipliers).
            r = ca.vertcat(*resid)
            jr = ca.jacobian(r, x)
            lam_f = ca.SX.sym("lam_f")
            lam_g = ca.SX.sym("lam_g", g.numel())
            hgn = 2.0 * lam_f * ca.mtimes(jr.T, jr)
            sqp["hess_lag"] = ca.Function(
                "hess_gn",
                [x, params, lam_f, lam_g],
                [hgn],
                ["x", "p", "lam:f", "lam:g"],
                ["hess:gamma:x:x"],
            )
        user_qpo = dict(spec.options.get("qpsol_options", {}))
        if "hpipm" in user_qpo and "hpipm" in qpo:
            user_qpo["hpipm"] = {**qpo["hpipm"], **user_qpo["hpipm"]}
        qpo.update(user_qpo)
        sqp["qpsol_options"] = qpo
        opts.update(sqp)
    return opts


def make_solver(spec: OCPSpec, dims: StageDims, sym: Symbolic) -> ca.Function:
    """The ``nlpsol`` of ``sym`` (JIT-compiled with ``spec.jit``)."""
    opts = solver_options(spec, dims, sym)
    nlp = {"x": sym.nlp.x, "p": sym.nlp.p, "f": sym.nlp.f, "g": sym.nlp.g}
    if spec.jit:
        with _jit_workdir() as tmp:
            opts.update(_jit_options(tmp))
            return ca.nlpsol("icmplan_ocp", spec.solver, nlp, opts)
    return ca.nlpsol("icmplan_ocp", spec.solver, nlp, opts)


@contextlib.contextmanager
def _jit_workdir() -> Iterator[str]:
    """A private temporary directory, also the working directory while CasADi compiles.

    CasADi's JIT writes ``<jit_name>*.c`` into the *current* directory even when the shell
    compiler is given another ``directory`` (nlpsol in casadi 3.8), and the shell compiler's
    ``tmp_casadi_compiler_shell*.o/.so`` by default too, leaving files in the user's working
    directory. Everything goes here instead and is removed after the build: the compiled
    library stays mapped once loaded. (The working directory is process-wide: do not build
    a JIT OCP concurrently with code that depends on the current directory.)
    """
    tmp = tempfile.mkdtemp(prefix="icmplan_jit_")
    try:
        with contextlib.chdir(tmp):
            yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _jit_options(tmp: str) -> dict[str, Any]:
    """CasADi options: JIT-compile the NLP's functions with gcc -O2 inside ``tmp``."""
    return {
        "jit": True,
        "jit_name": "icmplan_ocp",
        "jit_temp_suffix": True,
        "jit_cleanup": False,  # the directory is removed as a whole
        "compiler": "shell",
        "jit_options": {
            "flags": ["-O2"],
            "verbose": False,
            "directory": tmp + os.sep,
            "cleanup": False,
        },
    }
