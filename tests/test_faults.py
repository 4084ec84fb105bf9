"""Issue 15: nothing lost, nothing violated.

One test (or a few) per item of the issue, each failing on the code before it: the final clip
(item 1), the smoother with generous limits (2), constant memory (4), interrupts (5), output
sets (6), paths (7) and bad input (8–11). Item 3 (the MPC's deadline) is tested with the MPC.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from icmplan import Limits, Platform, Wheel
from icmplan.controllers import make_controller
from icmplan.errors import InputError
from icmplan.limits import clip_setpoints, limit_excess
from icmplan.runfile import VIOLATION_RTOL, summarize
from icmplan.sim import simulate
from icmplan.smoothing import STEP_MS_WINDOW, RuckigSmoother
from icmplan.state import Mode, Setpoint, WheelState

ROOT = Path(__file__).resolve().parents[1]
COB = Platform.care_o_bot_3()
#: Controllers without the optimiser, and all of them.
BASELINES = ("raw", "cartesian", "spherical", "pid", "cob", "greedy")


# --------------------------------------------------------------------------- factories
def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def odd_platform(rng: np.random.Generator, max_offset: float = 5.0) -> Platform:
    """2–5 wheels anywhere in ±1 m, offsets up to ``max_offset`` (5 m: the issue's case),
    radii 0.02–0.3 m, couplings ±1, limits spread over two decades around Care-O-bot's."""
    n = int(rng.integers(2, 6))
    while True:
        xy = rng.uniform(-1.0, 1.0, (n, 2))
        diff = xy[:, None] - xy[None]
        if np.min(np.hypot(diff[..., 0], diff[..., 1]) + 9 * np.eye(n)) > 0.1:
            break
    wheels = tuple(
        Wheel(
            f"w{i}",
            float(xy[i, 0]),
            float(xy[i, 1]),
            radius=float(rng.uniform(0.02, 0.3)),
            offset=float(rng.choice([0.0, rng.uniform(-max_offset, max_offset)])),
            coupling=float(rng.uniform(-1.0, 1.0)),
        )
        for i in range(n)
    )
    limits = Limits(
        steer_rate=_log_uniform(rng, 1.0, 100.0),
        steer_accel=_log_uniform(rng, 4.0, 400.0),
        drive_speed=_log_uniform(rng, 0.1, 10.0),
        drive_accel=_log_uniform(rng, 0.2, 20.0),
        steer_jerk=_log_uniform(rng, 40.0, 4000.0),
        drive_jerk=_log_uniform(rng, 2.0, 200.0),
    )
    return Platform("odd", wheels, limits, control_rate=float(rng.choice([20.0, 50.0, 100.0])))


def feasible_state(rng: np.random.Generator, p: Platform) -> WheelState:
    """A measured state within every limit, the drive motor's included (what a module that
    executed a feasible setpoint is in), often right at a bound."""
    lim = p.limits
    w = p.n_wheels
    rr = p.radii * p.comp_factors

    def pick(bound: float) -> np.ndarray:
        x = rng.uniform(-bound, bound, w)
        edge = rng.random(w) < 0.3
        return np.where(edge, np.sign(x) * bound, x)

    # With a large offset the motor bound caps the steering rate: |rr·rate| ≤ 2·vmax.
    with np.errstate(divide="ignore"):
        cap = np.minimum(lim.steer_rate, 2 * lim.drive_speed / np.abs(rr))
    rate = pick(1.0) * cap
    speed = pick(lim.drive_speed)
    # Pull the speed inside the motor bound at this rate.
    speed = np.clip(speed, -lim.drive_speed - rr * rate, lim.drive_speed - rr * rate)
    speed = np.clip(speed, -lim.drive_speed, lim.drive_speed)
    return WheelState(rng.uniform(-20, 20, w), rate, speed, np.zeros(w))


def random_commands(rng: np.random.Generator, p: Platform, n: int) -> np.ndarray:
    """Piecewise-constant twists with jumps, reversals and pure rotations."""
    cmd = np.zeros((n, 3))
    k = 0
    while k < n:
        m = int(rng.integers(1, 12))
        kind = rng.integers(0, 4)
        v = rng.normal(0.0, 0.6, 3) * np.array([1.0, 1.0, 2.0])
        if kind == 0:
            v[:2] = 0.0
        elif kind == 1:
            v[2] = 0.0
        elif kind == 2:
            v[:] = 0.0
        cmd[k : k + m] = v
        k += m
    return cmd


def motor_excess(run: Any, p: Platform) -> float:
    """Largest relative excess of the drive-motor bound |v + R·(d/R − kappa)·rate| ≤ vmax."""
    rr = p.radii * p.comp_factors
    motor = np.abs(np.asarray(run.wheel_speed) + rr * np.asarray(run.steer_rate))
    return max(0.0, float(np.max(motor)) / p.limits.drive_speed - 1.0)


def module_excess(run: Any, p: Platform) -> float:
    """Largest relative excess of the four limits by what the wheel modules executed."""
    lim, dt = p.limits, p.dt
    s = np.vstack([run.steer_init[None], run.steer_actual])
    rate = np.diff(s, axis=0) / dt
    acc = np.diff(np.vstack([np.zeros((1, p.n_wheels)), rate]), axis=0) / dt
    v = np.vstack([np.zeros((1, p.n_wheels)), run.speed_actual])
    dacc = np.diff(v, axis=0) / dt
    worst = 0.0
    for x, b in (
        (rate, lim.steer_rate),
        (acc, lim.steer_accel),
        (run.speed_actual, lim.drive_speed),
        (dacc, lim.drive_accel),
    ):
        worst = max(worst, float(np.max(np.abs(x))) / b - 1.0)
    return max(0.0, worst)


# --------------------------------------------------------------------------- item 1
def test_item1_issue_example_fallback_step_keeps_drive_acceleration() -> None:
    """Speed −0.92 m/s, steering 9 → 9.5 rad/s on Care-O-bot: the old fallback clip jumped the
    speed to −0.7728 m/s (7.36 m/s² against 1.92). That state is beyond the motor's bound
    already (a step of the old clip put it there); the clip keeps every acceleration and
    brings the motor closer to its bound. From a feasible state every bound holds."""
    dt = COB.dt
    state = WheelState(np.zeros(4), np.full(4, 9.0), np.full(4, -0.92), np.zeros(4))
    steer, speed = clip_setpoints(COB, state, np.full(4, 9.5 * dt), np.full(4, -0.92))
    exc = limit_excess(COB, state, steer, speed)
    assert max(v for k, v in exc.items() if k != "drive_motor") <= 1e-12, exc
    before = limit_excess(COB, state, state.steer + state.steer_rate * dt, state.speed)
    assert exc["drive_motor"] < before["drive_motor"]
    feasible = WheelState(np.zeros(4), np.full(4, 9.0), np.full(4, -0.77), np.zeros(4))
    steer, speed = clip_setpoints(COB, feasible, np.full(4, 9.5 * dt), np.full(4, -0.92))
    assert max(limit_excess(COB, feasible, steer, speed).values()) <= 1e-12


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_item1_property_final_clip_satisfies_every_limit(seed: int) -> None:
    """Random platforms (offsets to 5 m), feasible states, wild candidates (NaN included)."""
    rng = np.random.default_rng(seed)
    p = odd_platform(rng)
    state = feasible_state(rng, p)
    w = p.n_wheels
    steer = state.steer + rng.normal(0, 1, w) * rng.choice([1e-3, 0.1, 10.0, 1e6])
    speed = rng.normal(0, 1, w) * rng.choice([1e-3, 1.0, 100.0])
    steer[rng.random(w) < 0.1] = np.nan
    speed[rng.random(w) < 0.1] = np.inf
    s, v = clip_setpoints(p, state, steer, speed)
    assert np.all(np.isfinite(s)) and np.all(np.isfinite(v))
    exc = limit_excess(p, state, s, v)
    assert max(exc.values()) <= 1e-9, exc
    # Idempotent, and a feasible candidate passes unchanged.
    s2, v2 = clip_setpoints(p, state, s, v, rtol=1e-9)
    np.testing.assert_array_equal(s2, s)
    np.testing.assert_array_equal(v2, v)


def _closed_loop(p: Platform, name: str, smooth: bool, cmd: np.ndarray, **settings: Any) -> Any:
    ctrl = make_controller(name, p, **settings)
    sm = RuckigSmoother(p) if smooth else None
    return simulate(p, cmd, ctrl, smoother=sm)


def _assert_run_within_limits(run: Any, p: Platform, limited: bool) -> None:
    assert np.all(np.isfinite(run.steer)) and np.all(np.isfinite(run.wheel_speed))
    if limited:
        s = summarize(run)
        assert s["violations"] == 0, {k: v for k, v in s.items() if k.startswith("viol")}
        assert motor_excess(run, p) <= VIOLATION_RTOL
    # Whatever the controller asked, the wheel modules never execute beyond a limit.
    assert module_excess(run, p) <= 1e-9


@pytest.mark.parametrize("smooth", [False, True], ids=["raw-setpoints", "smoothed"])
@pytest.mark.parametrize("name", BASELINES)
@settings(
    max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**32 - 1))
def test_item1_property_every_controller_closed_loop(name: str, smooth: bool, seed: int) -> None:
    """Every baseline on random platforms and commands: smoothed, every setpoint is within every
    limit; without smoothing (their design: no limits) the modules still never exceed one."""
    rng = np.random.default_rng(seed)
    p = odd_platform(rng)
    run = _closed_loop(p, name, smooth, random_commands(rng, p, 60))
    _assert_run_within_limits(run, p, limited=smooth)


@pytest.mark.parametrize("smooth", [False, True], ids=["raw-setpoints", "smoothed"])
@settings(max_examples=2, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_item1_property_mpc_closed_loop(smooth: bool, seed: int) -> None:
    """The MPC (optimiser steps and PID fallbacks alike) on random platforms with offsets up to
    5 m: every setpoint within every limit, the drive motor's bound included."""
    rng = np.random.default_rng(seed)
    p = odd_platform(rng)
    run = _closed_loop(p, "mpc", smooth, random_commands(rng, p, 25))
    _assert_run_within_limits(run, p, limited=True)


def test_item1_mpc_with_5m_offsets_has_no_violation() -> None:
    """The issue's case: Care-O-bot with 5 m offsets (110 violations, 39 m/s before)."""
    p = replace(COB, wheels=tuple(replace(w, offset=5.0) for w in COB.wheels))
    cmd = np.zeros((40, 3))
    cmd[:, 0] = 0.4
    cmd[15:, 2] = 0.6
    run = _closed_loop(p, "mpc", False, cmd)
    _assert_run_within_limits(run, p, limited=True)
    # The fallback path, exercised: a solver stopped after one iteration never converges.
    run = _closed_loop(p, "mpc", False, cmd, options={"max_iter": 1})
    _assert_run_within_limits(run, p, limited=True)
    assert np.mean(run.mode == int(Mode.FALLBACK)) > 0.5


# --------------------------------------------------------------------------- item 2
def _generous(rate: float, accel: float, jerk: float) -> Platform:
    lim = replace(
        COB.limits,
        steer_rate=rate,
        steer_accel=accel,
        steer_jerk=jerk,
        drive_speed=rate,
        drive_accel=accel,
        drive_jerk=jerk,
    )
    return COB.with_limits(lim)


@pytest.mark.parametrize("limits", [(1e3, 1e6, 1e9), (1e9, 1e9, 1e9)])
def test_item2_generous_limits_pass_the_pid_stream_unchanged(limits: tuple[float, ...]) -> None:
    """Steering 1e3, acceleration 1e6, jerk 1e9 gave 931 m/s for a 0.3 m/s command."""
    p = _generous(*limits)
    cmd = np.tile([0.3, 0.0, 0.0], (150, 1))
    cmd[50:, 2] = 0.5
    cmd[100:, 1] = 0.2
    plain = simulate(p, cmd, make_controller("pid", p))
    sm = RuckigSmoother(p)
    smoothed = simulate(p, cmd, make_controller("pid", p), smoother=sm)
    assert sm.stats.ruckig_errors == 0 and sm.stats.fallbacks == 0
    np.testing.assert_allclose(smoothed.wheel_speed, plain.wheel_speed, rtol=0, atol=1e-9)
    np.testing.assert_allclose(smoothed.steer, plain.steer, rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    exps=st.lists(st.floats(-2.0, 9.0), min_size=6, max_size=6),
)
def test_item2_property_smoother_never_asks_for_a_speed(seed: int, exps: list[float]) -> None:
    """Limits anywhere in 1e-2…1e9: the output is within every rate, acceleration and speed
    limit, never faster than the fastest speed the controller asked so far (up to the jerk
    limit's overshoot and one of the controller's steps), and where every limit is far above
    what the stream needs it is the stream itself."""
    rng = np.random.default_rng(seed)
    sr, sa, sj, dv, da, dj = (10.0**e for e in exps)
    p = COB.with_limits(
        Limits(
            steer_rate=sr,
            steer_accel=sa,
            drive_speed=dv,
            drive_accel=da,
            steer_jerk=sj,
            drive_jerk=dj,
        )
    )
    cmd = random_commands(rng, p, 80) * rng.choice([1e-3, 0.1, 1.0])
    ctrl = make_controller("pid", p)
    sm = RuckigSmoother(p)
    raw = simulate(p, cmd, ctrl)  # the controller's own stream (it has no limits)
    w = p.n_wheels
    state = WheelState.at_rest(p)
    sm.reset(state)
    prev = state
    out_s, out_v = [], []
    for k in range(raw.n):
        sp = sm.step(Setpoint(raw.steer[k], raw.wheel_speed[k], raw.icm[k], Mode.OTHER), prev)
        exc = limit_excess(p, prev, sp.steer, sp.speed)
        assert max(exc.values()) <= 1e-6, (k, exc)
        rate = (sp.steer - prev.steer) / p.dt
        prev = WheelState(sp.steer, rate, sp.speed, np.zeros(w))
        out_s.append(sp.steer)
        out_v.append(sp.speed)
    v = np.array(out_v)
    asked = np.maximum.accumulate(np.max(np.abs(raw.wheel_speed), axis=1))
    # A jerk-limited drive overshoots its target by a²/(2·jerk) at most, a its acceleration;
    # aiming at the raw stream's rate (its extrapolation: the cubic through the last four raw
    # speeds, whose slope can exceed the last step) and synchronised with the steering it may
    # also lead the stream by that rate times one period.
    acc = np.abs(np.diff(np.vstack([np.zeros((1, w)), v]), axis=0)) / p.dt
    overshoot = np.maximum.accumulate(np.max(acc, axis=1)) ** 2 / (2 * dj)
    raw_v = np.vstack([np.zeros((3, w)), raw.wheel_speed])
    d = np.diff(raw_v, axis=0)
    slope = np.maximum(np.abs(d[2:]), np.abs(11 * d[2:] - 7 * d[1:-1] + 2 * d[:-2]) / 6)
    lead = np.maximum.accumulate(np.max(slope, axis=1))
    # The drive motor's bound |v + rr·rate| ≤ drive_speed forces a speed of at least
    # |rr·rate| − drive_speed where the steering turns fast (the controller may not know it).
    rr = p.radii * p.comp_factors
    out_rate = np.diff(np.vstack([np.zeros((1, w)), np.array(out_s)]), axis=0) / p.dt
    forced = np.max(np.abs(rr * out_rate), axis=1) - dv
    bound = np.maximum(asked * (1 + 1e-9) + overshoot + lead, forced * (1 + 1e-9)) + 1e-12
    assert np.all(np.max(np.abs(v), axis=1) <= bound)
    # Where the limits are 100× what the raw stream needs (from rest), it passes unchanged.
    s = np.vstack([np.zeros((3, w)), raw.steer])
    vv = np.vstack([np.zeros((2, w)), raw.wheel_speed])
    need = [
        (np.abs(np.diff(s, 1, axis=0)).max() / p.dt, sr),
        (np.abs(np.diff(s, 2, axis=0)).max() / p.dt**2, sa),
        (np.abs(np.diff(s, 3, axis=0)).max() / p.dt**3, sj),
        (np.abs(vv).max(), dv),
        (np.abs(np.diff(vv, 1, axis=0)).max() / p.dt, da),
        (np.abs(np.diff(vv, 2, axis=0)).max() / p.dt**2, dj),
    ]
    if all(100 * n <= b for n, b in need):
        np.testing.assert_allclose(np.array(out_v), raw.wheel_speed, rtol=0, atol=1e-6 * dv)
        np.testing.assert_allclose(np.array(out_s), raw.steer, rtol=0, atol=1e-6 * sr * p.dt)


# --------------------------------------------------------------------------- item 4
def test_item4_smoother_memory_is_constant() -> None:
    """The per-step time list grew by 33 bytes a step until reset (140 MB a day at 50 Hz)."""
    sm = RuckigSmoother(COB)
    state = WheelState.at_rest(COB)
    sm.reset(state)
    sp = Setpoint(np.zeros(4), np.full(4, 0.1), np.zeros(3), Mode.OTHER)
    for _ in range(200):
        sm.step(sp, state)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(6000):
        sm.step(sp, state)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename"))
    assert grown < 20_000, grown
    stats = sm.stats
    assert stats.steps == 6200 and stats.step_ms.shape == (min(6200, STEP_MS_WINDOW),)
    assert 0.0 < stats.step_ms_mean <= stats.step_ms_max


def test_item4_soak_script_smoke() -> None:
    """scripts/soak.py briefly: prints RSS per 10 % and exits 0 when memory is flat."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "soak.py"),
            "--pid-steps",
            "2000",
            "--mpc-steps",
            "0",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.count(" %  step ") == 10 and "growth from 10 %" in r.stdout


# --------------------------------------------------------------------------- helpers: CLI
def cli(capsys: Any, *args: Any) -> tuple[int, str]:
    """Run ``icmplan`` in-process; returns (exit status, stderr)."""
    from icmplan.cli import main

    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def one_line_error(code: int, err: str) -> None:
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("icmplan: error: "), err
    assert "Traceback" not in err


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


SHORT = (
    'name = "short"\nduration = 0.4\n[commands]\npoints = [[0, 0.2, 0, 0], [0.4, 0.2, 0, 0.3]]\n'
)


def subprocess_cli(*args: Any, cwd: Path | None = None) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    return subprocess.Popen(
        [sys.executable, "-m", "icmplan.cli", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=cwd,
    )


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


# --------------------------------------------------------------------------- item 5
def test_item5_interrupt_is_raised_again_after_a_solver_swallowed_it() -> None:
    """Inside CasADi the KeyboardInterrupt comes back as SystemError; the recorded signal makes
    the next safe point (the simulator's next step) raise it again."""
    from icmplan.errors import Interrupted, handle_interrupts, pending_interrupt

    class Swallowing:
        name = "swallowing"
        preview_steps = 0

        def reset(self, state: WheelState) -> None:
            self.k = 0

        def step(self, t: float, command: Any, state: WheelState, preview: Any = None) -> Any:
            self.k += 1
            if self.k == 3:
                try:
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(1.0)  # the handler raises here, as inside a solver callback
                except KeyboardInterrupt:
                    pass  # what CasADi does: the solve is aborted, the exception replaced
            return make_controller("raw", COB).step(t, command, state)

        def settings(self) -> dict[str, Any]:
            return {}

    with handle_interrupts():
        with pytest.raises(Interrupted) as info:
            simulate(COB, np.tile([0.2, 0.0, 0.0], (50, 1)), Swallowing())
        assert pending_interrupt() == signal.SIGTERM
    assert info.value.exit_code == 143
    assert pending_interrupt() is None  # the handlers are gone with the command


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_item5_signal_during_an_mpc_run_stops_cleanly(
    tmp_path: Path, sig: signal.Signals, code: int
) -> None:
    """SIGINT inside an MPC solve: traceback and exit 1 before; now one line, 130/143, and the
    earlier --out untouched."""
    scen = write(tmp_path / "long.toml", SHORT.replace("duration = 0.4", "duration = 600"))
    out = tmp_path / "run.npz"
    out.write_bytes(b"earlier result")
    proc = subprocess_cli("sim", scen, "--no-smooth", "--out", out, "--json", tmp_path / "s.json")
    time.sleep(7.0)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert err.strip().splitlines()[-1] == "icmplan: interrupted", err
    assert "Traceback" not in err
    assert out.read_bytes() == b"earlier result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.toml", "run.npz"]


# --------------------------------------------------------------------------- item 6
def test_item6_compare_interrupted_leaves_the_earlier_results(tmp_path: Path) -> None:
    from icmplan.report import run_compare

    scen = write(tmp_path / "long.toml", SHORT.replace("duration = 0.4", "duration = 600"))
    out = tmp_path / "res"
    run_compare(COB, write(tmp_path / "s.toml", SHORT), ["raw"], out, figures=False)
    before = snapshot(out)
    proc = subprocess_cli("compare", scen, "--controllers", "raw,mpc", "--out", out)
    time.sleep(9.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.toml", "res", "s.toml"]


def test_item6_compare_rerun_with_a_failure_leaves_nothing_stale(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A controller that fails on a rerun left its .npz and figures of the earlier run."""
    import icmplan.report as report

    scen = write(tmp_path / "s.toml", SHORT)
    out = tmp_path / "res"
    report.run_compare(COB, scen, ["raw", "pid"], out)
    assert (out / "pid.npz").exists()

    real = report.make_controller

    def broken(name: str, platform: Platform, **kw: Any) -> Any:
        ctrl = real(name, platform, **kw)
        if name == "pid":
            ctrl.step = lambda *a, **k: (_ for _ in ()).throw(RuntimeError("boom"))
        return ctrl

    monkeypatch.setattr(report, "make_controller", broken)
    result = report.run_compare(COB, scen, ["raw", "pid"], out)
    assert result.failures == {"pid": "RuntimeError: boom"}
    assert not (out / "pid.npz").exists()
    assert "FAILED pid" in (out / "table.txt").read_text()
    assert json.loads((out / "summary.json").read_text())["failed"] == {"pid": "RuntimeError: boom"}


def test_item6_compare_failing_while_writing_keeps_the_earlier_set(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import icmplan.plots as plots
    import icmplan.report as report

    scen = write(tmp_path / "s.toml", SHORT)
    out = tmp_path / "res"
    report.run_compare(COB, scen, ["raw"], out)
    before = snapshot(out)
    real = plots.save

    def failing(fig: Any, path: Any, **kw: Any) -> Any:
        if Path(path).name == "drive.png":
            raise InputError(f"{path}: cannot write figure (No space left on device)")
        return real(fig, path, **kw)

    monkeypatch.setattr(plots, "save", failing)
    with pytest.raises(InputError, match="No space"):
        report.run_compare(COB, scen, ["raw", "pid"], out)
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res", "s.toml"]


def test_item6_compare_keeps_other_files_and_respects_the_umask(tmp_path: Path) -> None:
    from icmplan.report import run_compare

    scen = write(tmp_path / "s.toml", SHORT)
    old = os.umask(0o022)
    try:
        run_compare(COB, scen, ["raw", "pid"], tmp_path, figures=False)
        run_compare(COB, scen, ["raw"], tmp_path, figures=False)
    finally:
        os.umask(old)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["raw.npz", "s.toml", "summary.json", "table.txt"]  # pid.npz: stale, gone
    for name in ("raw.npz", "summary.json", "table.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644


# --------------------------------------------------------------------------- item 7
def test_item7_output_equal_to_an_input_or_another_output(tmp_path: Path, capsys: Any) -> None:
    victim = write(tmp_path / "victim.csv", "t,vx,vy,omega\n0,0.1,0,0\n0.2,0.1,0,0\n")
    text = victim.read_text()
    one_line_error(*cli(capsys, "sim", victim, "--controller", "raw", "--out", victim))
    assert victim.read_text() == text
    x = tmp_path / "x"
    one_line_error(*cli(capsys, "sim", victim, "--controller", "raw", "--out", x, "--json", x))
    assert not x.exists()


def test_item7_scenario_name_never_chooses_a_path_outside_out(
    tmp_path: Path, capsys: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from icmplan.scenario import safe_name

    assert safe_name("../x") == "_x" and safe_name("/etc/passwd") == "_etc_passwd"
    assert safe_name("..") == "scenario" and safe_name("slalom") == "slalom"
    work = tmp_path / "work"
    work.mkdir()
    write(work / "s.toml", SHORT.replace('"short"', '"../escaped"'))
    monkeypatch.chdir(work)
    code, err = cli(capsys, "compare", "s.toml", "--controllers", "raw", "--no-smooth")
    assert code == 0, err
    assert not (tmp_path / "escaped").exists()
    assert [p.name for p in (work / "out").iterdir()] == ["_escaped"]


def test_item7_disk_full_on_json_keeps_the_earlier_out(
    tmp_path: Path, capsys: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    import icmplan.runfile as runfile

    scen = write(tmp_path / "s.toml", SHORT)
    out = tmp_path / "run.npz"
    out.write_bytes(b"earlier result")

    def full(summary: Any) -> Any:
        def write_it(f: Any) -> None:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        return write_it

    monkeypatch.setattr(runfile, "summary_writer", full)
    args = ("sim", scen, "--controller", "raw", "--out", out, "--json", tmp_path / "s.json")
    one_line_error(*cli(capsys, *args))
    assert out.read_bytes() == b"earlier result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz", "s.toml"]


def test_item7_outputs_respect_the_umask(tmp_path: Path, capsys: Any) -> None:
    scen = write(tmp_path / "s.toml", SHORT)
    out, js = tmp_path / "run.npz", tmp_path / "s.json"
    out.write_bytes(b"x")
    out.chmod(0o640)
    old = os.umask(0o002)
    try:
        code, err = cli(capsys, "sim", scen, "--controller", "raw", "--out", out, "--json", js)
    finally:
        os.umask(old)
    assert code == 0, err
    assert out.stat().st_mode & 0o777 == 0o664 and js.stat().st_mode & 0o777 == 0o664


# --------------------------------------------------------------------------- item 8
TOML_CASES = {
    "negative_seed": SHORT + "[commands.noise]\nstd = [0.01, 0, 0]\nseed = -1\n",
    "duration_1e300": SHORT.replace("duration = 0.4", "duration = 1e300"),
    "duration_1e8": SHORT.replace("duration = 0.4", "duration = 1e8"),
    "goal_1e300": "[poses]\nstart = [0, 0, 0]\ngoal = [1e300, 0, 0]\n",
    # item 9
    "period_1e-320": SHORT
    + '[[commands.sine]]\nchannel = "vx"\namplitude = 0.1\nperiod = 1e-320\n',
    "amplitude_1.7e308": SHORT
    + '[[commands.sine]]\nchannel = "vx"\namplitude = 1.7e308\nperiod = 1.0\n'
    + '[[commands.sine]]\nchannel = "vx"\namplitude = 1.7e308\nperiod = 1.0\n',
    "initial_steer_1e300": "initial_steer = 1e300\n" + SHORT,
}


@pytest.mark.parametrize("case", sorted(TOML_CASES))
def test_item8_9_bad_scenarios_are_one_line_and_exit_2(
    tmp_path: Path, capsys: Any, case: str
) -> None:
    scen = write(tmp_path / f"{case}.toml", TOML_CASES[case])
    command = "plan" if "goal" in case else "sim"
    args = [command, scen] + (["--controller", "raw"] if command == "sim" else [])
    code, err = cli(capsys, *args)
    one_line_error(code, err)
    assert str(scen) in err


def test_item8_csv_with_a_huge_last_time(tmp_path: Path, capsys: Any) -> None:
    """Nanosecond timestamps give times of 1e18; 1e300 overflowed the allocation."""
    for last in ("1e300", "1.7e18"):
        f = write(tmp_path / "ns.csv", f"t,vx,vy,omega\n0,0.1,0,0\n{last},0.1,0,0\n")
        code, err = cli(capsys, "sim", f, "--controller", "raw")
        one_line_error(code, err)
        assert "duration" in err


def test_item8_control_rate_1e9(tmp_path: Path, capsys: Any) -> None:
    text = COB.to_toml().replace("control_rate = 50.0", "control_rate = 1e9")
    plat = write(tmp_path / "fast.toml", text)
    scen = write(tmp_path / "s.toml", SHORT)
    one_line_error(*cli(capsys, "sim", scen, "--controller", "raw", "--platform", plat))


def test_item8_a_npy_file_as_reference(tmp_path: Path, capsys: Any) -> None:
    ref = tmp_path / "plan.npy"
    np.save(ref, np.zeros((3, 3)))
    scen = write(tmp_path / "s.toml", SHORT)
    code, err = cli(capsys, "sim", scen, "--reference", ref)
    one_line_error(code, err)
    assert "not a run file" in err


def test_item8_a_text_file_as_reference(tmp_path: Path, capsys: Any) -> None:
    """Bytes numpy does not know: it guesses a pickle; the error says what the file is not."""
    ref = write(tmp_path / "plan.npz", "not an archive\n")
    scen = write(tmp_path / "s.toml", SHORT)
    code, err = cli(capsys, "sim", scen, "--reference", ref)
    one_line_error(code, err)
    assert "not a run file (not an NPZ archive)" in err and "pickle" not in err


def test_item8_an_output_name_without_a_run_file_suffix(tmp_path: Path, capsys: Any) -> None:
    """``--out x.txt`` once wrote an NPZ under that name; now it is refused before the run."""
    scen = write(tmp_path / "s.toml", SHORT)
    for cmd in ("sim", "plan"):
        out = tmp_path / f"{cmd}.txt"
        code, err = cli(capsys, cmd, scen, "--out", out)
        one_line_error(code, err)
        assert ".npz, or .mcap" in err and not out.exists()


def test_item8_a_cache_directory_that_cannot_be_made(tmp_path: Path, capsys: Any) -> None:
    """An explicit ``--cache`` that cannot be written is refused before the plan (it was
    skipped silently: every run then built its solvers again)."""
    blocker = write(tmp_path / "file", "")
    scen = write(tmp_path / "s.toml", SHORT)
    code, err = cli(capsys, "plan", scen, "--cache", blocker / "sub")
    one_line_error(code, err)
    assert "--cache: cannot create" in err


def test_item8_coincident_contact_points(tmp_path: Path, capsys: Any) -> None:
    """Axes 44 mm apart, offsets 22 mm, initial angles ±pi/2: LinAlgError from pid.reset."""
    p = Platform(
        "touching",
        (Wheel("a", 0.022, 0.0, 0.05, 0.022), Wheel("b", -0.022, 0.0, 0.05, 0.022)),
        COB.limits,
    )
    plat = write(tmp_path / "touching.toml", p.to_toml())
    scen = write(
        tmp_path / "s.toml", "initial_steer = [-1.5707963267948966, 1.5707963267948966]\n" + SHORT
    )
    code, err = cli(capsys, "sim", scen, "--controller", "pid", "--platform", plat)
    one_line_error(code, err)
    assert "contact points" in err
    # Met during a run (not at the start), the least-squares fit no longer fails either.
    twist, res = __import__("icmplan").estimate_twist(p, [-np.pi / 2, np.pi / 2], [0.1, 0.1])
    assert np.all(np.isfinite(twist)) and np.isfinite(res)


# --------------------------------------------------------------------------- item 9
def test_item9_csv_with_only_negative_times(tmp_path: Path, capsys: Any) -> None:
    f = write(tmp_path / "neg.csv", "t,vx,vy,omega\n-2,0.1,0,0\n-1,0.1,0,0\n")
    one_line_error(*cli(capsys, "sim", f, "--controller", "raw"))


def _plan_file(tmp_path: Path, p: Platform, name: str, twist: np.ndarray) -> Path:
    from icmplan.runfile import Run

    n, w = len(twist), p.n_wheels
    z = np.zeros((n, w))
    run = Run(
        t=np.arange(n) * p.dt, cmd=twist, twist=twist, icm=np.zeros((n, 3)), steer=z,
        steer_rate=z, steer_accel=z, wheel_speed=z, wheel_accel=z, pose=np.zeros((n, 3)),
        slip=np.zeros(n), mode=np.zeros(n, dtype=int), solve_ms=np.zeros(n),
        meta={"dt": p.dt, "limits": {}, "platform": p.to_dict()},
    )  # fmt: skip
    path = tmp_path / name
    run.save(path)
    return path


def test_item9_reference_at_another_rate_or_with_nan(tmp_path: Path, capsys: Any) -> None:
    scen = write(tmp_path / "s.toml", SHORT)
    fast = write(tmp_path / "fast.toml", COB.to_toml().replace("50.0", "100.0"))
    ref = _plan_file(tmp_path, COB, "plan50.npz", np.tile([0.2, 0.0, 0.0], (20, 1)))
    code, err = cli(capsys, "sim", scen, "--reference", ref, "--platform", fast)
    one_line_error(code, err)
    assert "50 Hz" in err and "100 Hz" in err
    twist = np.tile([0.2, 0.0, 0.0], (20, 1))
    twist[7, 2] = np.nan
    ref = _plan_file(tmp_path, COB, "plan_nan.npz", twist)
    code, err = cli(capsys, "sim", scen, "--reference", ref)
    one_line_error(code, err)
    assert "row 7" in err


def test_item9_geometry_at_1e154_and_strict_json(tmp_path: Path, capsys: Any) -> None:
    from icmplan.runfile import write_summary_json

    text = COB.to_toml().replace("x = 0.235", "x = 1e154", 1)
    plat = write(tmp_path / "huge.toml", text)
    scen = write(tmp_path / "s.toml", SHORT)
    code, err = cli(capsys, "sim", scen, "--controller", "raw", "--platform", plat)
    one_line_error(code, err)
    assert "'x'" in err
    js = tmp_path / "s.json"
    write_summary_json({"a": math.nan, "b": [1.0, math.inf]}, js)

    def reject(token: str) -> None:
        raise ValueError(token)

    assert json.loads(js.read_text(), parse_constant=reject) == {"a": None, "b": [1.0, None]}


# --------------------------------------------------------------------------- item 10
_KIN = st.sampled_from(["twist_to_icm", "icm_to_twist", "wheel_setpoints", "estimate_twist"])


@settings(max_examples=200, deadline=None)
@given(
    fn=_KIN,
    seed=st.integers(0, 2**32 - 1),
    bad=st.sampled_from([math.nan, math.inf, -math.inf]),
    lead=st.sampled_from([(), (1,), (5,), (2, 3)]),
)
def test_item10_property_kinematics_rejects_nan_and_inf(
    fn: str, seed: int, bad: float, lead: tuple[int, ...]
) -> None:
    import icmplan.kinematics as kin

    rng = np.random.default_rng(seed)
    w = COB.n_wheels
    a3 = rng.normal(size=(*lead, 3))
    aw = rng.normal(size=(*lead, w))
    which = int(rng.integers(0, 2))
    target = a3 if (fn in ("twist_to_icm", "icm_to_twist") or which == 0) else aw
    if fn == "estimate_twist":
        target = aw if which == 0 else aw.copy()
    target.flat[int(rng.integers(0, target.size))] = bad
    calls = {
        "twist_to_icm": lambda: kin.twist_to_icm(a3, COB.d_max),
        "icm_to_twist": lambda: kin.icm_to_twist(a3, COB.d_max),
        "wheel_setpoints": lambda: kin.wheel_setpoints(COB, a3, aw),
        "estimate_twist": lambda: kin.estimate_twist(COB, aw, target if which else aw),
    }
    with pytest.raises(InputError, match="NaN or infinite"):
        calls[fn]()


@settings(max_examples=100, deadline=None)
@given(
    d_max=st.sampled_from([0.0, -1.0, math.nan, math.inf]),
    n=st.integers(1, 8).filter(lambda n: n not in (1, 4)),
    scale=st.floats(1e150, 1e300),
)
def test_item10_property_d_max_wheel_count_and_overflow(d_max: float, n: int, scale: float) -> None:
    import icmplan.kinematics as kin

    with pytest.raises(InputError, match="d_max"):
        kin.twist_to_icm([0.1, 0.0, 0.0], d_max)
    with pytest.raises(InputError, match="d_max"):
        kin.icm_to_twist([0.1, 0.0, 0.0], d_max)
    with pytest.raises(InputError, match="one per wheel"):
        kin.wheel_setpoints(COB, [0.1, 0.0, 0.0], np.zeros(n))
    with pytest.raises(InputError, match="one per wheel"):
        kin.estimate_twist(COB, np.zeros(n), np.zeros(n))
    icm = kin.twist_to_icm([scale, scale, 0.0], 1.0)  # rho by hypot: no overflow to inf
    assert np.isfinite(icm[0]) and icm[0] == pytest.approx(math.sqrt(2) * scale)


def test_item10_casadi_symbols_still_pass() -> None:
    import casadi as ca

    import icmplan.kinematics as kin

    x = ca.SX.sym("x", 3)
    s = ca.SX.sym("s", COB.n_wheels)
    icm = kin.twist_to_icm(x, COB.d_max)
    _, speed = kin.wheel_setpoints(COB, icm, s)
    f = ca.Function("f", [x, s], [kin.icm_to_twist(icm, COB.d_max), speed])
    out = f([0.3, 0.1, 0.2], np.zeros(4))
    np.testing.assert_allclose(np.asarray(out[0]).ravel(), [0.3, 0.1, 0.2], atol=1e-12)
    mx = ca.MX.sym("m", 3)
    assert isinstance(kin.twist_to_icm(mx, COB.d_max), ca.MX)


def test_item10_wheels_closer_than_1mm() -> None:
    with pytest.raises(InputError, match="coincident steering axes"):
        Platform("close", (Wheel("a", 0.0, 0.0, 0.05), Wheel("b", 1.4e-6, 0.0, 0.05)), COB.limits)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"w_track": -1.0}, "w_track"),
        ({"w_track": math.nan}, "w_track"),
        ({"w_lateral": math.inf}, "w_lateral"),
        ({"options": {"ipopt.no_such_option": 1}}, "option"),
    ],
)
def test_item10_mpc_settings(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(InputError, match=match) as info:
        make_controller("mpc", COB, **kw)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------- item 11
def test_item11_messages_that_misled(tmp_path: Path, capsys: Any) -> None:
    bom = tmp_path / "bom.csv"
    bom.write_bytes("t,vx,vy,omega\n0,0.1,0,0\n0.2,0.1,0,0\n".encode("utf-8-sig"))
    code, err = cli(capsys, "sim", bom, "--controller", "raw", "--no-smooth")
    assert code == 0, err
    folder = tmp_path / "x.csv"
    folder.mkdir()
    code, err = cli(capsys, "sim", folder, "--controller", "raw")
    one_line_error(code, err)
    assert "is a directory" in err
    scen = write(tmp_path / "three.toml", "initial_steer = [0.1, 0.2, 0.3]\n" + SHORT)
    code, err = cli(capsys, "sim", scen, "--controller", "raw")
    one_line_error(code, err)
    assert str(scen) in err and "initial_steer" in err


def _braked_peak(rate: np.ndarray, accel: np.ndarray, jerk: float, amax: float, dt: float):
    """The largest |rate| on the way to zero acceleration, braking at the jerk limit."""
    r, a = rate.copy(), accel.copy()
    peak = np.abs(r)
    for _ in range(int(2 * amax / (jerk * dt)) + 2):
        a = np.where(a > 0, np.maximum(a - jerk * dt, 0.0), np.minimum(a + jerk * dt, 0.0))
        r = r + a * dt
        peak = np.maximum(peak, np.abs(r))
    return peak


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_the_jerk_clip_keeps_room_to_brake(seed: int) -> None:
    """With the jerk windows, a clipped setpoint leaves the wheel a way to bring its steering
    acceleration to zero at the jerk limit without passing the rate limit (checked here for
    the steering; the drive's speed goes through the same window code), from any state that
    had one: else no later setpoint is within every
    limit, and the MPC's jerk-limited OCP has no feasible point (notes/mpc.md, tenth
    session). Candidates ask for the full acceleration toward the bound."""
    rng = np.random.default_rng(seed)
    lim, dt, w = COB.limits, COB.dt, COB.n_wheels
    accel = rng.uniform(-1, 1, w) * lim.steer_accel
    rate = rng.uniform(-1, 1, w) * lim.steer_rate
    ok = _braked_peak(rate, accel, lim.steer_jerk, lim.steer_accel, dt) <= lim.steer_rate
    rate[~ok] *= 0.5 * rng.random()
    accel[~ok] = 0.0  # a state with room to brake
    state = WheelState(np.zeros(w), rate, np.zeros(w), np.zeros(w))
    want = np.sign(rng.normal(size=w)) * lim.steer_accel
    steer = (rate + want * dt) * dt
    s, _ = clip_setpoints(COB, state, steer, np.zeros(w), steer_accel=accel)
    r1 = (s - state.steer) / dt
    a1 = (r1 - rate) / dt
    peak = _braked_peak(r1, a1, lim.steer_jerk, lim.steer_accel, dt)
    assert np.all(peak <= lim.steer_rate * (1 + 1e-9)), (rate, accel, r1, a1, peak)
