"""Each script in scripts/ runs once, as a user would run it (``--quick``, ``MPLBACKEND=Agg``).

bench_smoothing.py and paper_figures.py are run by test_smoothing.py and test_report.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ROOT / "scripts"


def run_script(name: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, str(SCRIPTS / name), *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=600,
    )


@pytest.mark.integration
def test_bench_kinematics() -> None:
    r = run_script("bench_kinematics.py", "--quick")
    assert r.returncode == 0, r.stderr
    assert "samples" in r.stdout


@pytest.mark.integration
def test_bench_mpc() -> None:
    r = run_script("bench_mpc.py", "--quick")
    assert r.returncode == 0, r.stderr
    assert "ipopt" in r.stdout


@pytest.mark.integration
def test_bench_planner() -> None:
    r = run_script("bench_planner.py", "--quick")
    assert r.returncode == 0, r.stderr


@pytest.mark.integration
def test_results_table() -> None:
    r = run_script("results_table.py", "--quick", "--controllers", "pid,greedy")
    assert r.returncode == 0, r.stderr
    assert "| scenario | pid | greedy |" in r.stdout and "90-degree step" in r.stdout


def test_check_mpc_goals_rejects_a_bad_control_rate_in_one_line() -> None:
    r = run_script("check_mpc_goals.py", "--sections", "default", "--control-rate", "0")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "control_rate" in r.stderr, r.stderr
    assert "##" not in r.stdout  # nothing was simulated
