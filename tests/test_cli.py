"""The command line as a user runs it: subprocess calls, exit codes, files written or not."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"


def icmplan(*args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, "-m", "icmplan.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd or ROOT,
        env=env,
        timeout=600,
    )


def short_toml(tmp_path: Path) -> Path:
    f = tmp_path / "short.toml"
    f.write_text(
        'name = "short"\nduration = 1.5\n[commands]\n'
        "points = [[0, 0, 0, 0], [0.5, 0.3, 0.1, 0.2], [1.5, 0.3, 0.1, 0.2]]\n"
    )
    return f


@pytest.mark.parametrize("controller", ["raw", "pid"])
def test_sim_toml_writes_run_and_summary(tmp_path: Path, controller: str) -> None:
    out, js = tmp_path / "run.npz", tmp_path / "s.json"
    r = icmplan("sim", short_toml(tmp_path), "--controller", controller, "--out", out, "--json", js)
    assert r.returncode == 0, r.stderr
    assert "tracking_rms" in r.stdout
    with np.load(out) as run:
        assert run["steer"].shape == (75, 4)
        meta = json.loads(str(run["meta"]))
        assert meta["controller"]["name"] == controller
    summary = json.loads(js.read_text())
    assert summary["violations"] >= 0


def test_sim_mpc_with_the_rti_solver(tmp_path: Path) -> None:
    out = tmp_path / "run.npz"
    r = icmplan("sim", short_toml(tmp_path), "--mpc-solver", "rti", "--no-smooth", "--out", out)
    assert r.returncode == 0, r.stderr
    with np.load(out) as run:
        meta = json.loads(str(run["meta"]))
        assert meta["controller"]["name"] == "mpc"
        assert meta["controller"]["settings"]["solver"] == "rti"
        # The optimiser ran. How many of its steps beat the 20 ms wall-clock budget depends on
        # the machine's load (0.44 on a loaded CI machine, 0.98 on a quiet one), so the share
        # is asserted with an unlimited budget in test_mpc.py, not here.
        assert np.any(run["mode"] == 0)
    bad = icmplan("sim", short_toml(tmp_path), "--mpc-solver", "nope")
    assert bad.returncode == 2 and "--mpc-solver" in bad.stderr


def test_sim_csv(tmp_path: Path) -> None:
    f = tmp_path / "c.csv"
    f.write_text("t,vx,vy,omega\n0,0.2,0,0\n0.6,0.2,0.1,0.3\n1.2,0,0,0\n")
    r = icmplan("sim", f, "--controller", "spherical", "--no-smooth", "--out", tmp_path / "r.npz")
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "r.npz") as run:
        assert run["t"].shape == (60,)


def test_bad_csv_exits_2_with_one_line_and_writes_nothing(tmp_path: Path) -> None:
    f = tmp_path / "bad.csv"
    f.write_text("t,vx,vy,omega\n0,0,0,0\n0.5,nan,0,0\n")
    out = tmp_path / "run.npz"
    r = icmplan("sim", f, "--controller", "raw", "--out", out)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{f}:3" in lines[0]
    assert not out.exists()


def test_unwritable_output_exits_2_before_running(tmp_path: Path) -> None:
    out = tmp_path / "no" / "such" / "dir" / "run.npz"
    r = icmplan("sim", short_toml(tmp_path), "--controller", "raw", "--out", out)
    assert r.returncode == 2 and "run.npz" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_bad_platform_exits_2(tmp_path: Path) -> None:
    p = tmp_path / "p.toml"
    p.write_text('name = "x"\ncolour = "red"\n')
    r = icmplan("sim", short_toml(tmp_path), "--platform", p)
    assert r.returncode == 2 and "unknown key 'colour'" in r.stderr
    r = icmplan("sim", short_toml(tmp_path), "--platform", "care-o-bot-9")
    assert r.returncode == 2 and "care-o-bot-9" in r.stderr


def test_existing_output_survives_a_failed_run(tmp_path: Path) -> None:
    out = tmp_path / "run.npz"
    out.write_bytes(b"precious")
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = 1\n[commands]\npoints = [[0, inf, 0, 0]]\n")
    r = icmplan("sim", bad, "--out", out)
    assert r.returncode == 2
    assert out.read_bytes() == b"precious"


def test_pose_task_is_refused_by_sim() -> None:
    r = icmplan("sim", PROBLEMS / "p2p_translate.toml", "--controller", "raw")
    assert r.returncode == 2 and "icmplan plan" in r.stderr


def test_compare_writes_runs_table_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    r = icmplan(
        "compare", short_toml(tmp_path), "--controllers", "raw,pid", "--no-smooth", "--out", out
    )
    assert r.returncode == 0, r.stderr
    assert "raw" in r.stdout and "pid" in r.stdout and "tracking_rms" in r.stdout
    for name in ("raw.npz", "pid.npz", "summary.json", "table.txt", "path.png", "steering.png"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["controllers"]) == {"raw", "pid"}


def test_compare_unknown_controller_exits_2_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    r = icmplan("compare", short_toml(tmp_path), "--controllers", "raw,lqr", "--out", out)
    assert r.returncode == 2 and "lqr" in r.stderr
    assert not out.exists()


@pytest.mark.integration
def test_plan_pose_task_then_sim_with_the_plan_as_reference(tmp_path: Path) -> None:
    plan, js, figs = tmp_path / "plan.npz", tmp_path / "plan.json", tmp_path / "figs"
    r = icmplan(
        "plan", PROBLEMS / "p2p_translate.toml", "--out", plan, "--json", js, "--figures", figs
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(js.read_text())
    assert summary["plan_success"] and summary["violations"] == 0
    # Ruckig's jerk-limited time, 2.2056 s; 2.200 s on the grid
    assert abs(summary["plan_duration"] - 2.2056) <= 0.005 * 2.2056
    for name in ("plan_path.png", "plan_steering.png", "plan_drive.png"):
        assert (figs / name).is_file()
    out = tmp_path / "exec.npz"
    r = icmplan(
        "sim", PROBLEMS / "p2p_translate.toml", "--reference", plan, "--no-smooth", "--out", out
    )
    assert r.returncode == 0, r.stderr
    assert "final pose vs plan" in r.stdout
    with np.load(out) as run, np.load(plan) as p:
        assert run["t"].shape == p["t"].shape


def test_reference_needs_the_mpc(tmp_path: Path) -> None:
    r = icmplan("sim", short_toml(tmp_path), "--controller", "pid", "--reference", "x.npz")
    assert r.returncode == 2 and "only the mpc" in r.stderr
