"""Cost and slip of the Ruckig wheel-setpoint smoothing (icmplan.smoothing), Care-O-bot 3.

Prints

* the wall time of one ``RuckigSmoother.step`` (all 4 wheels: 8 DoFs together), median and
  95th percentile over the steps of a run, each the median over repeats, for every
  synchronisation choice, the split grouping (steering and drive in two instances) and the
  default without its at-rest plan;
* the slip that smoothing adds, open loop: setpoint streams made with
  ``kinematics.wheel_setpoints`` from smooth ICM trajectories (a slalom, a 90° turn and a turn
  onto the spot, each with a low-passed command) and from the bundled scenarios' commands
  (raw, and low-passed in Cartesian and in spherical ICM space); slip = least-squares residual
  of ``estimate_twist`` of the smoothed setpoints minus that of the raw ones, mm/s, mean over
  the steps and max;
* per controller (``pid`` and ``spherical``; ``--mpc`` adds the MPC, which takes many
  minutes), on every bundled command scenario: its own setpoints (the run without smoothing)
  smoothed open loop, and the closed loop (``icmplan.sim.simulate``): ``slip_rms`` of the run
  with smoothing minus without, mean and max over scenarios, with the limit violations and
  the change of ``tracking_rms``.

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
    ("time, no rest plan", SmoothingSettings(synchronize="time", rest_plan=False)),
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
    """Smooth ICM trajectories (names start with "S:"), low-passed in twist or ICM space."""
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
        "S: slalom, lp": setpoints(platform, twist_to_icm(lowpass(slalom, dt, 0.2), d)),
        "S: turn 90°, lp": setpoints(platform, twist_to_icm(lowpass(turn90, dt, 0.3), d)),
        "S: turn 90°, lp icm": setpoints(platform, lowpass_icm(turn90, platform, 0.3)),
        "S: onto the spot, lp": setpoints(platform, twist_to_icm(lowpass(spot, dt, 0.3), d)),
    }


def scenario_commands(platform: Platform) -> list[tuple[str, np.ndarray, Any]]:
    out = []
    for path in sorted((ROOT / "problems").glob("*")):
        if not path.is_file():  # problems/sweeps/
            continue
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
    print(f"  {'stream':30s}" + "".join(f"{lab:>20s}" for lab in labels))
    totals: dict[str, list[tuple[float, float]]] = {lab: [] for lab in labels}
    for name, (steer, speed) in streams.items():
        _, raw = estimate_twist(platform, steer, speed)
        row = f"  {name:30s}"
        for label, cfg in CHOICES:
            s, v, sm = smooth(platform, steer, speed, cfg)
            _, res = estimate_twist(platform, s, v)
            added = (res - raw) * 1e3
            totals[label].append((float(np.mean(added)), float(np.max(added))))
            row += f"{np.mean(added):12.2f} /{np.max(added):6.1f}"
            assert sm.stats.fallbacks == 0, (name, label, sm.stats)
        print(row)
    row = f"  {'all streams':30s}"
    for label in labels:
        a = np.array(totals[label])
        row += f"{a[:, 0].mean():12.2f} /{a[:, 1].max():6.1f}"
    print(row)
    print()


def controller(name: str, platform: Platform) -> Any:
    # The MPC with a generous budget: its optimiser's own output every step, not the PID
    # fallback it takes when a solve overruns the period (which depends on the machine).
    return make_controller(name, platform, **({"budget_ms": 1000.0} if name == "mpc" else {}))


def closed_loop(platform: Platform, controllers: list[str], scenarios: list[Any]) -> None:
    """Per controller: its own setpoints (run without smoothing) smoothed open loop, and the
    closed loop with smoothing against without."""
    picks = [c for c in CHOICES if c[0] in ("time", "none", "time, split", "time, no rest plan")]
    head = "".join(f"{lab:>24s}" for lab, _ in picks)
    print(
        "Each controller on every bundled command scenario (sim.simulate), mm/s, mean / max "
        "over scenarios:"
    )
    print(
        "  open: its setpoints from the run without smoothing, smoothed; mean over the steps of "
        "the slip added"
    )
    print(
        "  closed: slip_rms of the run with smoothing minus without; [violations without -> "
        "with, tracking_rms added m/s]"
    )
    print(f"  {'controller':18s}" + head)
    for ctrl in controllers:
        base = {}
        viol_off = 0
        track_off = {}
        open_rows: dict[str, list[tuple[float, float]]] = {lab: [] for lab, _ in picks}
        for name, cmd, steer0 in scenarios:
            run0 = simulate(platform, cmd, controller(ctrl, platform), initial_steer=steer0)
            s = summarize(run0)
            base[name] = s["slip_rms"]
            track_off[name] = s["tracking_rms"]
            viol_off += s["violations"]
            _, raw = estimate_twist(platform, run0.steer, run0.wheel_speed)
            for lab, cfg in picks:
                sm = RuckigSmoother(platform, cfg)
                state = WheelState.at_rest(platform, 0.0 if steer0 is None else steer0)
                sm.reset(state)
                icm = np.zeros(3)
                outs = [
                    sm.step(Setpoint(run0.steer[k], run0.wheel_speed[k], icm), state)
                    for k in range(len(cmd))
                ]
                _, res = estimate_twist(
                    platform, np.array([o.steer for o in outs]), np.array([o.speed for o in outs])
                )
                added = (res - raw) * 1e3
                open_rows[lab].append((float(np.mean(added)), float(np.max(added))))
        row = f"  {ctrl + ', open':18s}"
        for lab, _ in picks:
            a = np.array(open_rows[lab])
            row += f"{a[:, 0].mean():14.2f} /{a[:, 1].max():7.1f}"
        print(row)
        row = f"  {ctrl + ', closed':18s}"
        extra = []
        for _, cfg in picks:
            added, viol, track = [], 0, []
            for name, cmd, steer0 in scenarios:
                run = simulate(
                    platform,
                    cmd,
                    controller(ctrl, platform),
                    initial_steer=steer0,
                    smoother=RuckigSmoother(platform, cfg),
                )
                s = summarize(run)
                added.append((s["slip_rms"] - base[name]) * 1e3)
                track.append(s["tracking_rms"] - track_off[name])
                viol += s["violations"]
            row += f"{np.mean(added):14.2f} /{np.max(added):7.2f}"
            extra.append(f"[{viol_off}->{viol}, {np.mean(track):+.3f}]")
        print(row)
        print(f"  {'':18s}" + "".join(f"{x:>24s}" for x in extra))
        print(f"  {'':18s}(slip_rms without smoothing: {np.mean(list(base.values())) * 1e3:.2f})")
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
