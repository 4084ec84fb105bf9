"""IPOPT and CasADi options for the MPC's warm-started solves with jerk rows, on replayed solves.

Runs ``icmplan.sim.simulate`` closed loop (``make_controller("mpc", p, jerk=True,
budget_ms=1e9)`` with :class:`~icmplan.smoothing.RuckigSmoother`, Care-O-bot 3) on
problems/slalom.toml and problems/zigzag.csv and captures every call of
``controller.ocp.solve`` (state, commands, warm start, ``soft``, ``steer_accel``) and the
controller's step time. Then it replays a sample of those solves against OCPs built with
different options over the MPC's (``IPOPT_DEFAULTS`` + ``ipopt_receding``), all variants
interleaved solve by solve in a shuffled order, and prints per variant the solve time (median,
p90, p99, ms), the iterations, the failures, and how far its first-node setpoints (steering
angles and speeds) and iteration counts are from the default's on the same solve.

Every replayed solve starts from the captured warm start, so a variant changes the time of that
one solve, not the later inputs (a faster solver would not change the closed loop's warm starts
with an unlimited budget). Timing on a shared machine is noisy: compare rows of one run.

    python scripts/bench_ipopt_options.py [--every 8] [--variants default,calc_lam_p-off] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import os
import random
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from icmplan import Platform
from icmplan.controllers import make_controller
from icmplan.ocp import IPOPT_DEFAULTS, OCP, Guess, OCPSpec, ipopt_receding
from icmplan.scenario import load_scenario
from icmplan.sim import simulate
from icmplan.smoothing import RuckigSmoother
from icmplan.state import WheelState

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ("slalom.toml", "zigzag.csv")


@dataclasses.dataclass(frozen=True)
class Variant:
    """IPOPT options over the MPC's, CasADi ``nlpsol`` options over the OCP's, ``OCPSpec``
    fields, and OpenBLAS's thread count during the variant's solves (None: unchanged). Empty:
    the OCP is built exactly as the MPC builds it."""

    ipopt: dict[str, Any] = dataclasses.field(default_factory=dict)
    casadi: dict[str, Any] = dataclasses.field(default_factory=dict)
    spec: dict[str, Any] = dataclasses.field(default_factory=dict)
    blas_threads: int | None = None
    #: False: without ``ipopt_receding``'s options (mu driven to zero, the exact optimum).
    receding: bool = True
    #: The variant its setpoints and iterations are compared with.
    ref: str = "default"


def _ip(**kw: Any) -> Variant:
    return Variant(ipopt=kw)


VARIANTS: dict[str, Variant] = {
    "default": Variant(),
    # The solve's fixed cost: IPOPT evaluates and checks the warm start, then stops.
    "max_iter=0": _ip(max_iter=0),
    "max_iter=1": _ip(max_iter=1),
    # IPOPT: derivatives declared constant (the coupling rows are nonlinear: not valid).
    "jac_c_constant": _ip(jac_c_constant="yes"),
    "jac_d_constant": _ip(jac_d_constant="yes"),
    # IPOPT: scaling, linear solver.
    "nlp_scaling=none": _ip(nlp_scaling_method="none"),
    "mumps_pivtol=1e-8": _ip(mumps_pivtol=1e-8),
    "mumps_pivtol=1e-4": _ip(mumps_pivtol=1e-4),
    "mumps_mem_percent=100": _ip(mumps_mem_percent=100),
    "mumps_pivot_order=0": _ip(mumps_pivot_order=0),  # AMD (auto picks AMF here)
    "mumps_pivot_order=5": _ip(mumps_pivot_order=5),  # METIS
    "mumps_scaling_on": _ip(mumps_permuting_scaling=7, mumps_scaling=77),  # before notes/mpc.md
    "min_refinement_steps=0": _ip(min_refinement_steps=0),
    "linear_solver=spral": _ip(linear_solver="spral"),
    "linear_solver=ma27": _ip(linear_solver="ma27"),  # HSL: not in casadi's build
    "openblas_threads=1": Variant(blas_threads=1),
    # IPOPT: the barrier around the held mu = 1e-4 (same barrier problem, other path).
    "mu_strategy=adaptive": _ip(mu_strategy="adaptive"),
    "mu_init=1e-3": _ip(mu_init=1e-3),
    # IPOPT: algorithm details.
    "fixed=relax_bounds": _ip(fixed_variable_treatment="relax_bounds"),
    "fixed=make_constraint": _ip(fixed_variable_treatment="make_constraint"),
    "bound_mult_init=mu-based": _ip(bound_mult_init_method="mu-based"),
    "accept_every_trial_step": _ip(accept_every_trial_step="yes"),
    "max_soc=0": _ip(max_soc=0),
    "kappa_d=0": _ip(kappa_d=0.0),
    "recalc_y": _ip(recalc_y="yes"),
    "fast_step_computation": _ip(fast_step_computation="yes"),
    # CasADi.
    "expand=False": Variant(casadi={"expand": False}),
    "calc_lam_p=False": Variant(casadi={"calc_lam_p": False}),
    "bound_consistency=False": Variant(casadi={"bound_consistency": False}),
    "oracle cse": Variant(casadi={"oracle_options": {"cse": True}}),
    "jit": Variant(spec={"jit": True}),  # OCPSpec(jit=True): gcc -O2, ~25 s to build
    # Combinations of the ones that helped.
    "fast_step+pivtol=1e-8": _ip(fast_step_computation="yes", mumps_pivtol=1e-8),
    "fast_step+jit": Variant(ipopt={"fast_step_computation": "yes"}, spec={"jit": True}),
    "min_refinement=0+jit": Variant(ipopt={"min_refinement_steps": 0}, spec={"jit": True}),
}
VARIANTS["exact"] = Variant(receding=False, ref="exact")
VARIANTS["exact+min_refinement=0"] = Variant(
    ipopt={"min_refinement_steps": 0}, receding=False, ref="exact"
)
#: Not in the default run (a second JIT build each; the exact optimum, another problem): ask
#: for them with --variants.
EXTRA = ("fast_step+jit", "min_refinement=0+jit", "exact", "exact+min_refinement=0")
#: Variants that change the solution by design (a fixed cost, not a candidate): no diff row.
PROBES = ("max_iter=0", "max_iter=1")
QUICK_VARIANTS = ("default", "max_iter=0", "min_refinement_steps=0", "openblas_threads=1")


@dataclasses.dataclass(frozen=True)
class Solve:
    """One captured call of ``OCP.solve`` and the default's answer in the closed loop."""

    scenario: str
    step: int
    state: WheelState
    commands: np.ndarray
    guess: Guess | None
    soft: bool
    steer_accel: np.ndarray | None
    iterations: int
    solve_ms: float


def _copy_guess(g: Guess | None) -> Guess | None:
    if g is None:
        return None
    c = [None if v is None else np.array(v, copy=True) for v in (g.x, g.lam_x, g.lam_g)]
    return Guess(c[0], c[1], c[2])  # type: ignore[arg-type]


def capture(platform: Platform, name: str, steps: int | None) -> tuple[list[Solve], np.ndarray]:
    """The closed loop's solves on one scenario, and the controller's step times (ms)."""
    _, cmds = load_scenario(ROOT / "problems" / name).sample(platform.dt)
    if steps is not None:
        cmds = cmds[:steps]
    ctl: Any = make_controller("mpc", platform, jerk=True, budget_ms=1e9)
    ocp = ctl.ocp
    solves: list[Solve] = []
    step_ms: list[float] = []
    solve_inner = ocp.solve
    step_inner = ctl.step

    def solve(state: WheelState, commands: np.ndarray, guess: Guess | None = None, **kw: Any):
        res = solve_inner(state, commands, guess, **kw)
        acc = kw.get("steer_accel")
        solves.append(
            Solve(
                name,
                len(step_ms),
                WheelState(*(np.array(getattr(state, f), copy=True) for f in _STATE_FIELDS)),
                np.array(commands, copy=True),
                _copy_guess(guess),
                bool(kw.get("soft", False)),
                None if acc is None else np.array(acc, copy=True),
                res.iterations,
                res.solve_ms,
            )
        )
        return res

    def step(*args: Any, **kw: Any):
        t0 = time.perf_counter()
        sp = step_inner(*args, **kw)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        return sp

    ocp.solve = solve
    ctl.step = step
    simulate(platform, cmds, ctl, smoother=RuckigSmoother(platform), scenario=name)
    return solves, np.array(step_ms)


_STATE_FIELDS = tuple(f.name for f in dataclasses.fields(WheelState))


def build(base: OCPSpec, variant: Variant) -> OCP:
    """The MPC's OCP with the variant's options."""
    held = set() if variant.receding else set(ipopt_receding())
    options = {k: v for k, v in base.options.items() if k not in held}
    spec = dataclasses.replace(base, options={**options, **variant.ipopt}, **variant.spec)
    if not variant.casadi:
        return OCP(spec)
    ocp = OCP(spec, solver=False)
    nlp = ocp.nlp()
    # The options OCP._build gives nlpsol, with the variant's over them.
    opts: dict[str, Any] = {"expand": True, "print_time": False, "error_on_fail": False}
    opts["ipopt"] = {**IPOPT_DEFAULTS, **spec.options}
    opts.update(variant.casadi)
    prob = {"x": nlp.x, "p": nlp.p, "f": nlp.f, "g": nlp.g}
    ocp.attach(ca.nlpsol("icmplan_ocp", "ipopt", prob, opts))
    return ocp


def _openblas() -> Any:
    """casadi's bundled OpenBLAS (MUMPS's BLAS), for ``openblas_set_num_threads``."""
    lib = Path(ca.__file__).parent / "libcasadi-tp-openblas.so.0"
    return ctypes.CDLL(str(lib)) if lib.exists() else None


class _TimedTrigger:
    """Wraps an OCP's buffered solver call to time it alone (CasADi + IPOPT, no Python)."""

    def __init__(self, trigger: Any) -> None:
        self.trigger = trigger
        self.ms = 0.0

    def __call__(self) -> None:
        t0 = time.perf_counter()
        self.trigger()
        self.ms = (time.perf_counter() - t0) * 1e3


def warm_up(ocp: OCP, platform: Platform, n: int) -> str:
    """The MPC's warm-up solves; their status (an unavailable linear solver shows here)."""
    rest = WheelState.at_rest(platform)
    zero = np.zeros((n, 3))
    ocp.solve(rest, zero, soft=True)
    return ocp.solve(rest, zero, soft=False).status


def closed_loop(platform: Platform, label: str, budget_ms: float, repeats: int) -> None:
    """``simulate`` with the default and with variant ``label`` (IPOPT options and ``jit``),
    alternating, ``repeats`` times each per scenario: controller step ms (run.solve_ms),
    fallback share, and the largest difference of the controller's setpoints from the first
    default run's (with an unlimited budget they must agree to the solver's tolerance)."""
    var = VARIANTS[label]
    if var.casadi or var.blas_threads is not None or set(var.spec) - {"jit"}:
        raise SystemExit(f"--closed-loop takes IPOPT options and jit only; {label!r} has more")
    print(
        f"\nclosed loop, budget {budget_ms:g} ms, smoothed, jerk rows; "
        f"load {os.getloadavg()[0]:.2f}"
    )
    print(
        f"{'scenario':12} {'variant':25} {'p50':>6} {'p90':>6} {'p99':>6} {'max':>6} "
        f"{'fallback':>8} {'dsteer':>7} {'dspeed':>7}"
    )
    for name in SCENARIOS:
        _, cmds = load_scenario(ROOT / "problems" / name).sample(platform.dt)
        ref: Any = None
        for _ in range(repeats):
            for lab in ("default", label):
                v = VARIANTS[lab]
                ctl = make_controller(
                    "mpc",
                    platform,
                    jerk=True,
                    budget_ms=budget_ms,
                    options=dict(v.ipopt),
                    jit=bool(v.spec.get("jit", False)),
                )
                run = simulate(platform, cmds, ctl, smoother=RuckigSmoother(platform))
                if ref is None:
                    ref = run
                ds = float(np.max(np.abs(run.ctrl_steer - ref.ctrl_steer)))
                dv = float(np.max(np.abs(run.ctrl_speed - ref.ctrl_speed)))
                m = run.solve_ms
                print(
                    f"{name:12} {lab:25} {pct(m, 50):6.2f} {pct(m, 90):6.2f} {pct(m, 99):6.2f} "
                    f"{np.max(m):6.1f} {100 * np.mean(run.mode == 1):7.1f}% {ds:7.0e} {dv:7.0e}"
                )


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--every", type=int, default=8, help="replay every k-th captured solve")
    ap.add_argument("--variants", default="", help="comma-separated labels (default: all)")
    ap.add_argument("--steps", type=int, default=None, help="simulate only the first n steps")
    ap.add_argument(
        "--repeats", type=int, default=1, help="replay the sample r times, keep each solve's min"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the interleaving order")
    ap.add_argument("--quick", action="store_true", help="60 steps, every 3rd, 4 variants")
    ap.add_argument(
        "--closed-loop",
        metavar="VARIANT",
        help="instead: simulate the default and VARIANT alternately (IPOPT options, jit)",
    )
    ap.add_argument("--budget", type=float, default=1e9, help="--closed-loop's budget, ms")
    args = ap.parse_args()
    if args.closed_loop:
        if args.closed_loop not in VARIANTS:
            ap.error(f"unknown variant {args.closed_loop!r}; known: {', '.join(VARIANTS)}")
        closed_loop(Platform.care_o_bot_3(), args.closed_loop, args.budget, max(1, args.repeats))
        return
    if args.quick:
        args.steps, args.every = 60, 3
        args.variants = args.variants or ",".join(QUICK_VARIANTS)
    labels = [v for v in args.variants.split(",") if v] or [v for v in VARIANTS if v not in EXTRA]
    unknown = [v for v in labels if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    for need in ["default"] + [VARIANTS[v].ref for v in labels]:
        if need not in labels:
            labels.insert(0, need)

    p = Platform.care_o_bot_3()
    print(f"platform {p.name}, load average at start {os.getloadavg()[0]:.2f}")
    solves: list[Solve] = []
    steps_ms: dict[str, np.ndarray] = {}
    for name in SCENARIOS:
        t0 = time.perf_counter()
        s, st = capture(p, name, args.steps)
        steps_ms[name] = st
        solves += s
        sm = np.array([x.solve_ms for x in s])
        it = np.array([x.iterations for x in s])
        print(
            f"captured {name}: {len(s)} solves ({sum(x.soft for x in s)} soft) in "
            f"{time.perf_counter() - t0:.1f} s; closed loop solve ms p50/p90/p99 "
            f"{pct(sm, 50):.2f}/{pct(sm, 90):.2f}/{pct(sm, 99):.2f}, iterations p50/p99 "
            f"{pct(it, 50):.0f}/{pct(it, 99):.0f}; step ms outside the solve p50/p99 "
            f"{pct(st - sm, 50):.2f}/{pct(st - sm, 99):.2f}"
        )
    sample = solves[:: max(1, args.every)]

    base_ctl: Any = make_controller("mpc", p, jerk=True, budget_ms=1e9)
    base: OCPSpec = base_ctl.ocp.spec
    ocps: dict[str, OCP] = {}
    build_s: dict[str, float] = {}
    for lab in labels:
        t0 = time.perf_counter()
        try:
            with contextlib.redirect_stdout(None):  # IPOPT's banner for a rejected option
                ocps[lab] = build(base, VARIANTS[lab])
                status = warm_up(ocps[lab], p, base.horizon)
        except RuntimeError as exc:
            print(f"variant {lab}: not built ({str(exc).strip().splitlines()[-1][:100]})")
            continue
        if status in ("Invalid_Option", "Exception"):
            print(f"variant {lab}: not available ({status})")
            del ocps[lab]
            continue
        build_s[lab] = time.perf_counter() - t0
    labels = [lab for lab in labels if lab in ocps]
    timers = {}
    for lab in labels:
        timers[lab] = _TimedTrigger(ocps[lab]._trigger)
        ocps[lab]._trigger = timers[lab]

    n = len(sample)
    ms = {lab: np.full(n, np.inf) for lab in labels}
    call_ms = {lab: np.full(n, np.inf) for lab in labels}
    its = {lab: np.zeros(n, int) for lab in labels}
    ok = {lab: np.zeros(n, bool) for lab in labels}
    first = {lab: np.full((n, 2 * p.n_wheels), np.nan) for lab in labels}
    blas = _openblas()
    threads0 = blas.openblas_get_num_threads() if blas is not None else None
    rng = random.Random(args.seed)
    load0 = os.getloadavg()[0]
    t_rep = time.perf_counter()
    for _ in range(args.repeats):
        for i, sv in enumerate(sample):
            order = labels[:]
            rng.shuffle(order)
            for lab in order:
                nt = VARIANTS[lab].blas_threads
                if nt is not None and blas is not None:
                    blas.openblas_set_num_threads(nt)
                r = ocps[lab].solve(
                    sv.state, sv.commands, sv.guess, soft=sv.soft, steer_accel=sv.steer_accel
                )
                if nt is not None and blas is not None:
                    blas.openblas_set_num_threads(threads0)
                ms[lab][i] = min(ms[lab][i], r.solve_ms)
                call_ms[lab][i] = min(call_ms[lab][i], timers[lab].ms)
                its[lab][i] = r.iterations
                ok[lab][i] = r.success
                first[lab][i] = np.concatenate([r.steer[0], r.speed[0]])
    t_rep = time.perf_counter() - t_rep
    load1 = os.getloadavg()[0]

    ref = "default"
    hard = np.array([not s.soft for s in sample])
    same_loop = float(np.mean(its[ref] == np.array([s.iterations for s in sample])))
    print(
        f"\nreplayed {n} solves ({int(hard.sum())} hard, {n - int(hard.sum())} soft; every "
        f"{args.every}th) x {len(labels)} variants, interleaved, in {t_rep:.0f} s; load "
        f"average {load0:.2f} -> {load1:.2f}. The default's iterations equal the closed loop's "
        f"on {100 * same_loop:.0f} % of the solves."
    )
    print(
        "ms = OCP.solve wall time (min over repeats); r50/r99 = p50/p99 over the reference's "
        "(the default; for exact+... 'exact'); paired = median over solves of ms / the "
        "reference's ms; ms/it = total ms / total iterations; dset = max |first-node setpoint "
        "- the reference's| over the solves both solved (rad, m/s); dit = solves whose "
        "iteration count differs from the reference's\n"
    )
    print(
        f"{'variant':25} {'p50':>6} {'p90':>6} {'p99':>6} {'max':>6} {'r50':>5} {'r99':>5} "
        f"{'paired':>6} {'ms/it':>5} {'it50':>4} {'it99':>4} {'itsum':>5} {'fail':>4} "
        f"{'dset':>7} {'dit':>4} {'build':>5}"
    )
    m0 = pct(ms[ref], 50)
    worst: list[str] = []
    for lab in labels:
        m = ms[lab]
        rv = VARIANTS[lab].ref
        both = ok[lab] & ok[rv]  # a failed solve's iterate is wherever IPOPT stopped
        dev = np.max(np.abs(first[lab] - first[rv]), axis=1)
        d = float(np.max(dev[both], initial=0.0))
        if d > 1e-8 and lab not in PROBES:
            k = int(np.argmax(np.where(both, dev, -1.0)))
            worst.append(
                f"  {lab} (vs {rv}): {d:.1e} at {sample[k].scenario} step {sample[k].step} "
                f"({'soft' if sample[k].soft else 'hard'}; iterations {its[lab][k]} vs "
                f"{its[rv][k]}); solves over 1e-8: {int(np.sum(dev[both] > 1e-8))}"
            )
        dit = int(np.sum(its[lab] != its[rv]))
        probe = lab in PROBES
        per_it = float(np.sum(m) / max(1, int(np.sum(its[lab]))))
        print(
            f"{lab:25} {pct(m, 50):6.2f} {pct(m, 90):6.2f} {pct(m, 99):6.2f} {np.max(m):6.1f} "
            f"{pct(m, 50) / pct(ms[rv], 50):5.2f} {pct(m, 99) / pct(ms[rv], 99):5.2f} "
            f"{np.median(m / ms[rv]):6.3f} "
            f"{'-' if probe else f'{per_it:.2f}':>5} {pct(its[lab], 50):4.0f} "
            f"{pct(its[lab], 99):4.0f} {int(its[lab].sum()):5d} {int(np.sum(~ok[lab])):4d} "
            f"{'-' if probe else f'{d:.0e}':>7} {'-' if probe else str(dit):>4} "
            f"{build_s[lab]:5.1f}"
        )
    if worst:
        print("largest first-node differences (solves both solved):")
        print("\n".join(worst))
    for what, sel in (("hard", hard), ("soft", ~hard)):
        if np.any(sel):
            m, it = ms[ref][sel], its[ref][sel]
            print(
                f"default, {what} solves only ({int(sel.sum())}): ms p50/p90/p99 "
                f"{pct(m, 50):.2f}/{pct(m, 90):.2f}/{pct(m, 99):.2f}, iterations p50/p99 "
                f"{pct(it, 50):.0f}/{pct(it, 99):.0f}"
            )
    # Per-iteration cost of the default: least squares ms = a + b·iterations on the sample.
    a_b = np.polyfit(its[ref].astype(float), ms[ref], 1)
    print(f"\ndefault: ms ≈ {a_b[1]:.2f} + {a_b[0]:.2f}·iterations (least squares over the sample)")
    py = ms[ref] - call_ms[ref]
    print(
        f"default: OCP.solve's Python around the solver call (parameters, buffers, result) "
        f"p50/p99 {pct(py, 50):.2f}/{pct(py, 99):.2f} ms"
    )
    if "max_iter=0" in labels:
        c0 = call_ms["max_iter=0"]
        print(
            f"fixed cost of a call (max_iter=0): OCP.solve p50 {pct(ms['max_iter=0'], 50):.2f} "
            f"ms, of which the CasADi/IPOPT call {pct(c0, 50):.2f} ms (IPOPT's set-up, the "
            f"first evaluations, CasADi's copies) = {100 * pct(c0, 50) / m0:.0f} % of the "
            f"default's p50"
        )


if __name__ == "__main__":
    main()
