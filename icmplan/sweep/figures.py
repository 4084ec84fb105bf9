"""Figures of a sweep: a heatmap per metric across the grid, and tracking against slip.

matplotlib is imported only when a figure is drawn (through :mod:`icmplan.plots`, whose
conventions these follow: ``Figure`` objects without pyplot, fixed controller colours, atomic
:func:`icmplan.plots.save`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["HEATMAP_METRICS", "heatmap_figure", "scatter_figure", "write_figures"]

#: metric -> (title, unit, log colour scale).
HEATMAP_METRICS = {
    "tracking_rms": ("tracking RMS of ‖t* − t*_cmd‖", "m/s", True),
    "slip_rms": ("RMS slip", "m/s", True),
    "violations": ("limit violations", "samples", False),
    "fallback_fraction": ("MPC fallback share", "", False),
}
#: Values below this are drawn at it on a log scale.
_FLOOR = 1e-12


def _groups(rows: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    varying = [k for k in ("smooth", "seed") if len({str(r.get(k)) for r in rows}) > 1]
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        parts = [str(r["platform"])] + [f"{k}={r.get(k)}" for k in varying]
        out.setdefault(", ".join(parts), []).append(r)
    return out


def _value(row: dict[str, Any], metric: str) -> float:
    if row.get("status") != "ok":
        return math.nan
    try:
        return float(row[metric])
    except (KeyError, TypeError, ValueError):
        return math.nan


def heatmap_figure(rows: Sequence[dict[str, Any]], metric: str, title: str = "") -> Any:
    """Scenarios down, controllers across, one panel per platform; failed cells hatched grey."""
    from matplotlib.figure import Figure

    name, unit, log = HEATMAP_METRICS.get(metric, (metric, "", False))
    groups = _groups(rows)
    scen = list(dict.fromkeys(str(r["scenario"]) for r in rows))
    ctl = list(dict.fromkeys(str(r["controller"]) for r in rows))
    grids = {}
    for g, rs in groups.items():
        a = np.full((len(scen), len(ctl)), np.nan)
        for r in rs:
            a[scen.index(str(r["scenario"])), ctl.index(str(r["controller"]))] = _value(r, metric)
        grids[g] = a
    finite = np.concatenate([a[np.isfinite(a)] for a in grids.values()])
    if log:
        finite = np.log10(np.maximum(finite, _FLOOR))
    vmin = float(finite.min()) if finite.size else 0.0
    vmax = float(finite.max()) if finite.size else 1.0
    if vmax <= vmin:
        vmax = vmin + 1.0
    n = len(grids)
    fig = Figure(figsize=(1.2 + 0.9 * len(ctl) * n, 1.4 + 0.42 * len(scen)), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    image = None
    for ax, (g, a) in zip(axes, grids.items(), strict=True):
        shown = np.log10(np.maximum(a, _FLOOR)) if log else a
        ax.set_facecolor("0.85")
        image = ax.imshow(shown, cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto")
        for i in range(len(scen)):
            for j in range(len(ctl)):
                v = a[i, j]
                text = (
                    "×"
                    if not np.isfinite(v)
                    else f"{v:.0f}"
                    if metric == "violations"
                    else (
                        f"{100 * v:.1f}%"
                        if metric == "fallback_fraction"
                        else f"{v:.0e}"
                        if log and v < 1e-3
                        else f"{v:.3f}"
                    )
                )
                bright = np.isfinite(shown[i, j]) and (shown[i, j] - vmin) > 0.6 * (vmax - vmin)
                ax.text(
                    j, i, text, ha="center", va="center", fontsize=6.5, color="k" if bright else "w"
                )
        ax.set_xticks(range(len(ctl)), ctl, rotation=45, ha="right", fontsize=8)
        ax.set_yticks(range(len(scen)), scen, fontsize=8)
        ax.set_title(g, fontsize=9)
    if image is not None:
        bar = fig.colorbar(image, ax=list(axes), shrink=0.9)
        unit_text = f" [{unit}]" if unit else ""
        bar.set_label(f"log10 of the value{unit_text}" if log else f"value{unit_text}")
    fig.suptitle((f"{title}: " if title else "") + f"{name} per cell (× = failed or missing)")
    return fig


def scatter_figure(rows: Sequence[dict[str, Any]], title: str = "") -> Any:
    """Tracking RMS against RMS slip of every ok cell, coloured by controller, marker per
    platform (log-log; zeros drawn at the floor)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=(7.0, 5.0), layout="constrained")
    ax = fig.subplots()
    ctl = list(dict.fromkeys(str(r["controller"]) for r in rows))
    plats = list(dict.fromkeys(str(r["platform"]) for r in rows))
    markers = ("o", "s", "^", "D", "v", "P", "X", "*")
    floor = 1e-18
    colors = _distinct_colors(ctl)
    for c in ctl:
        for k, p in enumerate(plats):
            sel = [r for r in rows if str(r["controller"]) == c and str(r["platform"]) == p]
            x = np.array([_value(r, "slip_rms") for r in sel])
            y = np.array([_value(r, "tracking_rms") for r in sel])
            ok = np.isfinite(x) & np.isfinite(y)
            if not np.any(ok):
                continue
            ax.scatter(
                np.maximum(x[ok], floor),
                np.maximum(y[ok], 1e-6),
                color=colors[c],
                marker=markers[k % len(markers)],
                s=28,
                alpha=0.8,
                edgecolors="none",
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("RMS slip [m/s]")
    ax.set_ylabel("tracking RMS of ‖t* − t*_cmd‖ [m/s]")
    ax.grid(True, which="major", alpha=0.3)
    handles = [Line2D([], [], ls="", marker="o", color=colors[c], label=c) for c in ctl]
    handles += [
        Line2D([], [], ls="", marker=markers[k % len(markers)], color="0.3", label=p)
        for k, p in enumerate(plats)
    ]
    ax.legend(handles=handles, fontsize=7, loc="best", ncols=2)
    ax.set_title(
        (f"{title}: " if title else "")
        + "tracking against slip, every cell (lower left is better)",
        fontsize=10,
    )
    return fig


def _distinct_colors(labels: Sequence[str]) -> dict[str, str]:
    """icmplan.plots' colour of each controller; a label whose colour is taken already (two MPC
    variants) gets the next unused one of a fixed cycle."""
    from icmplan.plots import controller_color

    spare = iter(("tab:cyan", "tab:olive", "tab:pink", "tab:gray", "gold", "navy", "teal"))
    out: dict[str, str] = {}
    for j, c in enumerate(labels):
        color = controller_color(c, j)
        while color in out.values():
            color = next(spare, "k")
        out[c] = color
    return out


def write_figures(
    rows: Sequence[dict[str, Any]], out_dir: Path, title: str = ""
) -> dict[str, Path]:
    """``heatmap_<metric>.png`` per metric of :data:`HEATMAP_METRICS` and
    ``tracking_vs_slip.png`` in ``out_dir`` (created)."""
    from icmplan.plots import save

    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok:
        return {}
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    for metric in HEATMAP_METRICS:
        if metric == "fallback_fraction" and not any(r.get("controller_name") == "mpc" for r in ok):
            continue
        name = f"heatmap_{metric}.png"
        files[f"figures/{name}"] = save(heatmap_figure(rows, metric, title), out_dir / name)
    files["figures/tracking_vs_slip.png"] = save(
        scatter_figure(rows, title), out_dir / "tracking_vs_slip.png"
    )
    return files
