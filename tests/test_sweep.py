"""icmplan.sweep: the sweep file, the cells, the executors, the stored results, the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import icmplan.sweep.cell as cell_module
from icmplan.cli import main
from icmplan.controllers.mpc import MPCSettings
from icmplan.errors import InputError
from icmplan.runfile import load_run
from icmplan.sweep import TIMING_COLUMNS, Cell, CellResult, load_sweep, run_cell, run_sweep
from icmplan.sweep.tables import markdown, read_csv, write_parquet

ROOT = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------- factories
def scenario_files(d: Path, duration: float = 1.0) -> Path:
    """Three short command scenarios in ``d/scen``: a translation, a turn, a noisy hold."""
    s = d / "scen"
    s.mkdir(parents=True, exist_ok=True)
    (s / "line.toml").write_text(
        f'name = "line"\nduration = {duration}\n[commands]\ninterp = "linear"\n'
        f"points = [[0, 0, 0, 0], [{duration / 2}, 0.3, 0, 0]]\n"
    )
    (s / "turn.toml").write_text(
        f'name = "turn"\nduration = {duration}\n[commands]\ninterp = "hold"\n'
        f"points = [[0, 0.2, 0, 0], [{duration / 3}, 0, 0.2, 0.5]]\n"
    )
    (s / "noisy.toml").write_text(
        f'name = "noisy"\nduration = {duration}\n[commands]\ninterp = "hold"\n'
        "points = [[0, 0.1, 0, 0]]\n[commands.noise]\nstd = [0.01, 0.01, 0.02]\nseed = 3\n"
    )
    (s / "park.toml").write_text('name = "park"\n[poses]\nstart = [0, 0, 0]\ngoal = [1, 0, 0]\n')
    return s


def sweep_file(d: Path, body: str) -> Path:
    scenario_files(d)
    path = d / "sweep.toml"
    path.write_text(body)
    return path


BASIC = """
name = "t"
scenarios = ["scen/line.toml", "scen/turn.toml"]
platforms = [{ platform = "care-o-bot-3", scale_steering = [1, 5] }]
controllers = ["raw", "pid", { name = "cartesian", label = "cart-fast", tau = 0.05 }]
smooth = false
"""


def stable(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """Rows without the columns that depend on timing, load or the executor."""
    drop = set(TIMING_COLUMNS) | {"fallback_fraction"}
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


# Cell functions for the failure tests: module level, so that the spawned workers import them.
def raising_cell(cell: Cell, timeout_s: float | None) -> CellResult:
    if cell.controller == "pid":
        raise RuntimeError("boom in the worker")
    return run_cell(cell, timeout_s)


def crashing_cell(cell: Cell, timeout_s: float | None) -> CellResult:
    if cell.controller == "pid" and cell.scenario.name == "line":
        os._exit(3)
    return run_cell(cell, timeout_s)


def hanging_cell(cell: Cell, timeout_s: float | None) -> CellResult:
    if cell.controller == "pid" and cell.scenario.name == "turn":
        time.sleep(120)  # stuck where the cell's own timeout check cannot see it
    return run_cell(cell, timeout_s)


# --------------------------------------------------------------------------- the file
def test_grid_expands_every_combination(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sweep = load_sweep(sweep_file(tmp_path, BASIC))
    assert len(sweep.cells) == 2 * 2 * 3
    ids = [c.cell_id for c in sweep.cells]
    assert len(set(ids)) == len(ids)
    assert {c.platform.name for c in sweep.cells} == {"care-o-bot-3", "care-o-bot-3 steering/5"}
    slow = next(c for c in sweep.cells if c.platform.name.endswith("/5"))
    assert slow.platform.limits.steer_rate == pytest.approx(10.0 / 5)
    assert slow.platform.limits.drive_speed == pytest.approx(0.92)
    cart = next(c for c in sweep.cells if c.controller == "cart-fast")
    assert cart.controller_name == "cartesian" and cart.settings == {"tau": 0.05}
    # The hash follows the inputs, not the labels' order in the file.
    again = load_sweep(sweep_file(tmp_path / "b", BASIC.replace('"raw", "pid"', '"pid", "raw"')))
    h = {c.cell_id: c.param_hash for c in sweep.cells}
    assert {c.cell_id: c.param_hash for c in again.cells} == h
    other = load_sweep(sweep_file(tmp_path / "c", BASIC.replace("tau = 0.05", "tau = 0.1")))
    changed = {c.cell_id for c in other.cells if c.param_hash != h[c.cell_id]}
    assert changed == {c.cell_id for c in sweep.cells if c.controller == "cart-fast"}
    # ... and the code: a sweep resumed after an upgrade runs its cells again.
    monkeypatch.setattr(cell_module, "code_version", lambda: "another version")
    newer = load_sweep(sweep_file(tmp_path / "d", BASIC))
    assert all(c.param_hash != h[c.cell_id] for c in newer.cells)


def test_seeds_apply_to_noisy_scenarios_and_cases_add_cells(tmp_path: Path) -> None:
    body = """
scenarios = ["scen/*.toml"]
controllers = ["raw"]
smooth = [true, false]
seeds = [1, 2]
budget_clock = "wall"

[[case]]
scenario = "scen/line.toml"
controller = { name = "mpc", label = "mpc-h5", horizon = 5 }
smooth = false
"""
    sweep = load_sweep(sweep_file(tmp_path, body))
    # line and turn once per smoothing, noisy once per smoothing and seed; park is a pose task
    assert len(sweep.cells) == 2 * 2 + 2 * 2 + 1
    assert [Path(p).name for p in sweep.skipped] == ["park.toml"]
    noisy = [c for c in sweep.cells if c.scenario.name == "noisy"]
    assert sorted({c.scenario.noise_seed for c in noisy}) == [1, 2]
    assert all(c.seed is None for c in sweep.cells if c.scenario.name != "noisy")
    case = sweep.cells[-1]
    assert case.controller == "mpc-h5"
    assert case.settings == {"horizon": 5, "budget_clock": "wall"}


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        (BASIC + "colour = [1]\n", "unknown key 'colour'"),
        (BASIC.replace("scen/turn.toml", "scen/nothing*.toml"), "matches no scenario file"),
        (BASIC.replace("scen/turn.toml", "scen/absent.toml"), "no such scenario file"),
        (BASIC.replace("tau = 0.05", "tau = 0.05, gain = 3"), "unknown setting 'gain'"),
        (BASIC.replace('"raw"', '"rocket"'), "unknown controller 'rocket'"),
        (BASIC.replace('"raw"', '"pid"'), "label 'pid' used twice"),
        (BASIC.replace("scale_steering = [1, 5]", "scale_steering = [0]"), "scale_steering"),
        (BASIC.replace('"scen/line.toml", ', '"scen/park.toml", '), "[poses] task"),
        (BASIC + 'budget_clock = "sundial"\n', "budget_clock"),
        (
            BASIC.replace('"raw", "pid"', '{ name = "mpc", solver = "magic" }'),
            "solver must be one of",
        ),
    ],
)
def test_bad_sweep_file_fails_before_any_cell(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], body: str, needle: str
) -> None:
    path = sweep_file(tmp_path, body)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--jobs", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and str(path) in err
    assert len(err.splitlines()) == 1
    assert not out.exists()


def test_budget_clock_is_validated() -> None:
    assert MPCSettings(budget_clock="cpu").budget_clock == "cpu"
    with pytest.raises(InputError, match="budget_clock"):
        MPCSettings(budget_clock="sundial")


# --------------------------------------------------------------------------- running
def test_process_pool_runs_stores_and_reuses(tmp_path: Path) -> None:
    sweep = load_sweep(sweep_file(tmp_path, BASIC))
    out = tmp_path / "out"
    seen: list[tuple[str, bool]] = []
    res = run_sweep(
        sweep, out, jobs=2, on_cell=lambda r, reused: seen.append((r["cell_id"], reused))
    )
    assert res.success and res.failed == 0 and len(res.rows) == len(sweep.cells) == 12
    assert sorted(i for i, _ in seen) == sorted(c.cell_id for c in sweep.cells)
    rows = read_csv(out / "results.csv")
    assert [r["cell_id"] for r in rows] == [c.cell_id for c in sweep.cells]
    assert {r["status"] for r in rows} == {"ok"}
    for r in rows:
        run = load_run(out / r["run_file"])
        assert run.meta["sweep"]["param_hash"] == r["param_hash"]
        assert run.meta["platform"]["name"] == r["platform"]
        assert float(r["cpu_s"]) > 0 and r["threads"] == "1"
    # Every summary metric is a column.
    for key in ("tracking_rms", "slip_rms", "violations", "steer_travel", "peak_steer_rate"):
        assert key in rows[0]
    assert (out / "results.parquet").is_file() and (out / "results.md").is_file()
    assert (out / "figures" / "tracking_vs_slip.png").is_file()
    assert (out / "figures" / "heatmap_tracking_rms.png").is_file()

    # The same sweep again: nothing is run, every row is reused, no run file rewritten.
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    seen.clear()
    res2 = run_sweep(
        sweep, out, jobs=2, on_cell=lambda r, reused: seen.append((r["cell_id"], reused))
    )
    assert res2.reused == 12 and all(reused for _, reused in seen)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == mtimes
    assert stable(read_csv(out / "results.csv")) == stable(rows)

    # A changed setting redoes only its cells; --force redoes all.
    changed = load_sweep(sweep_file(tmp_path, BASIC.replace("tau = 0.05", "tau = 0.2")))
    seen.clear()
    res3 = run_sweep(
        changed, out, jobs=2, on_cell=lambda r, reused: seen.append((r["cell_id"], reused))
    )
    redone = sorted(i for i, reused in seen if not reused)
    assert redone == sorted(c.cell_id for c in changed.cells if c.controller == "cart-fast")
    assert res3.reused == 8
    res4 = run_sweep(changed, out, executor="inline", force=True, figures=False)
    assert res4.reused == 0 and res4.success


def test_inline_and_pool_agree(tmp_path: Path) -> None:
    sweep = load_sweep(sweep_file(tmp_path, BASIC))
    run_sweep(sweep, tmp_path / "a", executor="inline", figures=False)
    run_sweep(sweep, tmp_path / "b", jobs=2, figures=False)
    a, b = read_csv(tmp_path / "a" / "results.csv"), read_csv(tmp_path / "b" / "results.csv")
    assert stable(a) == stable(b)


def test_a_raising_cell_is_recorded_and_the_sweep_goes_on(tmp_path: Path) -> None:
    sweep = load_sweep(sweep_file(tmp_path, BASIC))
    res = run_sweep(sweep, tmp_path / "out", jobs=2, cell_function=raising_cell, figures=False)
    failed = [r for r in res.rows if r["status"] == "failed"]
    assert len(res.rows) == 12 and len(failed) == 4
    assert all(r["controller"] == "pid" for r in failed)
    assert all("RuntimeError: boom in the worker" in r["error"] for r in failed)
    assert "4 of 12 cells failed" in res.message
    assert "failed" in (tmp_path / "out" / "results.md").read_text()


def test_a_cell_that_kills_its_worker_is_recorded_failed(tmp_path: Path) -> None:
    sweep = load_sweep(sweep_file(tmp_path, BASIC))
    res = run_sweep(sweep, tmp_path / "out", jobs=2, cell_function=crashing_cell, figures=False)
    failed = {r["cell_id"]: r for r in res.rows if r["status"] != "ok"}
    expect = {c.cell_id for c in sweep.cells if c.controller == "pid" and c.scenario.name == "line"}
    assert set(failed) == expect  # the innocent cells beside it were run again and finished
    assert all("worker died" in r["error"] for r in failed.values())
    assert len(res.rows) == 12
    stored = [json.loads(p.read_text()) for p in (tmp_path / "out" / "cells").iterdir()]
    assert sorted(r["cell_id"] for r in stored) == sorted(c.cell_id for c in sweep.cells)


def test_a_cell_stuck_past_the_timeout_has_its_worker_killed(tmp_path: Path) -> None:
    sweep = load_sweep(sweep_file(tmp_path, BASIC))
    t0 = time.perf_counter()
    res = run_sweep(
        sweep,
        tmp_path / "out",
        jobs=2,
        cell_timeout=4.0,  # generous for a loaded machine; the hard limit is 1.5 x 4 + 5 s
        cell_function=hanging_cell,
        figures=False,
    )
    assert time.perf_counter() - t0 < 100
    failed = [r for r in res.rows if r["status"] != "ok"]
    assert {(r["controller"], r["scenario"]) for r in failed} == {("pid", "turn")}
    assert all("timeout" in r["error"] for r in failed)
    assert len(res.rows) == 12


def test_cli_exit_status_counts_failed_cells(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    body = BASIC + '\n[[case]]\nscenario = "scen/line.toml"\ncontroller = "greedy"\n'
    path = sweep_file(tmp_path, body)
    (tmp_path / "scen" / "line.toml").write_text(
        'name = "line"\nduration = 3600.0\n[commands]\npoints = [[0, 0, 0, 0], [1, 0.3, 0, 0]]\n'
    )
    # An hour at 50 Hz of every cell on "line" runs past a 3 s limit; "turn" is done in time.
    rc = main(
        ["sweep", str(path), "--out", str(tmp_path / "o"), "--jobs", "2", "--cell-timeout", "3"]
    )
    captured = capsys.readouterr()
    n_line = sum(1 for c in load_sweep(path).cells if c.scenario.name == "line")
    assert rc == 1
    assert f"{n_line} of 13 cells failed" in captured.err
    rows = read_csv(tmp_path / "o" / "results.csv")
    assert {r["scenario"] for r in rows if r["status"] == "failed"} == {"line"}
    assert all("timeout" in r["error"] for r in rows if r["status"] == "failed")
    assert "| scenario |" in captured.out


def test_ctrl_c_keeps_finished_cells_and_a_rerun_completes(tmp_path: Path) -> None:
    path = sweep_file(tmp_path, BASIC)
    for f in ("line", "turn"):  # long enough to be interrupted in the middle
        p = tmp_path / "scen" / f"{f}.toml"
        p.write_text(p.read_text().replace("duration = 1.0", "duration = 12.0"))
    out = tmp_path / "out"
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "icmplan.cli", "sweep", str(path), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--jobs", "1", "--no-figures"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "cells").is_dir() and len(list((out / "cells").glob("*.json"))) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    kept = sorted(p.stem for p in (out / "cells").glob("*.json"))
    assert 2 <= len(kept) < 12
    for stem in kept:
        row = json.loads((out / "cells" / f"{stem}.json").read_text())
        assert row["status"] == "ok"
        load_run(out / row["run_file"])
    assert not list((out / "runs").glob(".*.tmp"))
    seen: list[bool] = []
    res = run_sweep(
        load_sweep(path), out, jobs=2, figures=False, on_cell=lambda r, reused: seen.append(reused)
    )
    assert res.success and res.reused == len(kept) and seen.count(False) == 12 - len(kept)


def test_one_small_mpc_cell_with_a_cpu_budget(tmp_path: Path) -> None:
    body = """
scenarios = ["scen/turn.toml"]
controllers = [{ name = "mpc", horizon = 5 }, "pid"]
smooth = false
"""
    sweep = load_sweep(sweep_file(tmp_path, body))
    res = run_sweep(sweep, tmp_path / "out", executor="inline")
    assert res.success
    mpc = next(r for r in res.rows if r["controller"] == "mpc")
    assert json.loads(mpc["settings"])["budget_clock"] == "cpu"
    run = load_run(tmp_path / "out" / mpc["run_file"])
    assert run.meta["controller"]["settings"]["budget_clock"] == "cpu"
    assert np.all(run.mode[run.mode != 1] == 0)
    md = (tmp_path / "out" / "results.md").read_text()
    assert "| scenario | mpc | pid |" in md
    assert (tmp_path / "out" / "figures" / "heatmap_fallback_fraction.png").is_file()


# --------------------------------------------------------------------------- tables
def _row(**kw: Any) -> dict[str, Any]:
    base = {
        "cell_id": "x",
        "scenario": "s1",
        "platform": "p",
        "controller": "pid",
        "controller_name": "pid",
        "smooth": False,
        "seed": None,
        "status": "ok",
        "error": "",
        "tracking_rms": 0.1234,
        "violations": 2,
        "slip_rms": 3e-5,
        "fallback_fraction": 0.0125,
    }
    base.update(kw)
    return base


def test_markdown_pivot_in_the_readme_style() -> None:
    rows = [
        _row(),
        _row(cell_id="y", controller="mpc-rti", controller_name="mpc"),
        _row(cell_id="z", scenario="s2", status="failed", error="Boom: x"),
    ]
    md = markdown(rows)
    assert "| scenario | pid | mpc-rti |" in md
    assert "| s1 | 0.123 / 2 / 3e-05 | 0.123 / 2 / 3e-05 / 1.2 % |" in md
    assert "| s2 | failed | – |" in md
    assert "1 of 3 cells failed" in md and "Boom: x" in md


def test_parquet_matches_csv_and_degrades_without_pyarrow(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    rows = [_row(), _row(cell_id="z", status="failed", error="E", tracking_rms=None)]
    path = write_parquet(rows, list(rows[0]), tmp_path / "r.parquet")
    assert path is not None
    back = pq.read_table(path).to_pylist()
    assert [r["cell_id"] for r in back] == ["x", "z"]
    assert back[0]["tracking_rms"] == pytest.approx(0.1234) and back[1]["tracking_rms"] is None
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    assert write_parquet(rows, list(rows[0]), tmp_path / "s.parquet") is None
    assert not (tmp_path / "s.parquet").exists()


# --------------------------------------------------------------------------- Dask
def test_dask_local_cluster_gives_the_process_pool_results(tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed")
    sweep = load_sweep(sweep_file(tmp_path, BASIC))
    pool = run_sweep(sweep, tmp_path / "pool", jobs=2, figures=False)
    dsk = run_sweep(
        sweep, tmp_path / "dask", executor="dask", scheduler="local", jobs=2, figures=False
    )
    assert pool.success and dsk.success and "dask" in dsk.executor
    a = read_csv(tmp_path / "pool" / "results.csv")
    b = read_csv(tmp_path / "dask" / "results.csv")
    assert stable(a) == stable(b)


def test_dask_missing_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "dask", None)
    path = sweep_file(tmp_path, BASIC)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--dask", "local"]) == 2
    assert "icmplan[dask]" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_dask_worker_killed_mid_sweep_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed")
    import dask
    from dask.distributed import Client, LocalCluster

    path = sweep_file(tmp_path, BASIC)
    for f in ("line", "turn"):  # cells of about a second, so some run when the worker dies
        p = tmp_path / "scen" / f"{f}.toml"
        p.write_text(p.read_text().replace("duration = 1.0", "duration = 6.0"))
    sweep = load_sweep(path)
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        )
    client = Client(cluster)
    try:
        pids = client.run(os.getpid)  # worker address -> pid
        killed: list[str] = []  # keys the killed worker was processing

        def kill_one(row: dict[str, Any], reused: bool) -> None:
            if killed:
                return
            busy = {w: keys for w, keys in client.processing().items() if keys}
            if busy:
                worker, keys = next(iter(busy.items()))
                killed.extend(str(k) for k in keys)
                os.kill(pids[worker], signal.SIGKILL)

        res = run_sweep(
            sweep,
            tmp_path / "out",
            executor="dask",
            scheduler=cluster.scheduler_address,
            on_cell=kill_one,
            figures=False,
        )
    finally:
        client.close()
        cluster.close()
    assert killed  # the worker died while it ran a cell
    hit = {c.cell_id for c in sweep.cells if f"icmplan-cell-{c.cell_id}-{c.param_hash}" in killed}
    assert hit
    # allowed-failures = 1: the cells of the killed worker were run again, once, elsewhere.
    assert all(r["status"] == "ok" for r in res.rows if r["cell_id"] in hit)
    ids = [r["cell_id"] for r in res.rows]
    assert sorted(ids) == sorted(c.cell_id for c in sweep.cells)  # each cell exactly once
    for r in res.rows:
        if r["status"] == "ok":
            load_run(tmp_path / "out" / r["run_file"])
        else:
            assert "KilledWorker" in r["error"]
    assert sum(r["status"] == "ok" for r in res.rows) >= len(ids) - 2
    rows = read_csv(tmp_path / "out" / "results.csv")
    assert [r["cell_id"] for r in rows] == [c.cell_id for c in sweep.cells]
