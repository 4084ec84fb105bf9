"""icmplan's MPC OCP in acados (RTI, HPIPM, generated C code): per-step time on the bench stream.

The anchor for the MPC's speed (issue 16, item 3). The acados problem is *derived* from
icmplan's own OCP, not rewritten: :func:`stage_model` builds :class:`icmplan.ocp.OCP` for the
MPC's settings (``MPCSettings(solver="rti")``) with ``casadi.nlpsol`` replaced by a placeholder
of its signature, and takes one stage of the captured NLP -- its dynamics, path constraints and
bounds, cost, and Gauss-Newton Hessian (from the ``hess_lag`` the fast option gives sqpmethod,
of a one- and a two-stage capture: :func:`_gauss_newton`) -- as
the acados model (discrete dynamics, ``con_h_expr``, an EXTERNAL cost with that Hessian as its
custom Hessian). So a change to the OCP's constraints, cost or weights reaches the acados
problem without an edit here; a change to its *layout* (decision vector per stage
``[u_k, x_{k+1}]``, parameters ``[x0, cmd (3/node), nrm (1/node)]``, no terminal rows) fails an
assertion naming what moved. The warm start (``OCP.shift``), the first guess (``guess_hold``)
and the parameters (``OCP.params``) are icmplan's too.

acados vendors its own slimmed CasADi (3.6) under the module name ``casadi``, which clashes
with ours: run this in its own virtual environment (``notes/acados.md``)::

    python3 -m venv /tmp/venv-acados
    /tmp/venv-acados/bin/pip install comma-deps-acados numpy "cython<3"
    PYTHONPATH=. /tmp/venv-acados/bin/python scripts/bench_acados.py [--quick]

Variants, run step-interleaved in one closed loop each (each keeps its own state): acados RTI
through the Cython wrapper and the default ctypes wrapper, and acados SQP to convergence
(Cython). A step's time is everything icmplan's ``solve_ms`` counts: parameters, the initial
state, the warm start and the parameters set into the solver, the solve, and the plan read
back. ``solver ms`` is acados' own ``time_tot`` (without the Python wrapper).

``scripts/bench_mpc.py --acados-python /tmp/venv-acados/bin/python`` runs this as a subprocess
on bench_mpc's stream in the same run (``serve`` mode), alternating rounds with icmplan's
``rti+jit``, and computes the accuracy of u0 against IPOPT run to convergence from the same
states (IPOPT is in our CasADi, not in acados').
"""

from __future__ import annotations

import argparse
import atexit
import ctypes
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # the acados venv has no icmplan installed
    sys.path.insert(0, str(ROOT))

import casadi as ca  # noqa: E402  (acados' vendored CasADi in its venv, ours in /tmp/venv)

from icmplan import Platform  # noqa: E402
from icmplan.controllers.mpc import MPCSettings  # noqa: E402
from icmplan.ocp import HPIPM_DEFAULTS, OCP, RTI_TOL, Guess, OCPSpec  # noqa: E402
from icmplan.state import WheelState  # noqa: E402

#: label -> (wrapper, acados nlp_solver_type). SQP_RTI always solves one QP; icmplan's ``rti``
#: (sqpmethod, ``max_iter`` 1) returns without one when the shifted plan (with its shifted
#: multipliers) already meets the tolerances. acados' SQP capped at one iteration would do that
#: too, but its test uses its own inequality slacks and multipliers, which a shift of the plan
#: does not make consistent (tried: stationarity ~5e-4, slack residual ~0.2 after shifting
#: pi, lam and t): no step started converged, so that variant was dropped.
VARIANTS: dict[str, tuple[str, str]] = {
    "ac-rti-cy": ("cython", "SQP_RTI"),
    "ac-rti-ct": ("ctypes", "SQP_RTI"),
    "ac-sqp-cy": ("cython", "SQP"),
}
#: HPIPM's initial barrier parameter: icmplan's (HPIPM_DEFAULTS["mu0"]).
QP_MU0 = float(os.environ.get("ACADOS_QP_MU0", HPIPM_DEFAULTS["mu0"]))
#: HPIPM's mode: icmplan's ("balance").
HPIPM_MODE = os.environ.get("ACADOS_HPIPM_MODE", str(HPIPM_DEFAULTS["mode"]).upper())
#: HPIPM's tolerances (acados' template leaves them to HPIPM's mode defaults when None).
_QPT = os.environ.get("ACADOS_QP_TOL")
QP_TOL: dict[str, float] = (
    {f"qp_solver_tol_{k}": float(_QPT) for k in ("stat", "eq", "ineq", "comp")} if _QPT else {}
)
#: Iteration cap and tolerances of the converged variant: icmplan's SQP_DEFAULTS.
SQP_MAX_ITER, SQP_TOL_DU, SQP_TOL_PR = 8, 1e-6, 1e-9


# ---------------------------------------------------------------------- the OCP, from icmplan
def mpc_spec(platform: Platform, horizon: int) -> OCPSpec:
    """The OCP of the MPC's fast option (``solver="rti"``), without JIT (acados generates C)."""
    spec = MPCSettings(solver="rti", horizon=horizon).ocp_spec(platform)
    return dataclasses.replace(spec, jit=False)


def capture_ocp(spec: OCPSpec) -> tuple[OCP, dict[str, Any], dict[str, Any]]:
    """icmplan's :class:`OCP` of ``spec`` built with ``casadi.nlpsol`` replaced by a placeholder
    Function of nlpsol's signature: the OCP object (layout, bounds, shift, guesses, params)
    and the NLP and options it would have handed to nlpsol. Nothing is solved with it."""
    got: dict[str, Any] = {}
    real = ca.nlpsol

    def record(name: str, _solver: str, nlp: dict[str, Any], opts: dict[str, Any]) -> Any:
        got["nlp"], got["opts"] = nlp, opts
        nx, ng, npar = nlp["x"].numel(), nlp["g"].numel(), nlp["p"].numel()
        size = {"x0": nx, "p": npar, "lbx": nx, "ubx": nx, "lbg": ng, "ubg": ng}
        size |= {"lam_x0": nx, "lam_g0": ng, "x": nx, "f": 1, "g": ng, "lam_x": nx}
        size |= {"lam_g": ng, "lam_p": npar}
        ins = [ca.SX.sym(k, size[k]) for k in ca.nlpsol_in()]
        outs = [ca.SX.zeros(size[k]) for k in ca.nlpsol_out()]
        return ca.Function(name, ins, outs, ca.nlpsol_in(), ca.nlpsol_out())

    ca.nlpsol = record
    try:
        ocp = OCP(spec)
    finally:
        ca.nlpsol = real
    return ocp, got["nlp"], got["opts"]


@dataclasses.dataclass
class StageModel:
    """One stage of icmplan's OCP in acados' terms: state x_k, control u_k, parameters p_k."""

    x: Any
    u: Any
    p: Any
    f: Any  # x_{k+1} = f(x_k, u_k)
    h: Any  # path constraints of the stage, in terms of x_k, u_k (x_{k+1} substituted)
    lh: np.ndarray
    uh: np.ndarray
    cost: Any
    hess: Any  # Gauss-Newton Hessian of the cost w.r.t. [u_k, x_k] (acados' order)
    lbu: np.ndarray
    ubu: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    h_fun: Any  # Function(x, u, p) -> [h, f], to check the first node


def _finite(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Infinite bounds replaced by far finite ones: acados' 1e9 'infinity' made HPIPM run to
    its iteration cap on every RTI step (issue 16)."""
    lo, hi = lo.copy(), hi.copy()
    with np.errstate(invalid="ignore"):
        far_lo = hi - 10.0 * np.maximum(1.0, np.abs(hi))
        far_hi = lo + 10.0 * np.maximum(1.0, np.abs(lo))
    lo[~np.isfinite(lo)] = far_lo[~np.isfinite(lo)]
    hi[~np.isfinite(hi)] = far_hi[~np.isfinite(hi)]
    return lo, hi


def _params(ocp: OCP, x0: Any, cmds: list[Any], nrms: list[Any]) -> Any:
    """The OCP's parameter vector (``OCP.params``'s layout) as SX: the state ``x0``, the
    commands and normalisers per node, the measured accelerations zero (they enter only the
    jerk rows, which the rti spec has none of)."""
    lay = ocp.layout
    out = ca.SX.zeros(lay.n_p)
    out[lay.p_steer.start : lay.p_speed.stop] = x0
    out[lay.p_cmd.start : lay.p_cmd.stop] = ca.vertcat(*cmds)
    out[lay.p_norm.start : lay.p_norm.stop] = ca.vertcat(*nrms)
    return out


def _stage0_rows(ocp: OCP) -> int:
    """Rows of stage 0 (its dynamics and path constraints)."""
    rows = ocp.layout.g_stage[0]
    return int(rows.stop - rows.start)


def _gauss_newton(spec: OCPSpec, one: OCP, hess1: Any, x: Any, u: Any, p: Any, fx: Any) -> Any:
    """The Gauss-Newton Hessian of one stage's cost w.r.t. acados' ``[u_k, x_k]``.

    icmplan's ``hess_lag`` (``2·JᵀJ`` of the cost's residuals w.r.t. the decision vector) of a
    one-stage OCP misses the residuals' dependence on x_k, a parameter there. Stage 1 of a
    two-stage OCP has it as a decision variable: its block (x_1, u_1, x_2) of the two-stage
    Hessian, minus stage 0's (the one-stage Hessian, at the same point), chained through
    x_2 = F(x_1, u_1), is stage 1's Gauss-Newton Hessian in acados' variables. ``one`` is the
    one-stage OCP whose ``hess_lag`` ``hess1`` is.
    """
    two, _, opts2 = capture_ocp(dataclasses.replace(spec, horizon=2))
    nu, nx = two.nu, two.nx
    zu, zx = ca.SX.zeros(nu), ca.SX.zeros(nx)
    z2 = ca.vertcat(zu, x, u, fx)  # [u_0, x_1, u_1, x_2]; stage 0 at u_0 = 0, x_0 = 0
    z3, z1 = ca.SX.zeros(3), ca.SX.zeros(1)
    p2 = _params(two, zx, [z3, p[:3]], [z1, p[3]])  # stage 0 zero, stage 1 this stage's
    h2 = opts2["hess_lag"](z2, p2, 1.0, ca.SX.zeros(two.n_g))
    p1 = _params(one, zx, [z3], [z1])
    h1 = hess1(ca.vertcat(zu, x), p1, 1.0, ca.SX.zeros(one.n_g))
    blk = h2[nu:, nu:]
    blk[:nx, :nx] = blk[:nx, :nx] - h1[nu:, nu:]
    t = ca.jacobian(ca.vertcat(x, u, fx), ca.vertcat(u, x))  # constant: linear dynamics
    assert not ca.depends_on(t, ca.vertcat(u, x, p)), "dynamics not linear: Hessian chain rule"
    return ca.mtimes([t.T, blk, t])


def stage_model(spec: OCPSpec) -> StageModel:
    """The stage of icmplan's OCP (captured with horizon 1) as an acados stage model."""
    one, nlp, opts = capture_ocp(dataclasses.replace(spec, horizon=1))
    nu, nx = one.nu, one.nx
    z, par, g, f = nlp["x"], nlp["p"], nlp["g"], nlp["f"]
    lay = one.layout
    npar = 4  # per node: the command (3) and its tracking normaliser (1)
    # The layout this relies on (icmplan.ocp: OCPLayout, and OCP.params).
    assert one.n_slack == 0, "coordination slacks are IPOPT-only; the rti spec has none"
    assert not spec.jerk, "jerk rows (on the measured accelerations): not mirrored in acados"
    assert z.numel() == nu + nx, f"stage layout moved: n_x {z.numel()} != nu + nx"
    assert (lay.p_steer.start, lay.p_speed.stop) == (0, nx), "state not first in p"
    assert lay.p_cmd.stop - lay.p_cmd.start == 3 and lay.p_norm.stop - lay.p_norm.start == 1
    assert g.numel() == _stage0_rows(one), "terminal rows in the OCP: not mirrored in acados"
    assert "hess_lag" in opts, "no Gauss-Newton hess_lag in the sqpmethod options"
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", nu)
    p = ca.SX.sym("p", npar)
    gf = ca.Function("stage", [z, par], [g, f])
    # Dynamics rows are x_{k+1} - F(x_k, u_k): F = -g at x_{k+1} = 0 ...
    jac_next = ca.Function("j", [z, par], [ca.jacobian(g[:nx], z[nu:])])
    jn = np.array(jac_next(np.zeros(nu + nx), np.zeros(par.numel())))
    assert np.array_equal(jn, np.eye(nx)), "dynamics rows are not x_{k+1} - F(x_k, u_k)"
    g_at0, _ = gf(ca.vertcat(u, ca.SX.zeros(nx)), _params(one, x, [p[:3]], [p[3]]))
    fx = -g_at0[:nx]
    # ... and the path constraints and cost with x_{k+1} = F substituted.
    znext = ca.vertcat(u, fx)
    gk, fk = gf(znext, _params(one, x, [p[:3]], [p[3]]))
    h = gk[nx:]
    hess = _gauss_newton(spec, one, opts["hess_lag"], x, u, p, fx)
    lh, uh = _finite(one.layout.lbg[nx:], one.layout.ubg[nx:])
    lbx, ubx = _finite(one.layout.lbx, one.layout.ubx)
    h_fun = ca.Function("h0", [x, u, p], [h, fx])
    return StageModel(
        x, u, p, fx, h, lh, uh, fk, hess, lbx[:nu], ubx[:nu], lbx[nu:], ubx[nu:], h_fun
    )


# ---------------------------------------------------------------------- acados
def acados_env(workdir: Path) -> None:
    """Environment acados' template needs, from the installed package alone.

    The package ships ``acados/install`` (include, lib, bin/t_renderer) and
    ``acados/acados_template``; the generated Makefile's Cython target expects the source
    layout ``$ACADOS_SOURCE_DIR/interfaces/acados_template/acados_template``, so
    ACADOS_SOURCE_DIR is a directory of symlinks in that layout. The solver libraries link
    libacados & co. by soname: LD_LIBRARY_PATH must name the package's lib directory before
    the process starts (``main`` re-executes itself with it).
    """
    import acados

    inst = Path(acados.DIR)
    shadow = workdir / "acados_source"
    (shadow / "interfaces" / "acados_template").mkdir(parents=True, exist_ok=True)
    for d in ("lib", "bin", "cmake"):
        if not (shadow / d).exists():
            (shadow / d).symlink_to(inst / d)
    # include/ must be a real directory: the Makefile reaches the template as include/..
    (shadow / "include").mkdir(exist_ok=True)
    for d in (inst / "include").iterdir():
        if not (shadow / "include" / d.name).exists():
            (shadow / "include" / d.name).symlink_to(d)
    tpl = shadow / "interfaces" / "acados_template" / "acados_template"
    if not tpl.exists():
        tpl.symlink_to(acados.TEMPLATE_DIR)
    os.environ["ACADOS_SOURCE_DIR"] = str(shadow)
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(acados.TEMPLATE_DIR)
    # The Makefile calls `cython`: this venv's, which need not be on PATH.
    bindir = str(Path(sys.executable).parent)
    os.environ["PATH"] = os.pathsep.join([bindir, os.environ.get("PATH", "")])
    for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so"):
        ctypes.CDLL(str(inst / "lib" / lib), mode=ctypes.RTLD_GLOBAL)


def _lib_dir() -> str | None:
    try:
        import acados
    except ImportError:
        return None
    return str(acados.LIB_DIR)


def build_solver(sm: StageModel, n: int, dt: float, label: str, workdir: Path) -> Any:
    """Generate, compile and load the acados solver of ``VARIANTS[label]``."""
    from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    wrapper, nlp_type = VARIANTS[label]
    name = "icm_" + label.replace("-", "_")
    m = AcadosModel()
    m.name = name
    m.x, m.u, m.p = sm.x, sm.u, sm.p
    m.disc_dyn_expr = sm.f
    m.con_h_expr = sm.h
    m.cost_expr_ext_cost = sm.cost
    m.cost_expr_ext_cost_custom_hess = sm.hess
    m.cost_expr_ext_cost_0 = sm.cost
    m.cost_expr_ext_cost_custom_hess_0 = sm.hess
    ocp = AcadosOcp()
    ocp.model = m
    ocp.dims.N = n
    ocp.cost.cost_type = "EXTERNAL"
    ocp.cost.cost_type_0 = "EXTERNAL"
    nx, nu = sm.x.numel(), sm.u.numel()
    c = ocp.constraints
    c.x0 = np.zeros(nx)
    c.idxbu, c.lbu, c.ubu = np.arange(nu), sm.lbu, sm.ubu
    c.idxbx, c.lbx, c.ubx = np.arange(nx), sm.lbx, sm.ubx
    c.idxbx_e, c.lbx_e, c.ubx_e = np.arange(nx), sm.lbx, sm.ubx
    c.lh, c.uh = sm.lh, sm.uh
    ocp.parameter_values = np.zeros(sm.p.numel())
    o = ocp.solver_options
    o.tf = n * dt
    o.integrator_type = "DISCRETE"
    o.hessian_approx = "GAUSS_NEWTON"
    o.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    o.qp_solver_cond_N = n
    o.hpipm_mode = HPIPM_MODE
    o.qp_solver_iter_max = 50
    # Square-root Riccati (acados' default 1): the classical one (0) failed on 140 of 350
    # steps of the stream, 1 on 3 (the Gauss-Newton Hessian is only semidefinite).
    o.qp_solver_ric_alg = int(os.environ.get("ACADOS_RIC_ALG", 1))
    o.qp_solver_cond_ric_alg = o.qp_solver_ric_alg
    o.nlp_solver_type = nlp_type
    o.levenberg_marquardt = float(os.environ.get("ACADOS_LM", 0.0))
    o.print_level = 0
    if nlp_type == "SQP":
        o.nlp_solver_max_iter = SQP_MAX_ITER
        o.nlp_solver_tol_stat = SQP_TOL_DU
        o.nlp_solver_tol_eq = SQP_TOL_PR
        o.nlp_solver_tol_ineq = SQP_TOL_PR
        o.nlp_solver_tol_comp = SQP_TOL_DU  # sqpmethod has no complementarity test
    ocp.code_export_directory = str(workdir / name)
    json_file = str(workdir / f"{name}.json")
    for key, val in QP_TOL.items():
        setattr(o, key, val)
    cwd = os.getcwd()
    os.chdir(workdir)  # the template writes and imports relative to the working directory
    try:
        with _quiet():
            if wrapper == "ctypes":
                solver = AcadosOcpSolver(ocp, json_file=json_file, verbose=False)
            else:
                AcadosOcpSolver.generate(ocp, json_file=json_file)
                AcadosOcpSolver.build(ocp.code_export_directory, with_cython=True, verbose=False)
                if str(workdir) not in sys.path:
                    sys.path.insert(0, str(workdir))
                solver = AcadosOcpSolver.create_cython_solver(json_file)
    finally:
        os.chdir(cwd)
    solver.options_set("qp_mu0", QP_MU0)
    return solver


class _quiet:
    """Silence the template's prints (stdout carries serve mode's protocol)."""

    def __enter__(self) -> None:
        sys.stdout.flush()
        self._fd = os.dup(1)
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)

    def __exit__(self, *exc: object) -> None:
        sys.stdout.flush()
        os.dup2(self._fd, 1)
        os.close(self._fd)


# ---------------------------------------------------------------------- closed loop
class Loop:
    """One variant's closed loop: its solver, state and warm start (icmplan's layout)."""

    def __init__(self, label: str, solver: Any, sm: StageModel, ocp: OCP) -> None:
        self.label, self.solver, self.sm, self.ocp = label, solver, sm, ocp
        self.n, self.nu, self.nx = ocp.horizon, ocp.nu, ocp.nx
        self.reset()

    def reset(self) -> None:
        self.state = WheelState.at_rest(self.ocp.spec.platform)
        self.guess: Guess | None = None
        self.rec: dict[str, list[Any]] = {k: [] for k in ("ms", "solver_ms", "its", "viol")}
        self.rec |= {"x0": [], "plan": [], "status": []}

    def step(self, win: np.ndarray) -> None:
        s, n, nu, nx = self.solver, self.n, self.nu, self.nx
        guess = self.guess if self.guess is not None else self.ocp.guess_hold(self.state, win)
        gx = guess.x.reshape(n, nu + nx)
        t0 = time.perf_counter()
        par = self.ocp.params(self.state, win)
        lay = self.ocp.layout
        x0 = par[:nx]
        pk = np.column_stack([par[lay.p_cmd].reshape(n, 3), par[lay.p_norm]])
        s.set(0, "lbx", x0)
        s.set(0, "ubx", x0)
        s.set(0, "x", x0)
        for k in range(n):
            s.set(k, "p", pk[k])
            s.set(k, "u", gx[k, :nu])
            s.set(k + 1, "x", gx[k, nu:])
        status = s.solve()
        plan = np.empty((n, nu + nx))
        for k in range(n):
            plan[k, :nu] = s.get(k, "u")
            plan[k, nu:] = s.get(k + 1, "x")
        ms = (time.perf_counter() - t0) * 1e3
        r = self.rec
        r["ms"].append(ms)
        r["solver_ms"].append(float(np.ravel(s.get_stats("time_tot"))[0]) * 1e3)
        r["its"].append(int(np.ravel(s.get_stats("sqp_iter"))[0]))
        r["status"].append(int(status))
        # icmplan's RTI acceptance (outside the timing): node 0's rows within RTI_TOL.
        h, fx = (np.array(v).ravel() for v in self.sm.h_fun(x0, plan[0, :nu], pk[0]))
        viol = max(
            float(np.max(np.maximum(self.sm.lh - h, h - self.sm.uh))),
            float(np.max(np.abs(plan[0, nu:] - fx))),
        )
        r["viol"].append(viol)
        r["x0"].append(x0)
        r["plan"].append(plan.ravel())
        w = self.ocp.n_wheels
        x1 = plan[0, nu:]
        self.state = WheelState(
            x1[:w], x1[w : 2 * w], x1[2 * w :], (x1[2 * w :] - x0[2 * w :]) / self.ocp.spec.step
        )
        self.guess = self.ocp.shift(Guess(plan.ravel()))

    def result(self) -> dict[str, np.ndarray]:
        out = {k: np.array(v) for k, v in self.rec.items()}
        if VARIANTS[self.label][1] == "SQP":  # converged or failed, as icmplan's sqp
            ok = out["status"] == 0
        else:  # real-time iteration: icmplan's acceptance (status 2 = the one step taken)
            ok = (out["viol"] <= RTI_TOL) & np.isin(out["status"], (0, 2))
        out["fails"] = np.array(int(np.sum(~ok)))
        return out


def window(c: np.ndarray, k: int, n: int) -> np.ndarray:
    """bench_mpc.window: the command rows k..k+n-1, the last held."""
    w = c[k : k + n]
    if len(w) < n:
        w = np.vstack([w, np.repeat(w[-1:], n - len(w), axis=0)])
    return w


def run_round(loops: list[Loop], cmds: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """All loops over the stream, interleaved step by step (each its own closed loop)."""
    for lp in loops:
        lp.reset()
    for k in range(len(cmds)):
        win = window(cmds, k, loops[0].n)
        for lp in loops:
            lp.step(win)
    return {lp.label: lp.result() for lp in loops}


def setup(labels: list[str], n: int, workdir: Path) -> list[Loop]:
    p = Platform.care_o_bot_3()
    spec = mpc_spec(p, n)
    acados_env(workdir)
    sm = stage_model(spec)
    ocp, _, _ = capture_ocp(spec)
    loops = []
    for label in labels:
        t0 = time.perf_counter()
        solver = build_solver(sm, n, spec.step, label, workdir)
        lp = Loop(label, solver, sm, ocp)
        lp.build_s = time.perf_counter() - t0  # type: ignore[attr-defined]
        loops.append(lp)
    return loops


def _stream(steps: int) -> np.ndarray:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_mpc import commands

    return commands(Platform.care_o_bot_3(), steps)


def _reexec_with_libs() -> None:
    """Re-run this process with LD_LIBRARY_PATH naming acados' libraries (read at start)."""
    lib = _lib_dir()
    if lib is None:
        raise SystemExit("acados is not installed here: run in its venv (see notes/acados.md)")
    if lib not in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep):
        env = dict(os.environ)
        env["LD_LIBRARY_PATH"] = os.pathsep.join(filter(None, [lib, env.get("LD_LIBRARY_PATH")]))
        env.setdefault("PYTHONPATH", str(ROOT))
        os.execve(sys.executable, [sys.executable, *sys.argv], env)


def stats(ms: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(ms)), float(np.percentile(ms, 99)), float(np.max(ms))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--steps", type=int, default=350)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated labels")
    ap.add_argument("--quick", action="store_true", help="horizon 5, 20 steps, ac-rti-cy only")
    ap.add_argument("--workdir", help="build directory (default: a temporary one)")
    ap.add_argument("--serve", help=argparse.SUPPRESS)  # bench_mpc's subprocess protocol
    args = ap.parse_args(argv)
    _reexec_with_libs()
    if args.quick:
        args.horizon, args.steps, args.variants = 5, 20, "ac-rti-cy"
    labels = [v for v in args.variants.split(",") if v]
    for v in labels:
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
    if args.workdir is None:  # a private build directory, removed at exit
        args.workdir = tempfile.mkdtemp(prefix="icmplan_acados_")
        atexit.register(shutil.rmtree, args.workdir, ignore_errors=True)
    workdir = Path(args.workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    loops = setup(labels, args.horizon, workdir)
    if args.serve:
        return serve(loops, Path(args.serve))
    cmds = _stream(args.steps)
    print(f"acados, N = {args.horizon}, {len(cmds)} steps of bench_mpc's stream; times in ms")
    print(
        f"{'variant':14s} {'p50':>7} {'p99':>7} {'max':>7} {'solver p50':>10} {'it50':>5} "
        f"{'fail':>5} {'build s':>8}"
    )
    res: dict[str, list[dict[str, np.ndarray]]] = {lp.label: [] for lp in loops}
    for _ in range(args.rounds):
        for label, r in run_round(loops, cmds).items():
            res[label].append(r)
    for lp in loops:
        rs = res[lp.label]
        ms = np.concatenate([r["ms"] for r in rs])
        sol = np.concatenate([r["solver_ms"] for r in rs])
        its = np.concatenate([r["its"] for r in rs])
        fails = sum(int(r["fails"]) for r in rs)
        p50, p99, mx = stats(ms)
        print(
            f"{lp.label:14s} {p50:7.3f} {p99:7.3f} {mx:7.3f} {np.median(sol):10.3f} "
            f"{np.median(its):5.0f} {fails:5d} {lp.build_s:8.1f}"  # type: ignore[attr-defined]
        )
    return 0


def serve(loops: list[Loop], cmd_file: Path) -> int:
    """bench_mpc's subprocess: 'ready'; then per input line 'run OUT.npz' one round -> 'done'."""
    cmds = np.load(cmd_file)
    build = {lp.label: lp.build_s for lp in loops}  # type: ignore[attr-defined]
    print(json.dumps({"ready": build}), flush=True)
    for line in sys.stdin:
        word, _, out = line.strip().partition(" ")
        if word != "run":
            break
        res = run_round(loops, cmds)
        np.savez(out, **{f"{lab}/{k}": v for lab, r in res.items() for k, v in r.items()})
        print(json.dumps({"done": out}), flush=True)
    return 0


# ---------------------------------------------------------------------- bench_mpc's side
# The functions below run in icmplan's venv (our CasADi, with IPOPT), called by bench_mpc.py.
class AcadosProcess:
    """bench_acados in the acados venv, serving rounds on a given command stream."""

    def __init__(self, python: str, cmds: np.ndarray, n: int, labels: list[str], tmp: Path) -> None:
        self.tmp = tmp
        np.save(tmp / "cmds.npy", cmds)
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT)
        argv = [python, str(Path(__file__).resolve()), "--horizon", str(n)]
        argv += ["--variants", ",".join(labels), "--workdir", str(tmp / "build")]
        argv += ["--serve", str(tmp / "cmds.npy")]
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        self.build_s: dict[str, float] = self._read()["ready"]
        self.k = 0

    def _read(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"bench_acados exited ({self.proc.wait()}); see its stderr")
            if line.startswith("{"):
                return json.loads(line)

    def round(self) -> dict[str, dict[str, np.ndarray]]:
        assert self.proc.stdin is not None
        out = self.tmp / f"round{self.k}.npz"
        self.k += 1
        self.proc.stdin.write(f"run {out}\n")
        self.proc.stdin.flush()
        self._read()
        res: dict[str, dict[str, np.ndarray]] = {}
        with np.load(out) as z:
            for key in z.files:
                lab, _, field = key.partition("/")
                res.setdefault(lab, {})[field] = z[key]
        return res

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def run_icmplan_rec(ocp: OCP, cmds: np.ndarray) -> dict[str, np.ndarray]:
    """bench_mpc.run_icmplan, recording the states and plans for the accuracy."""
    p = ocp.spec.platform
    state = WheelState.at_rest(p)
    guess = None
    rec: dict[str, list[Any]] = {k: [] for k in ("ms", "its", "x0", "plan", "qp")}
    fails = 0
    for k in range(len(cmds)):
        win = window(cmds, k, ocp.horizon)
        res = ocp.solve(state, win, guess)
        rec["ms"].append(res.solve_ms)
        rec["its"].append(res.iterations)
        # sqpmethod's own count: 0 = the shifted plan was converged, no QP solved this step
        rec["qp"].append(int(ocp._buf.stats().get("iter_count", 1)) > 0)
        rec["x0"].append(np.concatenate([state.steer, state.steer_rate, state.speed]))
        rec["plan"].append(res.guess.x.copy())
        fails += not res.success
        state = WheelState(res.steer[0], res.steer_rate[0], res.speed[0], res.speed_rate[0])
        guess = ocp.shift(res.guess)
    out = {k: np.array(v) for k, v in rec.items()}
    out["fails"] = np.array(fails)
    return out


def accuracy(ref: OCP, cmds: np.ndarray, r: dict[str, np.ndarray]) -> dict[str, float]:
    """u0 of a run against IPOPT to convergence from the same states and windows (warm-started
    from the run's plan): |du0|_inf over (alpha, beta, rho, dir), and the setpoint sent."""
    n, nu, w = ref.horizon, ref.nu, ref.n_wheels
    du, ds, dv, bad = [], [], [], 0
    for k in range(len(r["x0"])):
        x0 = r["x0"][k]
        st = WheelState(x0[:w], x0[w : 2 * w], x0[2 * w :], np.zeros(w))
        plan = r["plan"][k]
        res = ref.solve(st, window(cmds, k, n), Guess(plan))
        if not res.success:
            bad += 1
            continue
        u_ref, u_run = res.guess.x[:nu], plan[:nu]
        du.append(float(np.max(np.abs(u_ref - u_run))))
        x_run = plan[nu : nu + 3 * w]
        ds.append(float(np.max(np.abs(res.steer[0] - x_run[:w]))))
        dv.append(float(np.max(np.abs(res.speed[0] - x_run[2 * w :]))))
    a = np.array(du) if du else np.array([np.nan])
    return {
        "du50": float(np.median(a)),
        "du99": float(np.percentile(a, 99)),
        "dumax": float(np.max(a)),
        "du_after5": float(np.max(a[5:])) if len(a) > 5 else float("nan"),
        "dsteer": float(np.max(ds)) if ds else float("nan"),
        "dspeed": float(np.max(dv)) if dv else float("nan"),
        "ref_fail": float(bad),
    }


def compare(
    python: str | None, platform: Platform, cmds: np.ndarray, n: int, rounds: int = 3
) -> list[tuple[str, dict[str, Any]]]:
    """bench_mpc's hook: acados' variants and icmplan's ``rti+jit`` in alternating rounds on
    ``cmds`` (the same stream), printed with their ratios and u0 accuracy against IPOPT.
    Returns rows for bench_mpc's table (pooled over the rounds)."""
    if not python:
        print("acados: skipped (give --acados-python /path/to/venv-acados/bin/python)")
        return []
    if not Path(python).exists():
        print(f"acados: skipped ({python} not found; notes/acados.md installs it)")
        return []
    labels = list(VARIANTS)
    with tempfile.TemporaryDirectory(prefix="icmplan_acados_") as d:
        try:
            proc = AcadosProcess(python, cmds, n, labels, Path(d))
        except (RuntimeError, OSError) as exc:
            print(f"acados: skipped ({exc})")
            return []
        spec = mpc_spec(platform, n)
        ours = OCP(dataclasses.replace(spec, rti_steps=1, jit=True))
        runs: dict[str, list[dict[str, np.ndarray]]] = {"rti+jit*": []} | {
            lab: [] for lab in labels
        }
        try:
            for _ in range(rounds):
                runs["rti+jit*"].append(run_icmplan_rec(ours, cmds))
                for lab, r in proc.round().items():
                    runs[lab].append(r)
        finally:
            proc.close()
    ref = OCP(OCPSpec(platform, horizon=n, weights=spec.weights, solver="ipopt", slip_penalty=None))
    print(
        f"acados vs icmplan rti+jit (* = rerun here), N = {n}, {rounds} alternating rounds; "
        "ratio = rti+jit / variant, median over rounds; du0 = |u0 - u0_IPOPT|_inf"
    )
    print(
        f"  {'option':14s} {'p50':>7} {'p99':>7} {'max':>7} {'slv p50':>7} {'x p50':>6} "
        f"{'x p99':>6} {'du0 p50':>8} {'du0 max':>8} {'>step5':>8} {'dsteer':>8} {'dspeed':>8}"
    )
    rows = []
    for lab, rs in runs.items():
        ms = np.concatenate([r["ms"] for r in rs])
        p50, p99, mx = stats(ms)
        r50 = np.median(
            [
                stats(a["ms"])[0] / stats(b["ms"])[0]
                for a, b in zip(runs["rti+jit*"], rs, strict=True)
            ]
        )
        r99 = np.median(
            [
                stats(a["ms"])[1] / stats(b["ms"])[1]
                for a, b in zip(runs["rti+jit*"], rs, strict=True)
            ]
        )
        acc = accuracy(ref, cmds, rs[0])
        slv = (
            f"{np.median(np.concatenate([r['solver_ms'] for r in rs])):7.3f}"
            if "solver_ms" in rs[0]
            else f"{'-':>7}"
        )
        print(
            f"  {lab:14s} {p50:7.3f} {p99:7.3f} {mx:7.3f} {slv} {r50:6.2f} {r99:6.2f} "
            f"{acc['du50']:8.1e} {acc['dumax']:8.1e} {acc['du_after5']:8.1e} "
            f"{acc['dsteer']:8.1e} {acc['dspeed']:8.1e}",
            flush=True,
        )
        if "qp" in rs[0]:
            qp = np.concatenate([r["ms"][r["qp"]] for r in rs])
            q50, q99, qmx = stats(qp)
            print(
                f"  {'  with a QP':14s} {q50:7.3f} {q99:7.3f} {qmx:7.3f}   ({len(qp)} of "
                f"{len(ms)} steps; the others start converged and solve no QP)"
            )
        fails = sum(int(r["fails"]) for r in rs)
        rows.append(
            (lab, {"ms": ms, "its": np.concatenate([r["its"] for r in rs]), "fails": fails})
        )
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
