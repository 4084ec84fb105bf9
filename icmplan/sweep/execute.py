"""Running a sweep's cells: in this process, on a local process pool, or on Dask distributed.

:func:`run_sweep` hands each cell to :func:`~icmplan.sweep.cell.run_cell` (or another picklable
cell function with its signature) on the chosen executor and stores each result as it arrives:
``DIR/runs/<cell_id>.npz`` (the run) and then ``DIR/cells/<cell_id>.json`` (its row), each
written atomically, so a row on disk means a complete cell. A re-run reuses every ``ok`` row
whose parameter hash matches and whose run file exists (``force`` redoes them); failed cells are
run again.

Failures do not stop the sweep. A cell whose simulation raises, or runs past ``cell_timeout``
(checked between control steps), comes back as a failed row. On the process pool a worker that
dies (a crash in the solver, ``os._exit``) breaks the pool: the pool is restarted, and the cells
that were running are run again one at a time, so the cell that kills its worker is recorded as
failed and the others finish; a cell stuck inside one control step past ``1.5·cell_timeout +
5`` s has its worker killed. On Dask a killed worker's cells are rescheduled by Dask itself, once
(``distributed.scheduler.allowed-failures = 1`` on a local cluster), then recorded as failed
(``KilledWorker``). Ctrl-C stops the executor and returns with every finished cell kept.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import signal
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from icmplan.errors import InputError
from icmplan.runfile import write_summary_json
from icmplan.sweep.cell import THREAD_VARS, Cell, CellResult, failed_row, run_cell
from icmplan.sweep.spec import Sweep

__all__ = ["CellFunction", "Executor", "SweepResult", "expected_cost", "run_sweep"]

#: ``cell_function(cell, timeout_s) -> CellResult``; module-level, so that it pickles.
CellFunction = Callable[[Cell, float | None], CellResult]
#: ``"inline"`` (this process, no isolation), ``"process"`` (local process pool) or
#: ``"dask"`` (a ``dask.distributed`` cluster: ``scheduler="local"`` or an address).
Executor = Literal["inline", "process", "dask"]
#: Called once per cell as it is settled: ``(row, reused)``.
OnCell = Callable[[dict[str, Any], bool], None]

_DASK_HINT = "install the optional extra: pip install 'icmplan[dask]'"


@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    out_dir : Path
    rows : list of dict
        One row per settled cell, in the sweep's cell order (cells not settled, after an
        interrupt, are missing).
    total : int
        Cells in the sweep.
    reused : int
        Rows taken from an earlier run (same parameter hash).
    interrupted : bool
        Stopped by Ctrl-C.
    executor : str
    elapsed_s : float
        Wall time of the run, s.
    files : dict
        Name -> path of the tables and figures written.
    """

    out_dir: Path
    rows: list[dict[str, Any]]
    total: int
    reused: int = 0
    interrupted: bool = False
    executor: str = "process"
    elapsed_s: float = 0.0
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def failed(self) -> int:
        return sum(1 for r in self.rows if r.get("status") != "ok")

    @property
    def success(self) -> bool:
        return not self.interrupted and self.failed == 0 and len(self.rows) == self.total

    @property
    def status(self) -> str:
        if self.interrupted:
            return "interrupted"
        return "ok" if self.failed == 0 else "failed"

    @property
    def message(self) -> str:
        ran = len(self.rows) - self.reused
        head = (
            f"{len(self.rows)} of {self.total} cells done ({ran} run, {self.reused} reused) "
            f"in {self.elapsed_s:.1f} s on {self.executor}"
        )
        if self.interrupted:
            return f"interrupted: {head}; run the sweep again to do the rest"
        if self.failed:
            return f"{self.failed} of {self.total} cells failed; {head}"
        return head

    def __repr__(self) -> str:
        return (
            f"SweepResult(status={self.status!r}, total={self.total}, done={len(self.rows)}, "
            f"failed={self.failed}, reused={self.reused}, out_dir={str(self.out_dir)!r})"
        )


# --------------------------------------------------------------------------- the store
class Store:
    """``DIR/cells/<id>.json`` rows and ``DIR/runs/<id>.npz`` runs, written atomically."""

    def __init__(self, out_dir: Path) -> None:
        self.out = out_dir
        self.cells = out_dir / "cells"
        self.runs = out_dir / "runs"

    def prepare(self) -> None:
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"{self.out}: cannot write results: not a directory")
        for d in (self.out, self.cells, self.runs):
            try:
                d.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(f"{d}: cannot create output directory ({exc.strerror})") from None
        try:
            fd, probe = tempfile.mkstemp(prefix=".icmplan-sweep.", suffix=".probe", dir=self.cells)
        except OSError as exc:
            raise InputError(f"{self.out}: cannot write results ({exc.strerror})") from None
        os.close(fd)
        os.unlink(probe)

    def existing(self, cell: Cell) -> dict[str, Any] | None:
        """The stored ``ok`` row of this cell with the same parameter hash, else None."""
        path = self.cells / f"{cell.cell_id}.json"
        try:
            row = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(row, dict):
            return None
        if row.get("param_hash") != cell.param_hash or row.get("status") != "ok":
            return None
        if not (self.out / str(row.get("run_file", ""))).is_file():
            return None
        return row

    def put(self, result: CellResult) -> dict[str, Any]:
        row = dict(result.row)
        cell_id = str(row["cell_id"])
        if result.run is not None:
            result.run.save(self.runs / f"{cell_id}.npz")
            row["run_file"] = f"runs/{cell_id}.npz"
        else:
            row["run_file"] = ""
        write_summary_json(row, self.cells / f"{cell_id}.json")
        return row


# --------------------------------------------------------------------------- entry point
def run_sweep(
    sweep: Sweep,
    out_dir: str | Path,
    *,
    executor: Executor = "process",
    jobs: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    cell_timeout: float | None = None,
    on_cell: OnCell | None = None,
    cell_function: CellFunction = run_cell,
    tables: bool = True,
    figures: bool = True,
) -> SweepResult:
    """Run every cell of ``sweep`` not done already and write the results under ``out_dir``.

    Parameters
    ----------
    sweep : Sweep
    out_dir : path
        ``runs/``, ``cells/``, and (``tables``) ``results.csv``, ``results.parquet``,
        ``results.md``, (``figures``) ``figures/*.png``.
    executor : "inline" | "process" | "dask"
    jobs : int, optional
        Worker processes of the pool, or of a local Dask cluster (default: the CPU count).
    scheduler : str, optional
        Dask only: ``"local"`` (a ``LocalCluster`` of ``jobs`` single-threaded workers) or a
        scheduler address ``tcp://HOST:PORT``.
    force : bool
        Run every cell again, ignoring stored results.
    cell_timeout : float, optional
        Wall-time limit of one cell, s.
    on_cell : callable(row, reused), optional
        Called for every settled cell (progress bars, tests).
    cell_function : callable
        What runs a cell (default :func:`run_cell`); must pickle by reference.

    Returns
    -------
    SweepResult
    """
    if cell_timeout is not None and not (cell_timeout > 0 and math.isfinite(cell_timeout)):
        raise InputError(f"--cell-timeout must be positive, got {cell_timeout!r}")
    n_jobs = jobs if jobs is not None else (os.cpu_count() or 1)
    if n_jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {jobs}")
    if executor == "dask":
        _import_dask()  # fail before anything is written when the extra is missing
    elif executor not in ("inline", "process"):
        raise InputError(f"unknown executor {executor!r} (inline, process, dask)")
    out = Path(out_dir)
    store = Store(out)
    store.prepare()
    t0 = time.perf_counter()
    rows: dict[str, dict[str, Any]] = {}
    todo: list[Cell] = []
    for cell in sweep.cells:
        row = None if force else store.existing(cell)
        if row is not None:
            rows[cell.cell_id] = row
            if on_cell is not None:
                on_cell(row, True)
        else:
            todo.append(cell)
    reused = len(rows)
    # Longest first: a long cell started last would leave the other workers idle at the end.
    todo.sort(key=expected_cost, reverse=True)

    def settle(result: CellResult) -> None:
        cell_id = str(result.row["cell_id"])
        if cell_id in rows:  # a result Dask recomputed after a worker died: keep the first
            return
        row = store.put(result)
        rows[cell_id] = row
        if on_cell is not None:
            on_cell(row, False)

    interrupted = False
    name: str = executor
    try:
        if not todo:
            pass
        elif executor == "inline":
            for cell in todo:
                r = cell_function(cell, cell_timeout)
                r.row.setdefault("attempts", 1)
                settle(r)
        elif executor == "process":
            name = f"process pool ({n_jobs} workers)"
            _run_pool(todo, n_jobs, sweep.threads, cell_timeout, cell_function, settle)
        else:
            name = _run_dask(
                todo, n_jobs, scheduler, sweep.threads, cell_timeout, cell_function, settle
            )
    except KeyboardInterrupt:
        interrupted = True
    ordered = [rows[c.cell_id] for c in sweep.cells if c.cell_id in rows]
    result = SweepResult(
        out_dir=out,
        rows=ordered,
        total=len(sweep.cells),
        reused=reused,
        interrupted=interrupted,
        executor=name if todo else "stored results",
        elapsed_s=time.perf_counter() - t0,
    )
    if tables and ordered:
        from icmplan.sweep.tables import write_tables

        result.files.update(write_tables(ordered, out, title=sweep.name))
        if figures and not interrupted:
            from icmplan.sweep.figures import write_figures

            result.files.update(write_figures(ordered, out / "figures", title=sweep.name))
    return result


def expected_cost(cell: Cell) -> float:
    """A rough guess of a cell's run time, for ordering only: its control steps, times 30 for
    the MPC (a solve per step against a few vector operations)."""
    steps = max(1.0, cell.scenario.duration * cell.platform.control_rate)
    return steps * (30.0 if cell.controller_name == "mpc" else 1.0)


# --------------------------------------------------------------------------- process pool
@contextmanager
def _thread_env(threads: int) -> Iterator[None]:
    """The thread variables set for the workers started meanwhile (they inherit them)."""
    old = {v: os.environ.get(v) for v in THREAD_VARS}
    for v in THREAD_VARS:
        os.environ[v] = str(threads)
    try:
        yield
    finally:
        for v, value in old.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value


def _worker_init() -> None:
    # Ctrl-C goes to the whole process group: the parent stops the pool, the workers don't
    # print tracebacks of their own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _new_pool(jobs: int) -> ProcessPoolExecutor:
    # spawn: a fresh interpreter per worker, so the thread variables apply before numpy and
    # CasADi load, and no lock held by a thread of this process is copied into a fork.
    return ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_worker_init,
    )


def _kill_pool(pool: ProcessPoolExecutor) -> None:
    """Stop the pool now, running cells included (ProcessPoolExecutor cannot cancel a running
    call; Python 3.14 has ``terminate_workers``, before that the processes are private)."""
    terminate = getattr(pool, "terminate_workers", None)
    if callable(terminate):
        terminate()
    else:
        for proc in list(getattr(pool, "_processes", {}).values()):
            if proc.is_alive():
                proc.kill()
    pool.shutdown(wait=True, cancel_futures=True)


def _hard_limit(cell_timeout: float | None) -> float | None:
    return None if cell_timeout is None else 1.5 * cell_timeout + 5.0


def _run_pool(
    cells: Sequence[Cell],
    jobs: int,
    threads: int,
    cell_timeout: float | None,
    fn: CellFunction,
    settle: Callable[[CellResult], None],
) -> None:
    """Run ``cells`` on a pool of ``jobs`` processes, each result to ``settle``.

    One loop that owns the pool's whole life (submit, wait, time out, rebuild the pool after a
    worker died, rerun suspects one at a time): long, but split it would pass the same queues
    and counters through every piece.
    """
    queue: deque[Cell] = deque(cells)
    suspects: deque[Cell] = deque()  # running when a worker died: rerun one at a time
    attempts: dict[str, int] = {}
    hard = _hard_limit(cell_timeout)
    with _thread_env(threads):
        pool = _new_pool(jobs)
        inflight: dict[Future[CellResult], tuple[Cell, float, bool]] = {}

        def submit(source: deque[Cell], isolated: bool) -> bool:
            """Start the next cell of ``source``; False (the cell put back) if the pool broke
            since the last wait (a worker died before its future reported it)."""
            cell = source.popleft()
            try:
                fut = pool.submit(fn, cell, cell_timeout)
            except BrokenProcessPool:
                source.appendleft(cell)
                return False
            attempts[cell.cell_id] = attempts.get(cell.cell_id, 0) + 1
            inflight[fut] = (cell, time.monotonic(), isolated)
            return True

        try:
            while queue or suspects or inflight:
                started_ok = True
                if suspects and not inflight:
                    started_ok = submit(suspects, True)
                isolated = bool(suspects) or any(iso for _, _, iso in inflight.values())
                while started_ok and not isolated and queue and len(inflight) < jobs:
                    started_ok = submit(queue, False)
                done, _ = wait(list(inflight), timeout=0.25, return_when=FIRST_COMPLETED)
                broken = not started_ok
                for fut in done:
                    cell, started, iso = inflight.pop(fut)
                    try:
                        res = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        if iso:
                            settle(
                                _failed(
                                    cell,
                                    "worker died (the process running the cell exited)",
                                    started,
                                    attempts,
                                )
                            )
                        else:
                            suspects.append(cell)
                        continue
                    except Exception as exc:  # e.g. an input that does not pickle
                        settle(_failed(cell, f"{type(exc).__name__}: {exc}", started, attempts))
                        continue
                    res.row["attempts"] = attempts[cell.cell_id]
                    settle(res)
                if hard is not None and not broken:
                    now = time.monotonic()
                    late = [f for f, (_, s, _) in inflight.items() if now - s > hard]
                    if late:
                        for f in late:
                            cell, started, _ = inflight.pop(f)
                            settle(
                                _failed(
                                    cell,
                                    f"timeout: past {cell_timeout:g} s (stuck in "
                                    "one control step; its worker was killed)",
                                    started,
                                    attempts,
                                )
                            )
                        for cell, _, _ in inflight.values():
                            queue.appendleft(cell)  # innocent: run again, not as suspects
                        inflight.clear()
                        _kill_pool(pool)
                        pool = _new_pool(jobs)
                if broken:
                    # Every call in flight fails with the pool; collect them as suspects.
                    if inflight:
                        wait(list(inflight))
                    for cell, started, iso in inflight.values():
                        if iso:
                            settle(_failed(cell, "worker died", started, attempts))
                        else:
                            suspects.append(cell)
                    inflight.clear()
                    pool.shutdown(wait=True, cancel_futures=True)
                    pool = _new_pool(jobs)
        except BaseException:
            _kill_pool(pool)
            raise
        pool.shutdown(wait=True)


def _failed(cell: Cell, error: str, started: float, attempts: dict[str, int]) -> CellResult:
    return CellResult(
        failed_row(
            cell,
            error,
            wall_s=time.monotonic() - started,
            attempts=attempts.get(cell.cell_id, 1),
        )
    )


# --------------------------------------------------------------------------- Dask
def _import_dask() -> Any:
    try:
        import dask
        import dask.distributed
    except ImportError as exc:
        raise InputError(
            f"--dask/--scheduler need Dask distributed ({exc}); {_DASK_HINT}"
        ) from None
    return dask


def _run_dask(
    cells: Sequence[Cell],
    jobs: int,
    scheduler: str | None,
    threads: int,
    cell_timeout: float | None,
    fn: CellFunction,
    settle: Callable[[CellResult], None],
) -> str:
    dask = _import_dask()
    from dask.distributed import Client, LocalCluster, as_completed

    env = {v: str(threads) for v in THREAD_VARS}
    cluster = None
    target = scheduler or "local"
    # A killed worker's tasks are rescheduled once, then fail with KilledWorker (the default,
    # 3, would rerun a cell that crashes its worker three more times).
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        if target == "local":
            cluster = LocalCluster(
                n_workers=jobs,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                env=env,
            )
            client = Client(cluster)
            name = f"dask LocalCluster ({jobs} workers)"
        else:
            try:
                client = Client(target, timeout=30)
            except OSError as exc:
                raise InputError(f"--scheduler: cannot reach {target} ({exc})") from None
            name = f"dask scheduler {target}"
    by_key: dict[str, Cell] = {}
    futures = []
    try:
        for cell in cells:
            key = f"icmplan-cell-{cell.cell_id}-{cell.param_hash}"
            by_key[key] = cell
            futures.append(client.submit(fn, cell, cell_timeout, key=key, pure=False))
        started = time.monotonic()
        for fut in as_completed(futures):
            cell = by_key[fut.key]
            try:
                res = fut.result()
            except Exception as exc:
                kind = type(exc).__name__
                hint = " (its worker died twice)" if kind == "KilledWorker" else ""
                res = CellResult(
                    failed_row(cell, f"{kind}{hint}: {exc}", wall_s=time.monotonic() - started)
                )
            res.row.setdefault("attempts", None)
            settle(res)
            fut.release()
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return name
