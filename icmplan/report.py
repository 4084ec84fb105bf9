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

import ctypes
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from icmplan import plots, sim
from icmplan.controllers import CONTROLLER_NAMES, make_controller
from icmplan.errors import InputError, check_interrupt, deferred_interrupts
from icmplan.fileio import apply_umask, atomic_write_text, probe_folder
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
def _ours(name: str) -> bool:
    """Whether a file in a results folder is one that :func:`run_compare` writes (or a
    temporary file of an earlier, killed one)."""
    return (
        (name.endswith(".npz") and name[:-4] in CONTROLLER_NAMES)
        or name in ("summary.json", "table.txt")
        or name in FIGURES
        or (name.startswith(".") and name.endswith(".tmp"))
    )


def _check_out_dir(out_dir: Path, names: Sequence[str]) -> None:
    """InputError unless ``out_dir`` is, or can be created as, a writable directory. Writes
    nothing (a probe file is created and removed beside it, where the results are staged)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: cannot write results: not a directory")
    if out_dir.is_dir():
        for name in names:
            target = out_dir / name
            if target.is_dir():
                raise InputError(f"{target}: cannot write results: is a directory")
            if target.exists() and not os.access(target, os.W_OK):
                raise InputError(f"{target}: cannot write results: permission denied")
    base = out_dir.parent if str(out_dir.parent) else Path(".")
    while not base.exists():
        if base.parent == base:
            break
        base = base.parent
    if not base.is_dir():
        raise InputError(f"{out_dir}: cannot write results: '{base}' is not a directory")
    probe_folder(base, out_dir, "results")


def _make_dir(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot create output directory ({exc.strerror})") from None


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two directories atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False where
    the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    return rc == 0


def _swap_in(new: Path, out: Path) -> None:
    """Put the complete results folder ``new`` at ``out``, replacing the previous results as a
    set, with interrupts held back.

    A folder that holds only results (or none yet) is exchanged with ``new`` atomically where
    the system can (Linux ``renameat2``), else by two renames (a crash between them leaves the
    previous results in a hidden ``.<name>.old-*`` folder beside ``out``). A folder that also
    holds other files (the scenario, the user's notes) keeps them: the new results are renamed
    into it one by one and the earlier results that are not among them are removed.
    """
    with deferred_interrupts():
        try:
            if not out.exists():
                os.rename(new, out)
                return
            entries = list(out.iterdir())
            if all(e.is_file() and _ours(e.name) for e in entries):
                if _exchange(new, out):
                    shutil.rmtree(new, ignore_errors=True)
                    return
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
                os.rename(out, old / out.name)
                os.rename(new, out)
                shutil.rmtree(old, ignore_errors=True)
                return
            fresh = {e.name for e in new.iterdir()}
            for e in new.iterdir():
                os.replace(e, out / e.name)
            for e in entries:
                if e.is_file() and _ours(e.name) and e.name not in fresh:
                    e.unlink()
            shutil.rmtree(new, ignore_errors=True)
        except OSError as exc:
            raise InputError(f"{out}: cannot replace the results ({exc.strerror})") from None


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


def _write_results(
    stage: Path,
    scen: Scenario,
    plat: Platform,
    smooth: bool,
    order: Sequence[str],
    runs: dict[str, Run],
    summaries: dict[str, dict[str, Any]],
    failures: dict[str, str],
    table: str,
    figures: bool,
    dpi: float,
) -> list[str]:
    """Write every result file into the (new, empty) folder ``stage``; returns their names."""
    written: list[str] = []
    for name in order:
        if name in runs:
            runs[name].save(stage / f"{name}.npz")
            written.append(f"{name}.npz")
    summary_doc = {
        "scenario": scen.name,
        "scenario_source": scen.source,
        "platform": plat.name,
        "smooth": smooth,
        "controllers": {n: summaries[n] for n in order if n in summaries},
        "failed": {n: failures[n] for n in order if n in failures},
    }
    write_summary_json(summary_doc, stage / "summary.json")
    written.append("summary.json")
    atomic_write_text(stage / "table.txt", table)
    written.append("table.txt")
    if runs and figures:
        ok = [n for n in order if n in runs]
        rs = [runs[n] for n in ok]
        suffix = f" ({'Ruckig-smoothed' if smooth else 'not smoothed'})"
        scen_title = f"{scen.name}{suffix}: "
        makers: dict[str, Callable[[], Any]] = {
            "path.png": lambda: plots.path_figure(
                rs, ok, title=scen_title + "robot path in the world frame"
            ),
            "icm.png": lambda: plots.icm_figure(
                rs,
                plat,
                ok,
                title=scen_title + f"spherical ICM of the controller output "
                f"(d_max = {plat.d_max:.3f} m)",
            ),
            "steering.png": lambda: plots.steering_figure(
                rs, plat, ok, title=scen_title + "steering setpoints per wheel"
            ),
            "drive.png": lambda: plots.drive_figure(
                rs, plat, ok, title=scen_title + "drive setpoints per wheel (at the contact point)"
            ),
            "slip.png": lambda: plots.slip_figure(
                rs, ok, title=scen_title + "slip: disagreement of the wheels with one rigid motion"
            ),
        }
        for fname, make in makers.items():
            plots.save(make(), stage / fname, dpi=dpi)
            written.append(fname)
    return written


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

    (Long: one sequence of validate, run each controller, write every file into a temporary
    folder and swap it in as a set; its order is what keeps an interrupted or failed compare
    from leaving a mixed folder.)

    Parameters
    ----------
    platform : Platform, preset name or platform TOML path
    scenario : Scenario or path of a scenario file (a command profile, not a [poses] task)
    controllers : sequence of str
        Names for :func:`icmplan.controllers.make_controller` (``"raw"``, ``"cartesian"``,
        ``"spherical"``, ``"pid"``, ``"mpc"``), in the order of the table's columns; a
        comma-separated string is accepted too.
    out_dir : path
        Directory for the results, replaced as a whole: everything is written into a
        temporary folder beside it, which is then swapped in (atomically on Linux), so an
        interrupted or failed comparison leaves the previous results exactly as they were and
        a rerun leaves no stale file of an earlier one (other files in the folder are kept).
        Written there:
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
            check_interrupt()  # an interrupt inside a solver is no controller failure
            failures[name] = f"{type(exc).__name__}: {exc}"

    sim.initial_angles(plat, scen.initial_steer, scen.source or scen.name)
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
            check_interrupt()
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
    _make_dir(out.parent if str(out.parent) else Path("."))
    try:
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    except OSError as exc:
        raise InputError(f"{out}: cannot write results ({exc.strerror})") from None
    try:
        names_written = _write_results(
            stage, scen, plat, smooth, order, runs, summaries, failures, table, figures, dpi
        )
        for fname in names_written:
            apply_umask(stage / fname)
        apply_umask(stage, directory=True)
        _swap_in(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    written = {fname: out / fname for fname in names_written}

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
