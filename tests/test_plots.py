"""Figures: each draws the expected axes, lines, limits and labels from small synthetic runs.

No image comparison: the tests read the artists back from the ``Figure`` objects.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.figure import Figure

from icmplan import InputError, Platform, plots
from icmplan.kinematics import (
    estimate_twist,
    icm_to_twist,
    integrate_poses,
    twist_to_icm,
    wheel_setpoints,
)

COB = Platform.care_o_bot_3()


@dataclass(frozen=True)
class SyntheticRun:
    """The run-file arrays of SPEC §7, built from the kinematics without a simulator."""

    t: np.ndarray
    cmd: np.ndarray
    twist: np.ndarray
    icm: np.ndarray
    steer: np.ndarray
    steer_rate: np.ndarray
    steer_accel: np.ndarray
    wheel_speed: np.ndarray
    wheel_accel: np.ndarray
    pose: np.ndarray
    slip: np.ndarray
    mode: np.ndarray
    solve_ms: np.ndarray
    meta: Any = field(default_factory=dict)


def synthetic_run(
    cmd: np.ndarray, name: str = "raw", platform: Platform = COB, scenario: str = "synthetic"
) -> SyntheticRun:
    """The command mapped straight to wheel setpoints (a raw controller with ideal wheels)."""
    dt = platform.dt
    n = len(cmd)
    icm = np.asarray(twist_to_icm(cmd, platform.d_max))
    steer = np.zeros((n, platform.n_wheels))
    speed = np.zeros_like(steer)
    s = np.zeros(platform.n_wheels)
    for k in range(n):
        s, v = wheel_setpoints(platform, icm[k], s)
        steer[k], speed[k] = s, v
    rate = np.diff(np.vstack([np.zeros((1, platform.n_wheels)), steer]), axis=0) / dt
    accel = np.diff(np.vstack([np.zeros((1, platform.n_wheels)), rate]), axis=0) / dt
    waccel = np.diff(np.vstack([np.zeros((1, platform.n_wheels)), speed]), axis=0) / dt
    twist, slip = estimate_twist(platform, steer, speed)
    return SyntheticRun(
        t=np.arange(n) * dt,
        cmd=cmd,
        twist=twist,
        icm=icm,
        steer=steer,
        steer_rate=rate,
        steer_accel=accel,
        wheel_speed=speed,
        wheel_accel=waccel,
        pose=integrate_poses(twist, dt),
        slip=slip,
        mode=np.full(n, 2),
        solve_ms=np.zeros(n),
        meta={"controller": {"name": name, "settings": {}}, "scenario": scenario},
    )


def slalom(n: int = 150, dt: float = 0.02) -> np.ndarray:
    """Forward at 0.4 m/s, omega = 0.6·sin: omega crosses zero (the planar ICM diverges)."""
    t = np.arange(n) * dt
    return np.stack([np.full(n, 0.4), np.zeros(n), 0.6 * np.sin(2 * np.pi * t / 1.5)], axis=-1)


def step_turn(n: int = 100) -> np.ndarray:
    """Forward, then a step to sideways: every wheel's steering jumps (a raw rate spike)."""
    cmd = np.zeros((n, 3))
    cmd[10:50, 0] = 0.3
    cmd[50:, 1] = 0.3
    return cmd


@pytest.fixture(scope="module")
def runs() -> list[SyntheticRun]:
    return [synthetic_run(slalom(), "raw"), synthetic_run(step_turn(), "spherical")]


def _data_lines(ax: Any) -> list[Any]:
    return [ln for ln in ax.get_lines() if not ln.get_label().startswith("_")]


# --------------------------------------------------------------------------- helpers
def test_world_icm_is_the_planar_icm_rotated_into_the_world() -> None:
    # Turning in place about the robot origin: the ICM is the robot's position.
    p = plots.world_icm(np.array([[1.0, 2.0, 0.7]]), np.array([[0.0, 0.0, 1.0]]))
    assert p == pytest.approx(np.array([[1.0, 2.0]]))
    # Forward 0.4 m/s turning left at 0.2 rad/s: ICM 2 m to the robot's left (eq. 2); robot
    # heading +y, so its left is world −x.
    p = plots.world_icm(np.array([[0.0, 0.0, np.pi / 2]]), np.array([[0.4, 0.0, 0.2]]))
    assert p == pytest.approx(np.array([[-2.0, 0.0]]))


def test_canonical_icm_keeps_the_twist_and_the_ranges() -> None:
    rng = np.random.default_rng(3)
    icm = np.column_stack(
        [rng.uniform(-1, 1, 200), rng.uniform(-9, 9, 200), rng.uniform(-1.5, 1.5, 200)]
    )
    c = plots.canonical_icm(icm)
    assert np.all(c[:, 0] >= 0)
    assert np.all((c[:, 1] > -np.pi) & (c[:, 1] <= np.pi))
    assert np.all(np.abs(c[:, 2]) <= np.pi / 2)
    assert icm_to_twist(c, 0.3) == pytest.approx(icm_to_twist(icm, 0.3), abs=1e-12)


def test_run_label_reads_meta_as_dict_or_json_text() -> None:
    r = synthetic_run(step_turn(20), "pid")
    assert plots.run_label(r) == "pid"
    r2 = SyntheticRun(**{**r.__dict__, "meta": json.dumps({"controller": {"name": "mpc"}})})
    assert plots.run_label(r2) == "mpc"
    r3 = SyntheticRun(**{**r.__dict__, "meta": {}})
    assert plots.run_label(r3, "run 1") == "run 1"


def test_labels_must_match_runs_and_runs_must_exist(runs: list[SyntheticRun]) -> None:
    with pytest.raises(InputError, match="labels"):
        plots.slip_figure(runs, ["only one"])
    with pytest.raises(InputError, match="no runs"):
        plots.path_figure([])


# --------------------------------------------------------------------------- figures
def test_path_figure_draws_path_arrows_reference_and_clipped_icm(
    runs: list[SyntheticRun],
) -> None:
    fig = plots.path_figure(runs)
    assert isinstance(fig, Figure)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 2
    assert [ax.get_title() for ax in axes] == ["raw", "spherical"]
    assert fig.legends, "one figure legend explains line styles and markers"
    legend_text = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("ICM" in t for t in legend_text) and any("heading" in t for t in legend_text)
    for ax, run in zip(axes, runs, strict=True):
        assert ax.get_xlabel() == "world x, m" and ax.get_ylabel() == "world y, m"
        assert len(ax.collections) == 1  # the heading arrows
        n_arrows = len(ax.collections[0].get_offsets())
        assert n_arrows == len(range(0, len(run.t), round(1.0 / COB.dt)))
        icm_lines = [ln for ln in ax.get_lines() if "ICM" in ln.get_label()]
        assert len(icm_lines) == 1 and icm_lines[0].get_linestyle() == "--"
        x, y = icm_lines[0].get_xdata(), icm_lines[0].get_ydata()
        fin = np.isfinite(x)
        x0, x1 = ax.get_xlim()
        y0, y1 = ax.get_ylim()
        assert np.all((x[fin] >= x0) & (x[fin] <= x1) & (y[fin] >= y0) & (y[fin] <= y1))
    # The slalom's omega changes sign: the ICM track is broken there, never joined across.
    x = next(ln for ln in axes[0].get_lines() if "ICM" in ln.get_label()).get_xdata()
    assert np.isnan(x).sum() >= np.count_nonzero(np.diff(np.sign(runs[0].twist[:, 2])))


def test_path_figure_window_holds_every_path(runs: list[SyntheticRun]) -> None:
    fig = plots.path_figure(runs, reference=False)
    ax = fig.axes[0]
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    for r in runs:
        assert np.all((r.pose[:, 0] > x0) & (r.pose[:, 0] < x1))
        assert np.all((r.pose[:, 1] > y0) & (r.pose[:, 1] < y1))
    assert not any("ideal" in ln.get_label() for ln in ax.get_lines())


def test_icm_figure_has_three_rows_with_command_reference(runs: list[SyntheticRun]) -> None:
    fig = plots.icm_figure(runs, COB)
    assert len(fig.axes) == 3
    ylabels = [ax.get_ylabel() for ax in fig.axes]
    assert "rho, m/s" in ylabels[0] and "phi, rad" in ylabels[1] and "theta, rad" in ylabels[2]
    assert fig.axes[2].get_xlabel() == "time, s"
    for ax in fig.axes:
        labels = [ln.get_label() for ln in _data_lines(ax)]
        assert labels == ["raw", "spherical", "command"]
        cmd_line = _data_lines(ax)[-1]
        assert cmd_line.get_zorder() > _data_lines(ax)[0].get_zorder()  # drawn on top
    # phi is undefined while the robot stands still (first 10 steps of step_turn): not drawn.
    phi = _data_lines(fig.axes[1])[1].get_ydata()
    assert np.all(np.isnan(phi[:10]))
    theta = _data_lines(fig.axes[2])[0].get_ydata()
    assert np.all(np.abs(theta[np.isfinite(theta)]) <= np.pi / 2)


@pytest.mark.parametrize("accel", [True, False])
def test_steering_figure_has_limits_and_peaks(runs: list[SyntheticRun], accel: bool) -> None:
    fig = plots.steering_figure(runs, COB, accel=accel)
    rows = 3 if accel else 2
    assert len(fig.axes) == rows * len(runs)
    grid = np.array(fig.axes).reshape(rows, len(runs))
    assert [ax.get_title() for ax in grid[0]] == ["raw", "spherical"]
    assert "steering angle, rad" in grid[0, 0].get_ylabel()
    assert "rad/s" in grid[1, 0].get_ylabel()
    limits = [(1, COB.limits.steer_rate)] + ([(2, COB.limits.steer_accel)] if accel else [])
    for i, limit in limits:
        for j, run in enumerate(runs):
            ax = grid[i, j]
            wheel_lines = [
                ln for ln in ax.get_lines() if ln.get_label() in ("fl", "bl", "br", "fr")
            ]
            assert len(wheel_lines) == COB.n_wheels
            dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
            assert sorted(float(ln.get_ydata()[0]) for ln in dashed) == [-limit, limit]
            lo, hi = ax.get_ylim()
            peak = np.max(np.abs(run.steer_rate if i == 1 else run.steer_accel))
            assert hi >= max(limit, peak) and lo <= -max(limit, peak)
            assert any("limit" in t.get_text() for t in ax.texts)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert {"fl", "bl", "br", "fr"} <= set(legend)
    assert any("steer_rate limit ±10 rad/s" in t for t in legend)
    # the step's raw steering spike is over the limit, and the note says so
    note = grid[1, 1].texts[0].get_text()
    assert "× limit" in note and float(note.split("=")[1].split("×")[0]) > 1.0


def test_drive_figure_has_speed_limit_lines(runs: list[SyntheticRun]) -> None:
    fig = plots.drive_figure(runs, COB)
    grid = np.array(fig.axes).reshape(2, len(runs))
    assert "m/s" in grid[0, 0].get_ylabel() and "m/s²" in grid[1, 0].get_ylabel()
    for ax in grid[0]:
        dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
        assert sorted(float(ln.get_ydata()[0]) for ln in dashed) == [-0.92, 0.92]
    fig = plots.drive_figure(runs, COB, accel=False)
    assert len(fig.axes) == len(runs)


def test_slip_figure_is_log_scale_with_a_floor(runs: list[SyntheticRun]) -> None:
    fig = plots.slip_figure(runs)
    (ax,) = fig.axes
    assert ax.get_yscale() == "log"
    assert ax.get_ylabel() == "slip, m/s" and ax.get_xlabel() == "time, s"
    lines = [ln for ln in ax.get_lines() if "RMS" in ln.get_label()]
    assert len(lines) == 2
    for ln in lines:
        assert np.all(ln.get_ydata() >= plots.SLIP_FLOOR)  # exact zeros drawn at the floor
    assert plots.slip_figure(runs, log=False).axes[0].get_yscale() == "linear"


# --------------------------------------------------------------------------- saving
def test_save_writes_a_png_atomically(tmp_path: Path, runs: list[SyntheticRun]) -> None:
    fig = plots.slip_figure(runs)
    out = plots.save(fig, tmp_path / "slip.png", dpi=40)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["slip.png"]  # no temporary left


def test_save_to_an_unwritable_place_raises_and_writes_nothing(
    tmp_path: Path, runs: list[SyntheticRun]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(InputError, match="cannot write figure"):
        plots.save(plots.slip_figure(runs), blocker / "slip.png")
    assert [p.name for p in tmp_path.iterdir()] == ["file"]
