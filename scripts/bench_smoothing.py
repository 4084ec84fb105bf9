"""Cost and slip of the Ruckig wheel-setpoint smoothing (icmplan.smoothing), Care-O-bot 3.

Prints

* the wall time of one ``RuckigSmoother.step`` (all 4 wheels: 8 DoFs together), median and
  95th percentile over the steps of a run, each the median over repeats, for every
  synchronisation choice (and the split grouping: steering and drive in two instances);
* the slip that smoothing adds, open loop: setpoint streams made with
  ``kinematics.wheel_setpoints`` from smooth ICM trajectories (a slalom, a 90° turn and a turn
  onto the spot, each with a low-passed command) and from the bundled scenarios' commands
  (raw, and low-passed in Cartesian and in spherical ICM space); slip = least-squares residual
  of ``estimate_twist`` of the smoothed setpoints minus that of the raw ones, mm/s, mean over
  the steps and max;
* the same in closed loop (``icmplan.sim.simulate`` on every bundled command scenario):
  ``slip_rms`` of the run with smoothing minus without, mean and max over scenarios, with the
  number of limit violations, for the ``pid`` and ``spherical`` controllers (``--mpc`` adds
  the MPC, which takes minutes).

``--quick`` is a smoke run (a few seconds): one repeat, the synthetic streams only.

    MPLBACKEND=Agg python scripts/bench_smoothing.py [--quick] [--repeats R] [--mpc]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import ruckig

from icmplan import Platform, estimate_twist, twist_to_icm, wheel_setpoints
from icmplan.controllers import Mode, Setpoint, WheelState, make_controller
from icmplan.kinematics import clamp_command
from icmplan.runfile import summarize
from icmplan.scenario import load_scenario
from icmplan.sim import simulate
from icmplan.smoothing import RuckigSmoother, SmoothingSettings

ROOT = Path(__file__).resolve().parents[1]

#: (label, settings) compared throughout; "none" is one Ruckig instance per DoF.
CHOICES: list[tuple[str, SmoothingSettings]] = [
    ("time", SmoothingSettings(synchronize="time")),
    ("phase", SmoothingSettings(synchronize="phase")),
    ("time_if_necessary", SmoothingSettings(synchronize="time_if_necessary")),
    ("none", SmoothingSettings(synchronize="none")),
    ("time, split", SmoothingSettings(synchronize="time", grouping="split")),
]


# --------------------------------------------------------------------------- streams
def lowpass(x: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """First-order low-pass of the rows of ``x`` (n, 3), from zero."""
    out = np.empty_like(x)
    y = np.zeros(x.shape[1])
    a = dt / (tau + dt)
    for k in range(len(x)):
        y = y + a * (x[k] - y)
        out[k] = y
    return out


def lowpass_icm(cmd: np.ndarray, platform: Platform, tau: float) -> np.ndarray:
    """Commands low-passed in spherical ICM space (phi unwrapped, held at standstill)."""
    icm = np.asarray(twist_to_icm(cmd, platform.d_max))
    out = np.empty_like(icm)
    y = np.zeros(3)
    a = platform.dt / (tau + platform.dt)
    for k in range(len(icm)):
        q = icm[k].copy()
        if q[0] < 1e-9:
            q[1:] = y[1:]
        q[1] = y[1] + (q[1] - y[1] + np.pi) % (2 * np.pi) - np.pi
        y = y + a * (q - y)
        out[k] = y
    return out


def setpoints(platform: Platform, icms: np.ndarray, steer0: Any = None) -> tuple[Any, Any]:
    """Wheel setpoints of an ICM sequence, each branch chosen against the previous row."""
    s = np.zeros(platform.n_wheels) if steer0 is None else np.asarray(steer0, dtype=float)
    s = np.broadcast_to(s, (platform.n_wheels,)).copy()
    rows_s, rows_v = [], []
    for q in icms:
        s, v = wheel_setpoints(platform, q, s)
        rows_s.append(s)
        rows_v.append(v)
    return np.array(rows_s), np.array(rows_v)


def synthetic_streams(platform: Platform) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    dt, d = platform.dt, platform.d_max
    t = np.arange(1, round(14 / dt) + 1) * dt
    slalom = np.stack(
        [0.4 * np.clip(t, 0, 1), 0 * t, 0.6 * np.sin(2 * np.pi * (t - 1) / 6) * (t > 1)], -1
    )
    t = np.arange(1, round(7 / dt) + 1) * dt
    ramp = np.clip(t / 0.5, 0, 1)[:, None]
    turn90 = np.where((t < 3)[:, None], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0]) * ramp
    spot = np.where((t < 3)[:, None], [0.4, 0.0, 0.0], [0.0, 0.0, 1.2]) * ramp
    return {
        "slalom, lp": setpoints(platform, twist_to_icm(lowpass(slalom, dt, 0.2), d)),
        "turn 90°, lp": setpoints(platform, twist_to_icm(lowpass(turn90, dt, 0.3), d)),
        "turn 90°, lp icm": setpoints(platform, lowpass_icm(turn90, platform, 0.3)),
        "onto the spot, lp": setpoints(platform, twist_to_icm(lowpass(spot, dt, 0.3), d)),
    }


def scenario_commands(platform: Platform) -> list[tuple[str, np.ndarray, Any]]:
    out = []
    for path in sorted((ROOT / "problems").glob("*")):
        sc = load_scenario(path)
        if sc.is_pose_task:
            continue
        _, cmd = sc.sample(platform.dt)
        cmd, _ = clamp_command(platform, cmd)
        out.append((sc.name, cmd, sc.initial_steer))
    return out


def scenario_streams(platform: Platform) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    d = platform.d_max
    out = {}
    for name, cmd, steer0 in scenario_commands(platform):
        out[f"{name}, raw"] = setpoints(platform, twist_to_icm(cmd, d), steer0)
        out[f"{name}, lp"] = setpoints(
            platform, twist_to_icm(lowpass(cmd, platform.dt, 0.3), d), steer0
        )
        out[f"{name}, lp icm"] = setpoints(platform, lowpass_icm(cmd, platform, 0.3), steer0)
    return out


# --------------------------------------------------------------------------- measuring
def smooth(
    platform: Platform, steer: np.ndarray, speed: np.ndarray, settings: SmoothingSettings
) -> tuple[np.ndarray, np.ndarray, RuckigSmoother]:
    """The smoothed stream, from rest at the first row's angles."""
    sm = RuckigSmoother(platform, settings)
    state = WheelState.at_rest(platform, steer[0])
    sm.reset(state)
    icm = np.zeros(3)
    out = [sm.step(Setpoint(steer[k], speed[k], icm, Mode.OTHER), state) for k in range(len(steer))]
    return np.array([o.steer for o in out]), np.array([o.speed for o in out]), sm


def timing(
    platform: Platform, streams: dict[str, tuple[np.ndarray, np.ndarray]], repeats: int
) -> None:
    steer = np.vstack([s for s, _ in streams.values()])
    speed = np.vstack([v for _, v in streams.values()])
    print(
        f"Time per control step, all {platform.n_wheels} wheels together "
        f"({2 * platform.n_wheels} DoFs), {len(steer)} steps of the streams below, "
        f"median over {repeats} repeat(s):"
    )
    print(f"  {'synchronize':22s} {'median ms':>10s} {'p95 ms':>8s}")
    for label, cfg in CHOICES:
        med, p95 = [], []
        for _ in range(repeats):
            _, _, sm = smooth(platform, steer, speed, cfg)
            ms = sm.stats.step_ms
            med.append(float(np.median(ms)))
            p95.append(float(np.percentile(ms, 95)))
        print(f"  {label:22s} {statistics.median(med):10.4f} {statistics.median(p95):8.4f}")
    print()


def open_loop(platform: Platform, streams: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    labels = [label for label, _ in CHOICES]
    print(
        "Slip added by smoothing, open loop (estimate_twist residual, smoothed minus raw), "
        "mm/s, mean / max over the steps:"
    )
    print(f"  {'stream':30s}" + "".join(f"{lab:>18s}" for lab in labels))
    totals: dict[str, list[tuple[float, float]]] = {lab: [] for lab in labels}
    for name, (steer, speed) in streams.items():
        _, raw = estimate_twist(platform, steer, speed)
        row = f"  {name:30s}"
        for label, cfg in CHOICES:
            s, v, sm = smooth(platform, steer, speed, cfg)
            _, res = estimate_twist(platform, s, v)
            added = (res - raw) * 1e3
            totals[label].append((float(np.mean(added)), float(np.max(added))))
            row += f"{np.mean(added):10.2f} /{np.max(added):6.1f}"
            assert sm.stats.fallbacks == 0, (name, label, sm.stats)
        print(row)
    row = f"  {'all streams':30s}"
    for label in labels:
        a = np.array(totals[label])
        row += f"{a[:, 0].mean():10.2f} /{a[:, 1].max():6.1f}"
    print(row)
    print()


def closed_loop(platform: Platform, controllers: list[str], scenarios: list[Any]) -> None:
    picks = [c for c in CHOICES if c[0] in ("time", "none", "time, split")]
    print(
        "Closed loop (sim.simulate, every bundled command scenario): slip_rms with smoothing "
        "minus without, mm/s, mean / max over scenarios; violations without -> with:"
    )
    print(f"  {'controller':12s}{'slip_rms off':>14s}" + "".join(f"{lab:>26s}" for lab, _ in picks))
    for ctrl in controllers:
        base = {}
        viol_off = 0
        for name, cmd, steer0 in scenarios:
            s = summarize(
                simulate(platform, cmd, make_controller(ctrl, platform), initial_steer=steer0)
            )
            base[name] = s["slip_rms"]
            viol_off += s["violations"]
        row = f"  {ctrl:12s}{np.mean(list(base.values())) * 1e3:14.2f}"
        for _, cfg in picks:
            added, viol = [], 0
            for name, cmd, steer0 in scenarios:
                run = simulate(
                    platform,
                    cmd,
                    make_controller(ctrl, platform),
                    initial_steer=steer0,
                    smoother=RuckigSmoother(platform, cfg),
                )
                s = summarize(run)
                added.append((s["slip_rms"] - base[name]) * 1e3)
                viol += s["violations"]
            row += f"{np.mean(added):9.2f} /{np.max(added):6.2f}  ({viol_off:3d}->{viol:d})"
        print(row)
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: a few seconds")
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats (default 5)")
    ap.add_argument("--mpc", action="store_true", help="include the MPC in the closed loop")
    args = ap.parse_args()
    platform = Platform.care_o_bot_3()
    repeats = 1 if args.quick else max(1, args.repeats)
    print(
        f"Ruckig smoothing: {platform.name}, {platform.n_wheels} wheels, "
        f"dt = {platform.dt:g} s, ruckig {getattr(ruckig, '__version__', '0.19')}, "
        f"defaults {SmoothingSettings()}"
    )
    print()
    t0 = time.perf_counter()
    streams = synthetic_streams(platform)
    if not args.quick:
        streams.update(scenario_streams(platform))
    timing(platform, streams, repeats)
    open_loop(platform, streams)
    if not args.quick:
        ctrls = ["pid", "spherical", *(["mpc"] if args.mpc else [])]
        closed_loop(platform, ctrls, scenario_commands(platform))
    print(f"({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
