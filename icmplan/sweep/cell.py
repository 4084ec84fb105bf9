"""One cell of a sweep: its inputs (a frozen, picklable :class:`Cell`) and the pure function
that runs it (:func:`run_cell`: cell in, run and result row out).

Every executor (this process, a process pool, Dask workers on other machines) calls the same
:func:`run_cell`, which reads no file and writes none: the scenario and the platform travel
inside the cell, the run comes back with the row, and the caller stores both. So the results do
not depend on which executor ran them, apart from the timing columns (:data:`TIMING_COLUMNS`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import socket
import time
from dataclasses import dataclass, field, replace
from typing import Any

from icmplan.fileio import source_digest
from icmplan.platform import Platform
from icmplan.runfile import Run
from icmplan.scenario import Scenario

__all__ = [
    "PARAM_COLUMNS",
    "THREAD_VARS",
    "TIMING_COLUMNS",
    "Cell",
    "CellResult",
    "CellTimeout",
    "code_version",
    "param_hash",
    "run_cell",
]

#: Columns naming a cell's parameters, in table order.
PARAM_COLUMNS = (
    "cell_id",
    "scenario",
    "platform",
    "controller",
    "controller_name",
    "smooth",
    "seed",
    "settings",
    "scenario_file",
    "param_hash",
)
#: Columns that depend on the machine, its load and the executor, not on the cell's inputs:
#: wall and CPU time of the cell, the share of its wall time it had a CPU, the 1-minute load
#: average when it ended, the worker that ran it and the solver threads it was pinned to, the
#: controller's solve times, and the attempts it took. Results compared across executors leave
#: them out. (The MPC's ``fallback_fraction`` depends on time too when its budget is finite.)
TIMING_COLUMNS = (
    "wall_s",
    "cpu_s",
    "cpu_share",
    "load_1m",
    "worker",
    "threads",
    "attempts",
    "solve_ms_p50",
    "solve_ms_p99",
    "solve_ms_max",
)
#: Environment variables that size the thread pools of OpenMP and the BLAS libraries; a worker
#: sets them to the sweep's ``threads`` before the solver's libraries load.
THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


class CellTimeout(Exception):
    """A cell ran past its time limit (raised between control steps)."""


@dataclass(frozen=True)
class Cell:
    """Everything one simulation of a sweep needs, and its parameters for the table.

    Attributes
    ----------
    cell_id : str
        File-name-safe identifier, unique in the sweep (``runs/<cell_id>.npz``), made of the
        labels: the same labels are the same cell, whose parameters the hash then compares.
    scenario : Scenario
        The command scenario, with ``seed`` applied already.
    scenario_file : str
        Where it came from (for the table; the worker does not read it).
    platform : Platform
        Named by its label (a derived variant gets its own name).
    controller, controller_name : str
        The controller's label (``mpc-rti``) and its :func:`~icmplan.controllers.make_controller`
        name (``mpc``).
    settings : dict
        Keyword settings for ``make_controller`` (JSON values).
    smooth : bool
        Ruckig smoothing between controller and wheel modules.
    seed : int or None
        Noise seed given by the sweep (None: the scenario's own, or a noise-free scenario).
    param_hash : str
        :func:`param_hash` of the inputs.
    threads : int
        Solver threads the cell is pinned to (:data:`THREAD_VARS`).
    """

    cell_id: str
    scenario: Scenario
    scenario_file: str
    platform: Platform
    controller: str
    controller_name: str
    settings: dict[str, Any] = field(default_factory=dict)
    smooth: bool = True
    seed: int | None = None
    param_hash: str = ""
    threads: int = 1

    def params(self) -> dict[str, Any]:
        """The parameter columns of the cell's row (:data:`PARAM_COLUMNS`)."""
        return {
            "cell_id": self.cell_id,
            "scenario": self.scenario.name,
            "platform": self.platform.name,
            "controller": self.controller,
            "controller_name": self.controller_name,
            "smooth": self.smooth,
            "seed": self.seed,
            "settings": json.dumps(self.settings, sort_keys=True),
            "scenario_file": self.scenario_file,
            "param_hash": self.param_hash,
        }

    def __repr__(self) -> str:
        return (
            f"Cell({self.cell_id!r}, scenario={self.scenario.name!r}, "
            f"platform={self.platform.name!r}, controller={self.controller!r}, "
            f"smooth={self.smooth}, seed={self.seed}, hash={self.param_hash})"
        )


@functools.cache
def code_version() -> str:
    """:func:`~icmplan.fileio.source_digest` of the whole package: a cell stored by other
    code (an upgrade, an edit) is not the result this code would give."""
    return source_digest()


def param_hash(
    scenario_digest: str,
    seed: int | None,
    platform: Platform,
    controller_name: str,
    settings: dict[str, Any],
    smooth: bool,
) -> str:
    """16 hex digits of SHA-256 over the inputs that decide a cell's result: the scenario
    file's bytes (``scenario_digest``), the seed, the platform (geometry and limits, not its
    label), the controller and its settings, smoothing, and the code (:func:`code_version`:
    a sweep resumed after an upgrade runs its cells again instead of reusing old results)."""
    plat = platform.to_dict()
    plat.pop("name", None)
    doc = {
        "scenario": scenario_digest,
        "seed": seed,
        "platform": plat,
        "controller": controller_name,
        "settings": settings,
        "smooth": bool(smooth),
        "code": code_version(),
    }
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True)
class CellResult:
    """What :func:`run_cell` returns: the row (parameters, status, metrics, timing) and the
    run (None if the cell failed)."""

    row: dict[str, Any]
    run: Run | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        return self.row.get("status") == "ok"


def pin_threads(threads: int) -> None:
    """Size the solver libraries' thread pools (effective where they are not loaded yet)."""
    for var in THREAD_VARS:
        os.environ[var] = str(threads)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def failed_row(cell: Cell, error: str, **timing: Any) -> dict[str, Any]:
    """The row of a cell that did not finish (its worker died, it timed out, ...)."""
    row = cell.params()
    row.update(status="failed", error=error)
    row.update(timing)
    return row


def run_cell(cell: Cell, timeout_s: float | None = None) -> CellResult:
    """Run one cell: simulate, summarise, and return the run with its row.

    Pure: reads and writes no file; an exception of the simulation is caught and returned as a
    failed row (``status="failed"``, ``error="Type: message"``). ``timeout_s`` (wall time from
    the call) is checked after every control step; past it the cell fails with a timeout.

    The row holds the parameters (:data:`PARAM_COLUMNS`), ``status`` and ``error``, every
    metric of :func:`icmplan.runfile.summarize` (``ok`` rows), and the timing columns of
    :data:`TIMING_COLUMNS`.
    """
    if os.environ.get("OMP_NUM_THREADS") != str(cell.threads):
        pin_threads(cell.threads)
    wall0 = time.perf_counter()
    cpu0 = time.thread_time()
    row = cell.params()
    run: Run | None = None
    try:
        from icmplan.controllers import make_controller
        from icmplan.runfile import summarize
        from icmplan.sim import simulate

        deadline = None if timeout_s is None else wall0 + float(timeout_s)

        def check(k: int, n: int) -> None:
            if deadline is not None and time.perf_counter() > deadline:
                raise CellTimeout(f"timeout: past {timeout_s:g} s at step {k} of {n}")

        platform = cell.platform
        controller = make_controller(cell.controller_name, platform, **cell.settings)
        smoother = None
        if cell.smooth:
            from icmplan.smoothing import RuckigSmoother

            smoother = RuckigSmoother(platform)
        _, commands = cell.scenario.sample(platform.dt)
        run = simulate(
            platform,
            commands,
            controller,
            initial_steer=cell.scenario.initial_steer,
            smoother=smoother,
            scenario=cell.scenario.name,
            progress=check,
        )
        run.meta["sweep"] = {k: v for k, v in cell.params().items() if k != "cell_id"}
        summary = summarize(run)
        row.update(status="ok", error="")
        for key, value in summary.items():
            if key not in ("controller", "scenario"):
                row[key] = value
    except Exception as exc:
        run = None
        row.update(status="failed", error=_one_line(exc))
    wall = time.perf_counter() - wall0
    cpu = time.thread_time() - cpu0
    row.update(
        wall_s=wall,
        cpu_s=cpu,
        cpu_share=cpu / wall if wall > 0 else math.nan,
        load_1m=_load(),
        worker=f"{socket.gethostname()}:{os.getpid()}",
        threads=os.environ.get("OMP_NUM_THREADS", ""),
    )
    return CellResult(row, run)


def _load() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:  # not on every platform
        return math.nan


def with_seed(scenario: Scenario, seed: int | None) -> Scenario:
    """The scenario with its noise seed replaced (unchanged for None)."""
    return scenario if seed is None else replace(scenario, noise_seed=int(seed))
