"""Reproduce Figs. 8–11 of Connette et al. (spherical ICM) on the Care-O-bot 3 as PNG files.

    MPLBACKEND=Agg python scripts/paper_figures.py [--out out/paper] [--quick]

* ``fig8_icm_representations.png``: along ``problems/slalom.toml`` the command (a) and its ICM in
  Cartesian (b, eq. 2), polar (c, eq. 4) and spherical (d, eqs. 7–9) form. The first two run
  to infinity whenever omega crosses zero; the spherical form stays bounded.
* ``fig9_slalom_path.png``: the slalom's ideal path in the world frame (blue, solid) with its
  planar ICM (red, dashed) leaving the plot on one side and re-entering on the other.
* ``fig10_filtered_commands.png``: on ``problems/fig10.toml`` the command (a), its Cartesian
  low-pass (b), the spherical-ICM low-pass (c) and the ideal paths of the three (d).
* ``fig11_steering.png``: steering angles and steering rates of the raw, Cartesian-filtered and
  spherical-filtered controllers (closed-loop simulation, no smoothing) on fig10.

It prints the peak steering-rate table of Fig. 11 (raw, cartesian, spherical; and the ratios
raw/spherical and cartesian/spherical: the paper reports about 40 and 10) and writes it to
``peak_steer_rates.txt`` beside the figures. ``--quick`` renders at low resolution for a smoke
test; the simulations are the same.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np

from icmplan import Platform
from icmplan.controllers import make_controller
from icmplan.errors import InputError
from icmplan.kinematics import icm_to_twist, integrate_poses, planar_icm, polar_icm, twist_to_icm
from icmplan.runfile import Run, summarize
from icmplan.scenario import Scenario, load_scenario
from icmplan.sim import simulate

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"

#: Cartesian and polar ICM values beyond this, m, are off the plot (they run to ±infinity).
CLIP = 4.0

#: The paper's Fig. 11 headline: spherical peak steering rate vs. raw and Cartesian.
PAPER_RATIOS = {"raw": 40.0, "cartesian": 10.0}

FIG11_CONTROLLERS = ("raw", "cartesian", "spherical")


def _finite_breaks(t: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """y with non-finite values masked and a break where omega changes sign (no line joins
    +inf to −inf across the singularity)."""
    y = np.where(np.isfinite(y), y, np.nan)
    sign = np.sign(w)
    idx = np.flatnonzero(sign[1:] != sign[:-1]) + 1
    return np.insert(t, idx, np.nan), np.insert(y, idx, np.nan)


def _clip_note(ax: matplotlib.axes.Axes) -> None:
    ax.text(
        0.99,
        0.04,
        f"clipped at ±{CLIP:g} m: → ±∞ as ω → 0",
        transform=ax.transAxes,
        ha="right",
        fontsize=8,
        color="0.3",
        bbox={"facecolor": "white", "edgecolor": "0.8", "alpha": 0.9},
    )


def _twist_panel(ax: matplotlib.axes.Axes, t: np.ndarray, twist: np.ndarray, title: str) -> None:
    ax.plot(t, twist[:, 0], color="tab:blue", label="vx, m/s")
    ax.plot(t, twist[:, 1], color="tab:green", label="vy, m/s")
    ax.plot(t, twist[:, 2], color="tab:red", label="ω, rad/s")
    ax.set_title(title, fontsize=10, loc="left")
    ax.set_ylabel("m/s, rad/s")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper right", ncols=3)


def _pi_ticks(ax: matplotlib.axes.Axes, half: bool = False) -> None:
    if half:
        ax.set_yticks([-np.pi / 2, 0, np.pi / 2], ["−π/2", "0", "π/2"])
        ax.set_ylim(-np.pi / 2 * 1.1, np.pi / 2 * 1.1)
    else:
        ax.set_yticks([-np.pi, -np.pi / 2, 0, np.pi / 2, np.pi], ["−π", "−π/2", "0", "π/2", "π"])
        ax.set_ylim(-np.pi * 1.1, np.pi * 1.1)


# --------------------------------------------------------------------------- Fig. 8
def fig8(platform: Platform, scen: Scenario) -> matplotlib.figure.Figure:
    from matplotlib.figure import Figure

    t, cmd = scen.sample(platform.dt)
    w = cmd[:, 2]
    speed = np.hypot(cmd[:, 0], cmd[:, 1])
    cart = planar_icm(cmd)
    pol = polar_icm(cmd)
    sph = np.asarray(twist_to_icm(cmd, platform.d_max))
    fig = Figure(figsize=(12, 10), layout="constrained")
    ax = fig.subplots(4, 2, sharex=True)

    ax[0, 0].plot(t, cmd[:, 0], color="tab:blue", label="vx")
    ax[0, 0].plot(t, cmd[:, 1], color="tab:green", label="vy")
    ax[0, 0].set_ylabel("m/s")
    ax[0, 0].set_title("(a) commanded translation", fontsize=10, loc="left")
    ax[0, 1].plot(t, w, color="tab:red", label="ω")
    ax[0, 1].axhline(0.0, color="0.5", linewidth=0.8)
    ax[0, 1].set_ylabel("rad/s")
    ax[0, 1].set_title("(a) commanded rotation", fontsize=10, loc="left")

    for j, (name, color) in enumerate((("x_ICM", "tab:blue"), ("y_ICM", "tab:orange"))):
        tt, yy = _finite_breaks(t, cart[:, j], w)
        ax[1, j].plot(tt, yy, color=color, label=name)
        ax[1, j].set_ylim(-CLIP, CLIP)
        ax[1, j].set_ylabel("m")
        _clip_note(ax[1, j])
    ax[1, 0].set_title(
        "(b) Cartesian ICM x = −vy/ω (eq. 2): 0 here, undefined at ω = 0", fontsize=10, loc="left"
    )
    ax[1, 1].set_title("(b) Cartesian ICM y = vx/ω (eq. 2)", fontsize=10, loc="left")

    tt, yy = _finite_breaks(t, pol[:, 0], w)
    ax[2, 0].plot(tt, yy, color="tab:purple", label="r_ICM")
    ax[2, 0].set_ylim(-CLIP, CLIP)
    ax[2, 0].set_ylabel("m")
    ax[2, 0].set_title("(c) polar ICM r = |v|/ω, signed (eq. 4)", fontsize=10, loc="left")
    _clip_note(ax[2, 0])
    phi_pol = np.where(speed > 1e-9, pol[:, 1], np.nan)
    ax[2, 1].plot(t, phi_pol, color="tab:brown", label="φ_ICM")
    ax[2, 1].set_ylabel("rad")
    ax[2, 1].set_title("(c) polar ICM φ = atan2(vx, −vy) (eq. 4)", fontsize=10, loc="left")
    _pi_ticks(ax[2, 1])

    ax[3, 0].plot(t, sph[:, 0], color="tab:blue", label="ρ_ICM")
    ax[3, 0].set_ylabel("m/s")
    ax[3, 0].set_ylim(bottom=0.0)
    ax[3, 0].set_title("(d) spherical ICM ρ (eq. 7)", fontsize=10, loc="left")
    defined = sph[:, 0] > 1e-9
    ax[3, 1].plot(t, np.where(defined, sph[:, 1], np.nan), color="tab:green", label="φ_ICM (eq. 8)")
    ax[3, 1].plot(t, np.where(defined, sph[:, 2], np.nan), color="tab:red", label="θ_ICM (eq. 9)")
    ax[3, 1].set_ylabel("rad")
    ax[3, 1].set_title("(d) spherical ICM φ, θ: bounded", fontsize=10, loc="left")
    _pi_ticks(ax[3, 1], half=True)
    for a in ax.flat:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8, loc="upper right")
    for a in ax[-1]:
        a.set_xlabel("time, s")
    fig.suptitle(
        f"Fig. 8 — {scen.name}: one command, three ICM representations "
        f"(Care-O-bot 3, d_max = {platform.d_max:.3f} m; angles not drawn where undefined)"
    )
    return fig


# --------------------------------------------------------------------------- Fig. 9
def fig9(platform: Platform, scen: Scenario) -> matplotlib.figure.Figure:
    from matplotlib.figure import Figure

    from icmplan.plots import draw_path, path_legend_handles

    _, cmd = scen.sample(platform.dt)
    pose = integrate_poses(cmd, platform.dt)
    fig = Figure(figsize=(10, 6.2), layout="constrained")
    ax = fig.subplots()
    win = draw_path(
        ax,
        pose,
        cmd,
        platform.dt,
        label="robot path",
        color="tab:blue",
        icm_color="tab:red",
        icm_label="planar ICM (eq. 1)",
    )
    ax.set_xlim(win[0], win[1])
    ax.set_ylim(win[2], win[3])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("world x, m")
    ax.set_ylabel("world y, m")
    ax.grid(True, alpha=0.3)
    handles = path_legend_handles(1.0, reference=False, path_color="tab:blue")
    handles[0].set_label("robot path (ideal, from the command)")
    handles[1].set_color("tab:red")
    handles[1].set_label("planar ICM (eq. 1); leaves the plot where ω crosses 0")
    ax.legend(handles=handles, fontsize=8, loc="upper left")
    fig.suptitle(f"Fig. 9 — {scen.name}: robot path (blue, solid) and its ICM (red, dashed)")
    return fig


# --------------------------------------------------------------------------- Figs. 10, 11
def simulate_baselines(platform: Platform, scen: Scenario) -> dict[str, Run]:
    """raw, cartesian and spherical in closed loop on ``scen``, no smoothing."""
    _, cmd = scen.sample(platform.dt)
    return {
        name: simulate(
            platform,
            cmd,
            make_controller(name, platform),
            initial_steer=scen.initial_steer,
            scenario=scen.name,
        )
        for name in FIG11_CONTROLLERS
    }


def fig10(platform: Platform, scen: Scenario, runs: dict[str, Run]) -> matplotlib.figure.Figure:
    from matplotlib.figure import Figure

    t = runs["raw"].t
    cmd = runs["raw"].cmd
    cart = np.asarray(icm_to_twist(runs["cartesian"].icm, platform.d_max))
    sph_icm = runs["spherical"].icm
    sph = np.asarray(icm_to_twist(sph_icm, platform.d_max))
    tau = runs["spherical"].meta["controller"]["settings"].get("tau")
    styles = (
        ("unfiltered command", cmd, "tab:red", "-"),
        ("Cartesian-filtered", cart, "tab:orange", "--"),
        ("spherical-filtered", sph, "tab:blue", ":"),
    )
    poses = [integrate_poses(tw, platform.dt) for _, tw, _, _ in styles]
    xy = np.concatenate([p[:, :2] for p in poses])
    lo, hi = xy.min(axis=0) - 0.2, xy.max(axis=0) + 0.2
    tall = (hi[1] - lo[1]) > 0.75 * (hi[0] - lo[0])
    # The path panel goes where its aspect ratio fits: beside the time panels when the path is
    # tall, below them when it is wide.
    if tall:
        fig = Figure(figsize=(15, 11), layout="constrained")
        gs = fig.add_gridspec(4, 2, width_ratios=[1.4, 1])
        cells = [gs[i, 0] for i in range(4)]
        path_cell = gs[:, 1]
    else:
        fig = Figure(figsize=(14, 11.5), layout="constrained")
        gs = fig.add_gridspec(3, 2, height_ratios=[1, 1, 1.5])
        cells = [gs[0, 0], gs[0, 1], gs[1, 0], gs[1, 1]]
        path_cell = gs[2, :]
    axa = fig.add_subplot(cells[0])
    axes = [axa] + [fig.add_subplot(c, sharex=axa) for c in cells[1:]]
    _twist_panel(axes[0], t, cmd, "(a) commanded twist")
    _twist_panel(axes[1], t, cart, f"(b) twist low-pass filtered in Cartesian form (τ = {tau} s)")
    _twist_panel(axes[2], t, sph, "(c) twist of the low-pass filtered spherical ICM (eqs. 10–12)")
    ax = axes[3]
    defined = sph_icm[:, 0] > 1e-6
    ax.plot(t, sph_icm[:, 0], color="tab:purple", label="ρ, m/s")
    ax.plot(t, np.where(defined, sph_icm[:, 1], np.nan), color="tab:green", label="φ, rad")
    ax.plot(t, np.where(defined, sph_icm[:, 2], np.nan), color="tab:red", label="θ, rad")
    ax.set_title(
        f"(c) the low-pass filtered spherical ICM itself (τ = {tau} s)", fontsize=10, loc="left"
    )
    ax.set_ylabel("m/s, rad")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper right", ncols=3)
    for a in axes[3:] if tall else axes[2:]:
        a.set_xlabel("time, s")

    axd = fig.add_subplot(path_cell)
    for (label, _, color, ls), pose in zip(styles, poses, strict=True):
        axd.plot(pose[:, 0], pose[:, 1], color=color, linestyle=ls, linewidth=2.0, label=label)
        k = np.arange(0, len(pose), round(1.0 / platform.dt))
        axd.quiver(
            pose[k, 0],
            pose[k, 1],
            0.1 * np.cos(pose[k, 2]),
            0.1 * np.sin(pose[k, 2]),
            angles="xy",
            scale_units="xy",
            scale=1.0,
            color=color,
            units="dots",
            width=2.5,
        )
    axd.plot(0.0, 0.0, "ko", markersize=5, label="start")
    # Quiver arrows do not take part in autoscaling: fit the paths plus an arrow's length.
    axd.set_xlim(lo[0], hi[0])
    axd.set_ylim(lo[1], hi[1])
    axd.set_aspect("equal", adjustable="box")
    axd.set_xlabel("world x, m")
    axd.set_ylabel("world y, m")
    axd.grid(True, alpha=0.3)
    axd.legend(
        fontsize=8,
        loc="lower right",
        title="ideal paths (arrows: heading every 1 s)",
        title_fontsize=8,
    )
    axd.set_title("(d) ideal paths of (a), (b), (c)", fontsize=10, loc="left")
    fig.suptitle(f"Fig. 10 — {scen.name}: command, its two low-pass filters, and their paths")
    return fig


def fig11(platform: Platform, scen: Scenario, runs: dict[str, Run]) -> matplotlib.figure.Figure:
    from icmplan.plots import steering_figure

    fig = steering_figure(
        [runs[n] for n in FIG11_CONTROLLERS],
        platform,
        ["raw: command as given", "cartesian: twist low-pass", "spherical: ICM low-pass"],
        accel=False,
        title=f"Fig. 11 — {scen.name}: steering setpoints per wheel "
        "(closed loop, 50 Hz, no smoothing); top: angle, bottom: rate",
    )
    # Name the cause of a spike beside it: an ICM passing close to a steering axis.
    rate_axes = fig.axes[len(FIG11_CONTROLLERS) : 2 * len(FIG11_CONTROLLERS)]
    for ax, name in zip(rate_axes, FIG11_CONTROLLERS, strict=True):
        run = runs[name]
        dist, wheel, when = closest_axis_pass(platform, run)
        if dist < 0.1:
            k, w = np.unravel_index(int(np.argmax(np.abs(run.steer_rate))), run.steer_rate.shape)
            ax.annotate(
                f"ICM passes {100 * dist:.1f} cm\nfrom the {wheel} steering axis\n"
                f"(t = {when:.2f} s)",
                xy=(float(run.t[k]), float(run.steer_rate[k, w])),
                xytext=(0.03, 0.25),
                textcoords="axes fraction",
                va="top",
                fontsize=8,
                bbox={"facecolor": "white", "edgecolor": "0.7", "alpha": 0.95},
                arrowprops={"arrowstyle": "->", "color": "0.3"},
            )
    return fig


def closest_axis_pass(platform: Platform, run: Run) -> tuple[float, str, float]:
    """Closest approach of the run's output ICM (planar, robot frame) to a steering axis:
    ``(distance m, wheel name, time s)``. A wheel whose axis the ICM passes near must turn
    fast however smooth the ICM's path: the "system immanent singularities" of paper §III-C."""
    icm = planar_icm(np.asarray(icm_to_twist(run.icm, platform.d_max)))
    axes = platform.axes
    d = np.hypot(icm[:, None, 0] - axes[None, :, 0], icm[:, None, 1] - axes[None, :, 1])
    d = np.where(np.isfinite(d), d, np.inf)
    k, w = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(d[k, w]), platform.wheels[w].name, float(run.t[k])


def peak_table(platform: Platform, runs: dict[str, Run]) -> str:
    peaks = {n: float(summarize(runs[n])["peak_steer_rate"]) for n in FIG11_CONTROLLERS}
    lim = platform.limits.steer_rate
    lines = [
        f"Fig. 11 on fig10: peak steering-rate setpoint over all wheels "
        f"({platform.name}, limit {lim:g} rad/s, {platform.control_rate:g} Hz, no smoothing)",
        f"{'controller':<12}{'peak, rad/s':>12}{'× limit':>10}   closest pass of the ICM to a "
        "steering axis",
    ]
    for n in FIG11_CONTROLLERS:
        dist, wheel, when = closest_axis_pass(platform, runs[n])
        lines.append(
            f"{n:<12}{peaks[n]:>12.3f}{peaks[n] / lim:>10.2f}   "
            f"{100 * dist:.1f} cm from {wheel} at t = {when:.2f} s"
        )
    s = peaks["spherical"]
    for n in ("raw", "cartesian"):
        ratio = peaks[n] / s if s > 0 else float("inf")
        lines.append(f"ratio {n}/spherical = {ratio:.1f}   (paper: about {PAPER_RATIOS[n]:g})")
    return "\n".join(lines)


# --------------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/paper"), help="output directory")
    parser.add_argument("--quick", action="store_true", help="low resolution (smoke test)")
    parser.add_argument("--dpi", type=float, default=None, help="resolution (default 130)")
    args = parser.parse_args(argv)
    matplotlib.use("Agg")
    from icmplan.plots import save

    dpi = args.dpi or (45.0 if args.quick else 130.0)
    start = time.perf_counter()
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"paper_figures: error: {args.out}: {exc.strerror}", file=sys.stderr)
        return 2
    platform = Platform.care_o_bot_3()
    try:
        slalom = load_scenario(PROBLEMS / "slalom.toml")
        f10 = load_scenario(PROBLEMS / "fig10.toml")
        runs = simulate_baselines(platform, f10)
        written = [
            save(fig8(platform, slalom), args.out / "fig8_icm_representations.png", dpi=dpi),
            save(fig9(platform, slalom), args.out / "fig9_slalom_path.png", dpi=dpi),
            save(fig10(platform, f10, runs), args.out / "fig10_filtered_commands.png", dpi=dpi),
            save(fig11(platform, f10, runs), args.out / "fig11_steering.png", dpi=dpi),
        ]
        table = peak_table(platform, runs)
        (args.out / "peak_steer_rates.txt").write_text(table + "\n", encoding="utf-8")
    except InputError as exc:
        print(f"paper_figures: error: {exc}", file=sys.stderr)
        return 2
    print(table)
    for p in written:
        print(f"wrote {p}")
    print(f"({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
