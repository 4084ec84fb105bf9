"""Sweep throughput: serial against 2 local processes, Dask against the process pool, and a
cluster on paper.

1. The README sweep (problems/sweeps/readme.toml; ``--scenarios K`` keeps its first K
   scenarios, default 3, with all controllers and both limit sets) in this process, serially,
   and on 2 local processes, in turns over ``--chunks`` slices of the cells so that a changing
   load weighs on both alike: the ratio of wall times (goal ≤ 0.55).
2. The same cells on a Dask LocalCluster of 4 workers: which cells' results (every column but
   the timing ones) differ from the process pool's.
3. Per-cell cost of each executor: tiny cells (one control step of ``cartesian``), N and 3N
   of them; the slope of wall time over N is the cost of one cell, start-up excluded (its own
   few milliseconds of work and storage included, the same on every executor), so the slopes'
   difference is Dask's overhead over the process pool (goal < 50 ms).
4. A cluster on paper: cells/s per worker (from 1.) and the per-task overhead (from 3.), and
   the time of a 10,000-cell sweep on 8 and 64 workers.

    python scripts/bench_sweep.py [--scenarios K] [--chunks C] [--quick]

The machine is shared: every number depends on its load (printed with them).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from icmplan.sweep import TIMING_COLUMNS, Sweep, load_sweep, run_sweep, sweep_from_dict
from icmplan.sweep.execute import expected_cost

ROOT = Path(__file__).resolve().parent.parent


def _load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f} {b:.2f} {c:.2f} on {os.cpu_count()} CPUs"


def _subset(sweep: Sweep, k: int | None) -> Sweep:
    if k is None:
        return sweep
    names = list(dict.fromkeys(c.scenario.name for c in sweep.cells))[:k]
    return replace(sweep, cells=tuple(c for c in sweep.cells if c.scenario.name in names))


def _stable(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    drop = set(TIMING_COLUMNS) | {"run_file"}
    return {r["cell_id"]: {k: v for k, v in r.items() if k not in drop} for r in rows}


def _budgeted(cell: Any) -> bool:
    """An MPC cell with a finite time budget: its fallbacks, so its results, depend on time."""
    budget = cell.settings.get("budget_ms")
    return cell.controller_name == "mpc" and (budget is None or budget < 1e8)


def _tiny(n: int, tmp: Path) -> Sweep:
    tmp.mkdir(parents=True, exist_ok=True)
    scen = tmp / "tiny.toml"
    scen.write_text('name = "tiny"\nduration = 0.02\n[commands]\npoints = [[0, 0.1, 0, 0]]\n')
    data = {
        "name": "tiny",
        "scenarios": [str(scen)],
        "controllers": [{"name": "cartesian", "label": f"c{i}", "tau": 0.1} for i in range(n)],
        "smooth": False,
    }
    return sweep_from_dict(data, base=tmp, where="tiny")


def _timed(sweep: Sweep, out: Path, **kw: Any) -> tuple[float, list[dict[str, Any]]]:
    t0 = time.perf_counter()
    res = run_sweep(sweep, out, figures=False, tables=False, **kw)
    wall = time.perf_counter() - t0
    if res.failed:
        bad = [r for r in res.rows if r["status"] != "ok"][:3]
        print(f"  ! {res.failed} cells failed: {[r['error'] for r in bad]}")
    return wall, res.rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--scenarios",
        type=int,
        default=3,
        help="keep the first K scenarios of the readme sweep (default: 3; 10 = all)",
    )
    ap.add_argument("--chunks", type=int, default=4, help="serial/pool turns in part 1")
    ap.add_argument("--quick", action="store_true", help="the quick sweep, and fewer tiny cells")
    ap.add_argument("--dask-workers", type=int, default=4)
    ap.add_argument(
        "--overhead-only",
        type=float,
        default=None,
        metavar="S",
        help="only parts 3 and 4, with S seconds of worker time per cell for the extrapolation",
    )
    args = ap.parse_args(argv)
    try:
        import dask.distributed  # noqa: F401

        have_dask = True
    except ImportError:
        have_dask = False
        print("dask not installed (pip install 'icmplan[dask]'): Dask parts skipped")

    if args.overhead_only is not None:
        with tempfile.TemporaryDirectory(prefix="bench_sweep.") as tmp_s:
            _overhead(Path(tmp_s), args.quick, have_dask, args.overhead_only)
        return 0
    if args.quick:
        sweep = load_sweep(ROOT / "problems" / "sweeps" / "quick.toml")
    else:
        sweep = _subset(load_sweep(ROOT / "problems" / "sweeps" / "readme.toml"), args.scenarios)
    n = len(sweep.cells)
    what = "quick sweep" if args.quick else f"readme sweep, first {args.scenarios} scenarios"
    print(f"# 1. {what}: {n} cells in {args.chunks} chunks, serial and on 2 processes in turn")
    print(f"   ({_load()})")
    with tempfile.TemporaryDirectory(prefix="bench_sweep.") as tmp_s:
        tmp = Path(tmp_s)
        t_serial = t_pool = 0.0
        rows_serial: list[dict[str, Any]] = []
        rows_pool: list[dict[str, Any]] = []
        by_cost = sorted(sweep.cells, key=expected_cost, reverse=True)
        for i in range(args.chunks):
            # Cells dealt out by expected cost, so every chunk has a like mix; the order
            # alternates so that a load that rises or falls weighs on both alike.
            part = replace(sweep, cells=tuple(by_cost[i :: args.chunks]))
            order = ("serial", "pool") if i % 2 == 0 else ("pool", "serial")
            for kind in order:
                if kind == "serial":
                    t, rows = _timed(part, tmp / f"serial{i}", executor="inline")
                    t_serial += t
                    rows_serial += rows
                else:
                    t, rows = _timed(part, tmp / f"pool{i}", executor="process", jobs=2)
                    t_pool += t
                    rows_pool += rows
                print(f"   chunk {i} {kind:6s} {t:7.1f} s   ({_load()})")
        cpu = [float(r["cpu_s"]) for r in rows_serial if r["status"] == "ok"]
        share = [float(r["cpu_share"]) for r in rows_pool if r["status"] == "ok"]
        share_s = [float(r["cpu_share"]) for r in rows_serial if r["status"] == "ok"]
        print(f"serial (this process)   {t_serial:8.1f} s")
        print(f"2 local processes       {t_pool:8.1f} s")
        print(f"ratio                   {t_pool / t_serial:8.3f}    (goal <= 0.55)")
        print(
            f"cell CPU time: mean {statistics.mean(cpu):.2f} s, median "
            f"{statistics.median(cpu):.2f} s; CPU share of wall per cell, median: serial "
            f"{statistics.median(share_s):.2f}, pool {statistics.median(share):.2f}"
        )
        timed = {c.cell_id for c in sweep.cells if _budgeted(c)}
        a, b = _stable(rows_serial), _stable(rows_pool)
        diff_sp = [k for k in a if b.get(k) != a[k]]
        print(
            f"cells whose results differ, serial vs pool: {len(diff_sp)} of {n}, of them "
            f"{len(set(diff_sp) - timed)} of the {n - len(timed)} that do not depend on timing "
            f"(the others: MPC with a finite budget)"
        )

        if have_dask:
            print(f"\n# 2. the same {n} cells on a Dask LocalCluster, {args.dask_workers} workers")
            t_dask, rows_dask = _timed(
                sweep,
                tmp / "dask",
                executor="dask",
                scheduler="local",
                jobs=args.dask_workers,
            )
            print(f"dask LocalCluster       {t_dask:8.1f} s   ({_load()}; incl. cluster start)")
            a, b = _stable(rows_pool), _stable(rows_dask)
            diff = [k for k in a if a[k] != b.get(k)]
            print(
                f"cells whose results differ, pool vs dask: {len(diff)} of {n}, of them "
                f"{len(set(diff) - timed)} of the {n - len(timed)} that do not depend on timing"
            )
            for k in sorted(set(diff) - timed)[:8] or diff[:3]:
                keys = [c for c in a[k] if a[k][c] != b[k].get(c)]
                print(f"  {k}: {', '.join(keys[:6])}")

        _overhead(tmp, args.quick, have_dask, t_pool * 2 / n)
    return 0


def _overhead(tmp: Path, quick: bool, have_dask: bool, mean_cell: float) -> None:
    """Parts 3 and 4; ``mean_cell``: worker seconds per cell of the sweep to extrapolate."""
    print("\n# 3. per-cell overhead (tiny cells: one control step each)")
    small, big = (30, 90) if quick else (60, 180)
    per_cell: dict[str, float] = {}
    executors: list[tuple[str, dict[str, Any]]] = [
        ("inline", {"executor": "inline"}),
        ("process pool, 2 workers", {"executor": "process", "jobs": 2}),
    ]
    cluster = None
    if have_dask:
        from dask.distributed import LocalCluster

        cluster = LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        )
        executors.append(
            (
                "dask LocalCluster, 2 workers",
                {"executor": "dask", "scheduler": cluster.scheduler_address},
            )
        )
    try:
        for label, kw in executors:
            times = []
            for m in (small, big):
                times.append(_timed(_tiny(m, tmp / f"t{m}"), tmp / f"o-{label}-{m}", **kw)[0])
            workers = int(kw.get("jobs", 2)) if kw["executor"] != "inline" else 1
            slope = (times[1] - times[0]) / (big - small)
            per_cell[label] = slope
            print(
                f"{label:30s} {1e3 * slope:7.2f} ms per cell of wall time "
                f"({1e3 * slope * workers:.1f} ms of worker time); start-up "
                f"{times[0] - small * slope:.2f} s"
            )
    finally:
        if cluster is not None:
            cluster.close()
    if have_dask:
        d = per_cell["dask LocalCluster, 2 workers"] - per_cell["process pool, 2 workers"]
        print(f"Dask minus process pool: {1e3 * d:.2f} ms per cell (goal < 50 ms)")

    print("\n# 4. a cluster on paper")
    rate = 1.0 / mean_cell
    task = per_cell.get("dask LocalCluster, 2 workers", per_cell["process pool, 2 workers"])
    print(
        f"cells/s per worker: {rate:.3f} (this mix, this load: {mean_cell:.2f} s per cell); "
        f"per-task overhead of the client and scheduler: {1e3 * task:.1f} ms"
    )
    for w in (8, 64):
        # Workers run cells in parallel; the client stores results one at a time.
        t = 10_000 * max(mean_cell / w, task)
        print(f"10,000 cells on {w:2d} workers: ~{t / 60:.0f} min ({t / 3600:.2f} h)")


if __name__ == "__main__":
    sys.exit(main())
