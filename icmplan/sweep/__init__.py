"""Sweeps: many simulations from one file, on local processes or a Dask cluster.

``icmplan sweep SWEEP.toml --out DIR`` is :func:`load_sweep` (the file, :mod:`.spec`) then
:func:`run_sweep` (the executors, :mod:`.execute`), which calls the pure :func:`run_cell`
(:mod:`.cell`) once per cell and writes the tables (:mod:`.tables`) and figures
(:mod:`.figures`).
"""

from icmplan.sweep.cell import PARAM_COLUMNS, TIMING_COLUMNS, Cell, CellResult, run_cell
from icmplan.sweep.execute import SweepResult, run_sweep
from icmplan.sweep.spec import Sweep, load_sweep, sweep_from_dict

__all__ = [
    "PARAM_COLUMNS",
    "TIMING_COLUMNS",
    "Cell",
    "CellResult",
    "Sweep",
    "SweepResult",
    "load_sweep",
    "run_cell",
    "run_sweep",
    "sweep_from_dict",
]
