"""Figures of runs: paths, spherical ICM, wheel setpoints against their limits, slip.

The one module of icmplan that imports matplotlib. Every figure is a ``matplotlib.figure.Figure``
built without pyplot, so no global backend state is touched: a script or the command line saves
it with :func:`save` (Agg renders the PNG), an interactive user can hand it to
``plt.figure``-less GUIs or display it in a notebook.

The functions take :class:`~icmplan.runfile.Run` objects (anything with the run-file arrays of
SPEC §7 as attributes; see :class:`RunData`) and draw what a reader needs without the code:
titles, axis labels with units, legends, and actuator limits as dashed, labelled lines.

Axes-level helpers (:func:`draw_path`, :func:`draw_limits`, :func:`world_icm`) are public so the
paper-figure script draws with the same code.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from icmplan.errors import InputError
from icmplan.fileio import atomic_write
from icmplan.kinematics import canonical_icm, integrate_poses, planar_icm, twist_to_icm
from icmplan.platform import Platform

__all__ = [
    "RunData",
    "canonical_icm",
    "controller_color",
    "draw_limits",
    "draw_path",
    "drive_figure",
    "icm_figure",
    "path_figure",
    "path_legend_handles",
    "run_label",
    "save",
    "slip_figure",
    "steering_figure",
    "wheel_colors",
    "world_icm",
]

#: Below this rho, m/s, the ICM's phi and theta are undefined and are not drawn.
RHO_UNDEFINED = 1e-6

#: Slip below this, m/s, is drawn at this floor on the log axis (exact zero has no logarithm).
SLIP_FLOOR = 1e-6

_CONTROLLER_COLORS = {
    "raw": "tab:red",
    "cartesian": "tab:orange",
    "spherical": "tab:blue",
    "pid": "tab:green",
    "mpc": "tab:purple",
}
_OTHER_COLORS = ("tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
_WHEEL_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
_LIMIT_COLOR = "0.35"
_ICM_COLOR = "0.15"


class RunData(Protocol):
    """What the figures read from a run: the arrays of SPEC §7 (``icmplan.runfile.Run``).

    Shapes for ``n`` steps and ``W`` wheels: ``t`` (n,) s; ``cmd``, ``twist``, ``icm``, ``pose``
    (n, 3); ``steer``, ``steer_rate``, ``steer_accel``, ``wheel_speed``, ``wheel_accel`` (n, W);
    ``slip`` (n,) m/s; ``meta``: dict or JSON text naming the controller and the scenario.
    """

    @property
    def t(self) -> np.ndarray: ...
    @property
    def cmd(self) -> np.ndarray: ...
    @property
    def twist(self) -> np.ndarray: ...
    @property
    def icm(self) -> np.ndarray: ...
    @property
    def steer(self) -> np.ndarray: ...
    @property
    def steer_rate(self) -> np.ndarray: ...
    @property
    def steer_accel(self) -> np.ndarray: ...
    @property
    def wheel_speed(self) -> np.ndarray: ...
    @property
    def wheel_accel(self) -> np.ndarray: ...
    @property
    def pose(self) -> np.ndarray: ...
    @property
    def slip(self) -> np.ndarray: ...
    @property
    def meta(self) -> Any: ...


# --------------------------------------------------------------------------- small helpers
def _meta(run: RunData) -> dict[str, Any]:
    meta = getattr(run, "meta", None)
    if isinstance(meta, dict):
        return meta
    if isinstance(meta, np.ndarray) and meta.shape == ():
        meta = meta.item()
    if isinstance(meta, bytes):
        meta = meta.decode("utf-8", "replace")
    if isinstance(meta, str):
        try:
            out = json.loads(meta)
        except ValueError:
            return {}
        return out if isinstance(out, dict) else {}
    return {}


def run_label(run: RunData, default: str = "run") -> str:
    """The controller's name from the run's ``meta`` (``meta["controller"]`` or its ``"name"``)."""
    c = _meta(run).get("controller")
    if isinstance(c, dict):
        c = c.get("name")
    return str(c) if c else default


def _scenario_name(runs: Sequence[RunData]) -> str:
    for r in runs:
        s = _meta(r).get("scenario")
        if isinstance(s, dict):
            s = s.get("name")
        if s:
            return str(s)
    return ""


def controller_color(label: str, index: int = 0) -> str:
    """A fixed colour per controller (raw red, cartesian orange, spherical blue, pid green,
    mpc purple), so every figure of a report uses the same key; others cycle."""
    key = label.split()[0].split("-")[0].split("+")[0].lower() if label else ""
    return _CONTROLLER_COLORS.get(key, _OTHER_COLORS[index % len(_OTHER_COLORS)])


def wheel_colors(n: int) -> list[str]:
    """One colour per wheel, in platform wheel order."""
    return [_WHEEL_COLORS[i % len(_WHEEL_COLORS)] for i in range(n)]


def _labels(runs: Sequence[RunData], labels: Sequence[str] | None) -> list[str]:
    if labels is None:
        return [run_label(r, f"run {k + 1}") for k, r in enumerate(runs)]
    if len(labels) != len(runs):
        raise InputError(f"plots: {len(labels)} labels for {len(runs)} runs")
    return list(labels)


def _check_runs(runs: Sequence[RunData]) -> None:
    if len(runs) == 0:
        raise InputError("plots: no runs to draw")


def _dt(t: np.ndarray) -> float:
    t = np.asarray(t, dtype=float)
    return float(t[1] - t[0]) if len(t) > 1 else 0.02


def _nan_breaks(x: np.ndarray, y: np.ndarray, breaks: np.ndarray) -> tuple[np.ndarray, ...]:
    """Insert NaN before every index in ``breaks`` so matplotlib does not join across it."""
    idx = np.flatnonzero(breaks)
    if len(idx) == 0:
        return x, y
    return (
        np.insert(np.asarray(x, dtype=float), idx, np.nan, axis=0),
        np.insert(np.asarray(y, dtype=float), idx, np.nan, axis=0),
    )


def draw_limits(ax: Axes, limit: float, label: str, unit: str) -> None:
    """Dashed lines at ``±limit`` with a legend entry ``"<label> ±<value> <unit>"``."""
    kw: dict[str, Any] = {"color": _LIMIT_COLOR, "linestyle": "--", "linewidth": 1.0, "zorder": 1}
    ax.axhline(limit, label=f"{label} ±{limit:g} {unit}", **kw)
    ax.axhline(-limit, **kw)


def _fit_ylim(ax: Axes, values: np.ndarray, limit: float | None) -> None:
    """y range that shows both the data's peak and the limit lines."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    peak = float(np.max(np.abs(v))) if v.size else 0.0
    top = max(peak * 1.08, (limit or 0.0) * 1.15, 1e-9)
    ax.set_ylim(-top, top)


def _peak_note(ax: Axes, values: np.ndarray, limit: float, unit: str) -> None:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    peak = float(np.max(np.abs(v))) if v.size else 0.0
    ax.text(
        0.99,
        0.96,
        f"peak {peak:.3g} {unit} = {peak / limit:.2g}× limit",
        transform=ax.transAxes,
        ha="right",
        va="top",
        fontsize=8,
        bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "edgecolor": "0.7", "alpha": 0.9},
    )


# --------------------------------------------------------------------------- path
def world_icm(pose: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Planar ICM (paper eq. 1) in the world frame, shape (n, 2), m.

    ``pose`` (n, 3) world x, y, heading; ``twist`` (n, 3) robot frame. ±inf where omega = 0.
    """
    pose = np.asarray(pose, dtype=float)
    rel = planar_icm(twist)  # robot frame, eq. 2
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    with np.errstate(invalid="ignore"):
        return np.stack(
            [
                pose[:, 0] + c * rel[:, 0] - s * rel[:, 1],
                pose[:, 1] + s * rel[:, 0] + c * rel[:, 1],
            ],
            axis=-1,
        )


def _window(xy: np.ndarray, margin: float | None) -> tuple[float, float, float, float]:
    lo = np.nanmin(xy, axis=0)
    hi = np.nanmax(xy, axis=0)
    extent = float(np.max(hi - lo))
    m = max(1.0, 0.5 * extent) if margin is None else margin
    return float(lo[0] - m), float(hi[0] + m), float(lo[1] - m), float(hi[1] + m)


def draw_path(
    ax: Axes,
    pose: np.ndarray,
    twist: np.ndarray,
    dt: float,
    *,
    label: str = "robot path",
    color: str = "tab:blue",
    icm_color: str = _ICM_COLOR,
    icm_label: str | None = None,
    icm: bool = True,
    arrows: float | None = 1.0,
    window: tuple[float, float, float, float] | None = None,
    linestyle: str = "-",
) -> tuple[float, float, float, float]:
    """Draw a world-frame path, heading arrows every ``arrows`` s, and its planar ICM track.

    The ICM track (paper Fig. 9, dashed) runs to infinity when omega crosses zero, so it is
    clipped to ``window`` (default: the path's box plus a margin) and broken where omega
    changes sign, instead of drawing a line across the plot. Returns the window used
    ``(x0, x1, y0, y1)``; the caller sets the axis limits (several paths may share one).
    """
    pose = np.asarray(pose, dtype=float)
    twist = np.asarray(twist, dtype=float)
    win = _window(pose[:, :2], None) if window is None else window
    ax.plot(pose[:, 0], pose[:, 1], color=color, linestyle=linestyle, linewidth=1.8, label=label)
    ax.plot(pose[0, 0], pose[0, 1], "o", color=color, markersize=5)
    ax.plot(pose[-1, 0], pose[-1, 1], "s", color=color, markersize=5)
    if arrows:
        every = max(1, round(arrows / dt))
        k = np.arange(0, len(pose), every)
        extent = max(win[1] - win[0], win[3] - win[2])
        gaps = np.hypot(*np.diff(pose[k, :2], axis=0).T)
        gaps = gaps[gaps > 1e-9]
        # As long as the path between two arrows (but no longer than 5% of the window), and
        # still visible where the robot barely moves.
        length = 0.05 * extent
        if gaps.size:
            length = min(length, 0.8 * float(np.median(gaps)))
        length = max(length, 0.015 * extent)
        ax.quiver(
            pose[k, 0],
            pose[k, 1],
            length * np.cos(pose[k, 2]),
            length * np.sin(pose[k, 2]),
            angles="xy",
            scale_units="xy",
            scale=1.0,
            color=color,
            width=0.004,
            zorder=3,
        )
    if icm:
        p = world_icm(pose, twist)
        inside = (
            np.isfinite(p).all(axis=1)
            & (p[:, 0] >= win[0])
            & (p[:, 0] <= win[1])
            & (p[:, 1] >= win[2])
            & (p[:, 1] <= win[3])
        )
        p[~inside] = np.nan
        sign = np.sign(twist[:, 2])
        flip = np.zeros(len(p), dtype=bool)
        flip[1:] = sign[1:] != sign[:-1]
        x, y = _nan_breaks(p[:, 0], p[:, 1], flip)
        ax.plot(
            x,
            y,
            color=icm_color,
            linestyle="--",
            linewidth=1.1,
            label=icm_label or f"planar ICM of {label}",
        )
    return win


def path_legend_handles(
    arrows: float | None, *, reference: bool = True, path_color: str = "k"
) -> list[Line2D]:
    """Legend entries explaining a path panel: path, ICM, reference, markers, arrows."""
    h = [
        Line2D([], [], color=path_color, linewidth=1.8, label="achieved path"),
        Line2D(
            [],
            [],
            color=_ICM_COLOR,
            linestyle="--",
            linewidth=1.1,
            label="planar ICM (eq. 1), clipped to the window",
        ),
    ]
    if reference:
        h.append(
            Line2D(
                [], [], color="0.5", linestyle=":", linewidth=1.5, label="ideal path of the command"
            )
        )
    h += [
        Line2D([], [], color="k", marker="o", linestyle="None", markersize=5, label="start"),
        Line2D([], [], color="k", marker="s", linestyle="None", markersize=5, label="end"),
    ]
    if arrows:
        h.append(
            Line2D(
                [],
                [],
                color="k",
                marker=r"$\rightarrow$",
                linestyle="None",
                markersize=12,
                label=f"heading, every {arrows:g} s",
            )
        )
    return h


def path_figure(
    runs: Sequence[RunData],
    labels: Sequence[str] | None = None,
    *,
    title: str | None = None,
    arrows: float | None = 1.0,
    reference: bool = True,
) -> Figure:
    """Robot paths in the world frame, one panel per run (paper Fig. 9 style).

    Each panel: the achieved path (solid, the controller's colour) with heading arrows every
    ``arrows`` s, start and end markers, the planar ICM of the achieved twist (dark dashed,
    clipped to a window around the path: it runs to infinity where omega crosses zero) and, if
    ``reference``, the ideal path of the command (grey, dotted). All panels share one window
    and scale.
    """
    _check_runs(runs)
    names = _labels(runs, labels)
    n = len(runs)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    xy = np.concatenate([np.asarray(r.pose, dtype=float)[:, :2] for r in runs])
    refs = []
    for r in runs:
        ref = integrate_poses(r.cmd, _dt(r.t)) if reference else None
        refs.append(ref)
        if ref is not None:
            xy = np.concatenate([xy, ref[:, :2]])
    win = _window(xy, None)
    aspect = (win[3] - win[2]) / (win[1] - win[0])
    panel_w = 4.6
    panel_h = float(np.clip((panel_w - 0.9) * aspect, 1.8, 7.0)) + 0.75
    fig = Figure(figsize=(panel_w * cols, panel_h * rows + 0.8), layout="constrained")
    # Not shared axes: with an incomplete last row a shared x axis would hide the tick labels
    # of the panels above the gap. The limits are set equal below.
    axes = fig.subplots(rows, cols, squeeze=False)
    for k, (run, name) in enumerate(zip(runs, names, strict=True)):
        ax = axes[k // cols][k % cols]
        ref = refs[k]
        if ref is not None:
            ax.plot(ref[:, 0], ref[:, 1], color="0.5", linestyle=":", linewidth=1.5)
        draw_path(
            ax,
            run.pose,
            run.twist,
            _dt(run.t),
            label=f"{name} path",
            color=controller_color(name, k),
            arrows=arrows,
            window=win,
        )
        ax.set_title(name)
        ax.set_xlim(win[0], win[1])
        ax.set_ylim(win[2], win[3])
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("world x, m")
        ax.set_ylabel("world y, m")
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].set_visible(False)
    handles = path_legend_handles(arrows, reference=reference)
    handles[0].set_label("achieved path (colour: controller)")
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8)
    scen = _scenario_name(runs)
    fig.suptitle(title or (f"{scen}: " if scen else "") + "robot path in the world frame")
    return fig


# --------------------------------------------------------------------------- ICM over time
def _wrap_breaks(phi: np.ndarray) -> np.ndarray:
    b = np.zeros(len(phi), dtype=bool)
    with np.errstate(invalid="ignore"):
        b[1:] = np.abs(np.diff(phi)) > np.pi
    return b


def icm_figure(
    runs: Sequence[RunData],
    platform: Platform,
    labels: Sequence[str] | None = None,
    *,
    title: str | None = None,
) -> Figure:
    """Spherical ICM (rho, phi, theta) of each run's controller output over time, 3 rows.

    The command's ICM (of the first run) is drawn black dashed as the reference. All ICMs are
    shown in the form of paper eqs. 7–9 (:func:`canonical_icm`); phi and theta are not drawn
    where rho < 1e-6 m/s (undefined), and phi's ±pi wrap is not joined by a vertical line.
    """
    _check_runs(runs)
    names = _labels(runs, labels)
    fig = Figure(figsize=(10, 7.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    ref_t = np.asarray(runs[0].t, dtype=float)
    series: list[tuple[str, np.ndarray, np.ndarray, dict[str, Any]]] = [
        (
            name,
            np.asarray(run.t, dtype=float),
            np.asarray(run.icm, dtype=float),
            {"color": controller_color(name, k), "linewidth": 1.3, "zorder": 2},
        )
        for k, (run, name) in enumerate(zip(runs, names, strict=True))
    ]
    # The command goes last and on top, dashed: a controller that tracks it exactly (raw)
    # would otherwise hide it.
    series.append(
        (
            "command",
            ref_t,
            twist_to_icm(runs[0].cmd, platform.d_max),
            {"color": "k", "linestyle": (0, (4, 3)), "linewidth": 1.4, "zorder": 5},
        )
    )
    for name, t, icm, kw in series:
        c = canonical_icm(icm)
        undefined = c[:, 0] < RHO_UNDEFINED
        phi = np.where(undefined, np.nan, c[:, 1])
        theta = np.where(undefined, np.nan, c[:, 2])
        axes[0].plot(t, c[:, 0], label=name, **kw)
        tp, pp = _nan_breaks(t, phi, _wrap_breaks(phi))
        axes[1].plot(tp, pp, label=name, **kw)
        axes[2].plot(t, theta, label=name, **kw)
    axes[0].set_ylabel("rho, m/s\n(eq. 7)")
    axes[1].set_ylabel("phi, rad\n(eq. 8)")
    axes[2].set_ylabel("theta, rad\n(eq. 9)")
    axes[1].set_ylim(-np.pi * 1.08, np.pi * 1.08)
    axes[1].set_yticks([-np.pi, -np.pi / 2, 0, np.pi / 2, np.pi], ["−π", "−π/2", "0", "π/2", "π"])
    axes[2].set_ylim(-np.pi / 2 * 1.08, np.pi / 2 * 1.08)
    axes[2].set_yticks(
        [-np.pi / 2, -np.pi / 4, 0, np.pi / 4, np.pi / 2], ["−π/2", "−π/4", "0", "π/4", "π/2"]
    )
    axes[2].set_xlabel("time, s")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.legend(
        *axes[0].get_legend_handles_labels(),
        loc="outside lower center",
        ncols=len(series),
        fontsize=8,
        title=f"shown with rho ≥ 0, phi in (−π, π]; phi and theta not drawn where "
        f"rho < {RHO_UNDEFINED:g} m/s (undefined)",
        title_fontsize=8,
    )
    scen = _scenario_name(runs)
    fig.suptitle(
        title
        or (f"{scen}: " if scen else "")
        + f"spherical ICM of the controller output (d_max = {platform.d_max:.3f} m)"
    )
    return fig


# --------------------------------------------------------------------------- wheel setpoints
def _per_wheel_grid(
    runs: Sequence[RunData],
    platform: Platform,
    names: list[str],
    rows: list[tuple[str, str, float | None, str, str]],
    suptitle: str,
) -> Figure:
    """Columns = runs, rows = quantities; one line per wheel; limit lines and peak notes.

    ``rows``: (attribute, y label, limit or None, limit name, unit).
    """
    n = len(runs)
    fig = Figure(figsize=(max(6.0, 3.6 * n), 2.3 * len(rows) + 0.9), layout="constrained")
    axes = fig.subplots(len(rows), n, squeeze=False, sharex=True)
    colors = wheel_colors(platform.n_wheels)
    wheel_names = [w.name for w in platform.wheels]
    for j, (run, name) in enumerate(zip(runs, names, strict=True)):
        t = np.asarray(run.t, dtype=float)
        for i, (attr, ylabel, limit, lname, unit) in enumerate(rows):
            ax = axes[i][j]
            v = np.asarray(getattr(run, attr), dtype=float)
            for w in range(v.shape[1]):
                ax.plot(t, v[:, w], color=colors[w], linewidth=1.1, label=wheel_names[w])
            if limit is not None:
                draw_limits(ax, limit, lname, unit)
                _fit_ylim(ax, v, limit)
                _peak_note(ax, v, limit, unit)
            ax.grid(True, alpha=0.3)
            if j == 0:
                ax.set_ylabel(ylabel)
            if i == 0:
                ax.set_title(name)
            if i == len(rows) - 1:
                ax.set_xlabel("time, s")
    handles: list[Any] = []
    lbls: list[str] = []
    # each row has its own limit entry: collect one of each label down the first column
    for i in range(len(rows)):
        for h, lb in zip(*axes[i][0].get_legend_handles_labels(), strict=True):
            if lb not in lbls:
                handles.append(h)
                lbls.append(lb)
    # four entries a row per column of panels: one column (a plan's figure) cut off six
    ncols = min(len(lbls), 8, 4 * n)
    fig.legend(handles, lbls, loc="outside lower center", ncols=ncols, fontsize=8)
    fig.suptitle(suptitle)
    return fig


def steering_figure(
    runs: Sequence[RunData],
    platform: Platform,
    labels: Sequence[str] | None = None,
    *,
    accel: bool = True,
    title: str | None = None,
) -> Figure:
    """Steering setpoints per wheel: angle, rate (and acceleration), one column per run.

    Rates and accelerations carry their ±limit as dashed lines and the run's peak as a note;
    each panel's y range shows both the peak and the limit, so compare the notes, not the
    heights, across columns. Angles are continuous (not wrapped), as sent to the modules.
    """
    _check_runs(runs)
    names = _labels(runs, labels)
    lim = platform.limits
    rows: list[tuple[str, str, float | None, str, str]] = [
        ("steer", "steering angle, rad", None, "", "rad"),
        ("steer_rate", "steering rate, rad/s", lim.steer_rate, "steer_rate limit", "rad/s"),
    ]
    if accel:
        rows.append(
            (
                "steer_accel",
                "steering accel., rad/s²",
                lim.steer_accel,
                "steer_accel limit",
                "rad/s²",
            )
        )
    scen = _scenario_name(runs)
    return _per_wheel_grid(
        runs,
        platform,
        names,
        rows,
        title or (f"{scen}: " if scen else "") + "steering setpoints per wheel",
    )


def drive_figure(
    runs: Sequence[RunData],
    platform: Platform,
    labels: Sequence[str] | None = None,
    *,
    accel: bool = True,
    title: str | None = None,
) -> Figure:
    """Drive-speed setpoints per wheel (m/s at the contact point) with ±drive_speed, and their
    accelerations with ±drive_accel; one column per run."""
    _check_runs(runs)
    names = _labels(runs, labels)
    lim = platform.limits
    rows: list[tuple[str, str, float | None, str, str]] = [
        ("wheel_speed", "drive speed, m/s", lim.drive_speed, "drive_speed limit", "m/s"),
    ]
    if accel:
        rows.append(
            ("wheel_accel", "drive accel., m/s²", lim.drive_accel, "drive_accel limit", "m/s²")
        )
    scen = _scenario_name(runs)
    return _per_wheel_grid(
        runs,
        platform,
        names,
        rows,
        title or (f"{scen}: " if scen else "") + "drive setpoints per wheel (at the contact point)",
    )


# --------------------------------------------------------------------------- slip
def slip_figure(
    runs: Sequence[RunData],
    labels: Sequence[str] | None = None,
    *,
    title: str | None = None,
    log: bool = True,
) -> Figure:
    """Slip (RMS least-squares residual of the wheel velocities, m/s) over time, one line per run.

    On the log axis values below 1e-6 m/s are drawn at that floor (exact zero has no log).
    """
    _check_runs(runs)
    names = _labels(runs, labels)
    fig = Figure(figsize=(10, 3.8), layout="constrained")
    ax = fig.subplots()
    for k, (run, name) in enumerate(zip(runs, names, strict=True)):
        s = np.asarray(run.slip, dtype=float)
        rms = float(np.sqrt(np.mean(s[np.isfinite(s)] ** 2))) if s.size else 0.0
        if log:
            s = np.maximum(s, SLIP_FLOOR)
        ax.plot(
            run.t,
            s,
            color=controller_color(name, k),
            linewidth=1.2,
            label=f"{name} (RMS {rms:.2g} m/s)",
        )
    if log:
        ax.set_yscale("log")
        hi = ax.get_ylim()[1]
        ax.set_ylim(SLIP_FLOOR / 2, max(hi, SLIP_FLOOR * 10))
        ax.axhline(
            SLIP_FLOOR,
            color=_LIMIT_COLOR,
            linestyle=":",
            linewidth=1.0,
            label=f"floor {SLIP_FLOOR:g} m/s (below: drawn here)",
        )
    ax.set_xlabel("time, s")
    ax.set_ylabel("slip, m/s")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    scen = _scenario_name(runs)
    fig.suptitle(
        title
        or (f"{scen}: " if scen else "")
        + "slip: RMS disagreement of the wheel velocities with one rigid motion"
    )
    return fig


# --------------------------------------------------------------------------- saving
def save(fig: Figure, path: str | Path, *, dpi: float = 120) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix, e.g. ``.png``) atomically.

    The image is rendered into a temporary file beside ``path`` and renamed over it, so a reader
    never sees half a file and a failed render leaves an existing file untouched. Raises
    InputError when the directory cannot be written.
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"

    def write(fh: IO[bytes]) -> None:
        fig.savefig(fh, format=fmt, dpi=dpi)

    return atomic_write(path, write, "figure")
