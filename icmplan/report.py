"""Compare controllers on one scenario: run each, write run files, summary, table and figures.

:func:`run_compare` is what ``icmplan compare`` does. Every controller sees the same commands on
the same platform (with Ruckig smoothing of its setpoints, if asked); its run goes to
``<controller>.npz``, the metrics of all runs to ``summary.json`` and ``table.txt`` (the table
printed on the terminal), and the figures of :mod:`icmplan.plots` to PNG files. A controller
that raises is reported as failed and does not take the others' results with it; bad input
(an unknown controller, a pose task, an output directory that cannot be written) raises
:class:`~icmplan.errors.InputError` before anything is run or written.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from icmplan import plots, sim
from icmplan.controllers import make_controller
from icmplan.errors import InputError
from icmplan.platform import Platform, load_platform
from icmplan.runfile import Run, format_summary, summarize, write_summary_json
from icmplan.scenario import Scenario, load_scenario

__all__ = ["FIGURES", "CompareResult", "ProgressFactory", "run_compare"]

#: A per-controller progress callback factory: given the controller's name, returns the
#: ``progress(k, n)`` callable handed to :func:`~icmplan.sim.simulate` (or None). If the
#: returned object has a ``close()`` method it is called when that run ends.
ProgressFactory = Callable[[str], Callable[[int, int], None] | None]

#: The figures written by :func:`run_compare`: file name -> what it shows.
FIGURES = {
    "path.png": "robot path in the world frame with heading arrows and the planar ICM track",
    "icm.png": "spherical ICM (rho, phi, theta) over time, with the command's ICM",
    "steering.png": "steering angle, rate and acceleration per wheel, with limits",
    "drive.png": "drive speed and acceleration per wheel, with limits",
    "slip.png": "slip over time (log scale)",
}

Status = Literal["ok", "partial", "failed"]


@dataclass(frozen=True)
class CompareResult:
    """What :func:`run_compare` did.

    Attributes
    ----------
    out_dir : Path
    scenario, platform : str
        Names of the scenario and the platform.
    controllers : tuple of str
        The controllers asked for, in order.
    smooth : bool
        Whether Ruckig smoothing was applied to each controller's setpoints.
    summaries : dict
        Controller name -> summary (:func:`icmplan.runfile.summarize`), for the runs that
        completed.
    failures : dict
        Controller name -> ``"ExceptionType: message"`` for those that raised.
    files : dict
        File name (``"raw.npz"``, ``"summary.json"``, ``"table.txt"``, ``"path.png"``, ...) ->
        path written.
    table : str
        The comparison table (the text of ``table.txt``).
    runs : dict
        Controller name -> :class:`~icmplan.runfile.Run`.
    """

    out_dir: Path
    scenario: str
    platform: str
    controllers: tuple[str, ...]
    smooth: bool
    summaries: dict[str, dict[str, Any]]
    failures: dict[str, str]
    files: dict[str, Path]
    table: str
    runs: dict[str, Run] = field(default_factory=dict, repr=False)

    @property
    def status(self) -> Status:
        """``"ok"`` if every controller ran, ``"partial"`` if some failed, ``"failed"`` if all."""
        if not self.failures:
            return "ok"
        return "partial" if self.summaries else "failed"

    @property
    def success(self) -> bool:
        return not self.failures

    @property
    def message(self) -> str:
        done = f"{len(self.summaries)} of {len(self.controllers)} controllers ran"
        if not self.failures:
            return f"{done}; results in {self.out_dir}"
        failed = "; ".join(f"{k}: {v}" for k, v in self.failures.items())
        return f"{done}; failed: {failed}; results in {self.out_dir}"

    def __repr__(self) -> str:
        return (
            f"CompareResult(status={self.status!r}, scenario={self.scenario!r}, "
            f"platform={self.platform!r}, controllers={list(self.controllers)}, "
            f"failures={sorted(self.failures)}, out_dir={str(self.out_dir)!r}, "
            f"files={len(self.files)})"
        )


# --------------------------------------------------------------------------- output directory
def _check_out_dir(out_dir: Path, names: Sequence[str]) -> None:
    """InputError unless ``out_dir`` is, or can be created as, a writable directory. Writes
    nothing (a probe file is created and removed in the nearest existing ancestor)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: cannot write results: not a directory")
    base = out_dir
    while not base.exists():
        if base.parent == base:
            break
        base = base.parent
    if not base.is_dir():
        raise InputError(f"{out_dir}: cannot write results: '{base}' is not a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".icmplan-compare.", suffix=".probe", dir=base)
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot write results ({exc.strerror})") from None
    os.close(fd)
    os.unlink(probe)
    if out_dir.is_dir():
        for name in names:
            target = out_dir / name
            if target.is_dir():
                raise InputError(f"{target}: cannot write results: is a directory")
            if target.exists() and not os.access(target, os.W_OK):
                raise InputError(f"{target}: cannot write results: permission denied")


def _make_dir(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot create output directory ({exc.strerror})") from None


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically: a temporary file beside ``path`` renamed onto it."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise InputError(f"{path}: cannot write ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------- table
def _table(
    scenario: str,
    platform: str,
    smooth: bool,
    order: Sequence[str],
    summaries: dict[str, dict[str, Any]],
    failures: dict[str, str],
) -> str:
    head = f"platform: {platform}   smoothing: {'Ruckig' if smooth else 'off'}"
    columns = [(name, summaries.get(name, {})) for name in order]
    text = format_summary(columns) if summaries else f"scenario: {scenario}"
    lines = [head, text]
    if failures:
        lines.append("")
        for name in order:
            if name in failures:
                lines.append(f"FAILED {name}: {failures[name]} (no run file written)")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- the comparison
def _controller_names(controllers: Sequence[str] | str) -> tuple[str, ...]:
    if isinstance(controllers, str):
        controllers = controllers.split(",")
    names = tuple(str(c).strip() for c in controllers)
    if not names or any(not n for n in names):
        raise InputError(
            f"--controllers: give a comma-separated list of names, got {controllers!r}"
        )
    seen: set[str] = set()
    for n in names:
        if n in seen:
            raise InputError(f"--controllers: '{n}' is listed twice")
        seen.add(n)
    return names


def run_compare(
    platform: Platform | str | Path,
    scenario: Scenario | str | Path,
    controllers: Sequence[str],
    out_dir: str | Path,
    *,
    smooth: bool = True,
    progress: ProgressFactory | None = None,
    figures: bool = True,
    dpi: float = 110.0,
    settings: Mapping[str, Mapping[str, Any]] | None = None,
    preview: bool = False,
) -> CompareResult:
    """Run each controller on the same scenario and platform and write the comparison.

    Parameters
    ----------
    platform : Platform, preset name or platform TOML path
    scenario : Scenario or path of a scenario file (a command profile, not a [poses] task)
    controllers : sequence of str
        Names for :func:`icmplan.controllers.make_controller` (``"raw"``, ``"cartesian"``,
        ``"spherical"``, ``"pid"``, ``"mpc"``), in the order of the table's columns; a
        comma-separated string is accepted too.
    out_dir : path
        Directory for the results (created if missing). Written there, each atomically:
        ``<controller>.npz`` per completed run, ``summary.json`` (``scenario``, ``platform``,
        ``smooth``, ``controllers``: name -> summary, ``failed``: name -> message),
        ``table.txt``, and the figures of :data:`FIGURES` (if ``figures`` and at least one run
        completed).
    smooth : bool
        Apply :class:`icmplan.smoothing.RuckigSmoother` between controller and wheel modules.
    progress : callable(name) -> callable(k, n), optional
        Per-run progress callback factory (see :data:`ProgressFactory`).
    figures : bool
        Write the PNG figures (default); False writes only runs, summary and table.
    dpi : float
        Resolution of the figures.
    settings : mapping, optional
        Controller name -> keyword settings for :func:`make_controller` (e.g.
        ``{"mpc": {"solver": "rti"}}``).
    preview : bool
        Let the controllers that can (the MPC, with ``preview=True`` in its settings) see the
        command's future; default off (a robot does not know it, SPEC §6).

    Returns
    -------
    CompareResult
        Its ``table`` is the text to print; ``failures`` names the controllers that raised.

    Raises
    ------
    InputError
        Before anything is run or written: unknown or repeated controller names, a scenario
        that cannot be read or is a pose task, an output directory that cannot be written.
        During a run: an InputError from the simulation (bad input, not a controller fault).
    """
    plat = load_platform(platform)
    scen = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if scen.is_pose_task:
        raise InputError(
            f"{scen.source or scen.name}: a [poses] task has no commands to compare controllers "
            "on; plan it with 'icmplan plan'"
        )
    names = _controller_names(controllers)
    out = Path(out_dir)
    files = [f"{n}.npz" for n in names] + ["summary.json", "table.txt"]
    if figures:
        files += list(FIGURES)
    _check_out_dir(out, files)

    built: dict[str, Any] = {}
    failures: dict[str, str] = {}
    for name in names:
        try:
            built[name] = make_controller(name, plat, **dict((settings or {}).get(name, {})))
        except InputError:
            raise
        except Exception as exc:
            failures[name] = f"{type(exc).__name__}: {exc}"

    _, commands = scen.sample(plat.dt)
    runs: dict[str, Run] = {}
    summaries: dict[str, dict[str, Any]] = {}
    for name in names:
        if name not in built:
            continue
        smoother = None
        if smooth:
            from icmplan.smoothing import RuckigSmoother

            smoother = RuckigSmoother(plat)
        callback = progress(name) if progress is not None else None
        try:
            run = sim.simulate(
                plat,
                commands,
                built[name],
                initial_steer=scen.initial_steer,
                smoother=smoother,
                scenario=scen.name,
                preview=True if preview else None,
                progress=callback,
            )
            summary = summarize(run)
        except InputError:
            raise
        except Exception as exc:
            failures[name] = f"{type(exc).__name__}: {exc}"
            continue
        finally:
            close = getattr(callback, "close", None)
            if callable(close):
                close()
        runs[name] = run
        summaries[name] = summary

    order = list(names)
    table = _table(scen.name, plat.name, smooth, order, summaries, failures)
    _make_dir(out)
    written: dict[str, Path] = {}
    for name in order:
        if name in runs:
            path = out / f"{name}.npz"
            runs[name].save(path)
            written[path.name] = path
    summary_doc = {
        "scenario": scen.name,
        "scenario_source": scen.source,
        "platform": plat.name,
        "smooth": smooth,
        "controllers": {n: summaries[n] for n in order if n in summaries},
        "failed": {n: failures[n] for n in order if n in failures},
    }
    path = out / "summary.json"
    write_summary_json(summary_doc, path)
    written[path.name] = path
    path = out / "table.txt"
    _write_text(path, table)
    written[path.name] = path

    if runs and figures:
        ok = [n for n in order if n in runs]
        rs = [runs[n] for n in ok]
        suffix = f" ({'Ruckig-smoothed' if smooth else 'not smoothed'})"
        scen_title = f"{scen.name}{suffix}: "
        figs = {
            "path.png": plots.path_figure(
                rs, ok, title=scen_title + "robot path in the world frame"
            ),
            "icm.png": plots.icm_figure(
                rs,
                plat,
                ok,
                title=scen_title + f"spherical ICM of the controller output "
                f"(d_max = {plat.d_max:.3f} m)",
            ),
            "steering.png": plots.steering_figure(
                rs, plat, ok, title=scen_title + "steering setpoints per wheel"
            ),
            "drive.png": plots.drive_figure(
                rs, plat, ok, title=scen_title + "drive setpoints per wheel (at the contact point)"
            ),
            "slip.png": plots.slip_figure(
                rs, ok, title=scen_title + "slip: disagreement of the wheels with one rigid motion"
            ),
        }
        for fname, fig in figs.items():
            written[fname] = plots.save(fig, out / fname, dpi=dpi)

    return CompareResult(
        out_dir=out,
        scenario=scen.name,
        platform=plat.name,
        controllers=names,
        smooth=smooth,
        summaries=summaries,
        failures={n: failures[n] for n in order if n in failures},
        files=written,
        table=table,
        runs=runs,
    )
