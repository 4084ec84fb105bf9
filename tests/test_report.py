"""report.run_compare: every file written, metrics per controller, failures isolated, bad input
rejected before anything is written; and the paper-figure script runs end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from icmplan import InputError, Platform
from icmplan.report import FIGURES, run_compare
from icmplan.runfile import format_summary, load_run

COB = Platform.care_o_bot_3()
ROOT = Path(__file__).resolve().parent.parent

TINY = """\
name = "tiny"
description = "2 s: start forward, then add a turn"
duration = 2.0

[commands]
interp = "linear"
points = [[0.0, 0.0, 0.0, 0.0], [0.5, 0.3, 0.0, 0.0], [1.2, 0.3, 0.0, 0.4], [2.0, 0.2, 0.1, 0.4]]
"""

METRICS = (
    "tracking_rms",
    "slip_rms",
    "peak_steer_rate_ratio",
    "peak_steer_accel_ratio",
    "peak_wheel_speed_ratio",
    "peak_wheel_accel_ratio",
    "violations",
    "flips",
    "steer_travel",
    "fallback_fraction",
    "solve_ms_p50",
)


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.mark.parametrize(
    ("smooth", "figures"), [(False, True), (True, False)], ids=["no-smoothing", "ruckig"]
)
def test_compare_writes_every_file(tmp_path: Path, tiny: Path, smooth: bool, figures: bool) -> None:
    if smooth:
        pytest.importorskip("icmplan.smoothing")
    out = tmp_path / "cmp" / "nested"  # created on demand
    calls: dict[str, int] = {}

    def progress(name: str) -> Any:
        def step(k: int, n: int) -> None:
            calls[name] = k

        return step

    res = run_compare(
        COB, tiny, ["raw", "pid"], out, smooth=smooth, progress=progress, figures=figures, dpi=40
    )
    assert res.status == "ok" and res.success and not res.failures
    assert calls == {"raw": 100, "pid": 100}  # 2 s at 50 Hz, reported per controller
    expected = {"raw.npz", "pid.npz", "summary.json", "table.txt"} | (
        set(FIGURES) if figures else set()
    )
    assert set(res.files) == expected
    assert {p.name for p in out.iterdir()} == expected  # and nothing else (no temporaries)
    for name in FIGURES if figures else ():
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    doc = json.loads((out / "summary.json").read_text())
    assert doc["scenario"] == "tiny" and doc["platform"] == "care-o-bot-3"
    assert doc["smooth"] is smooth and doc["failed"] == {}
    assert list(doc["controllers"]) == ["raw", "pid"]
    for name in ("raw", "pid"):
        s = doc["controllers"][name]
        for key in METRICS:
            assert key in s and np.isfinite(s[key]), (name, key)
        assert s["controller"] == name
        assert s == pytest.approx(json.loads(json.dumps(res.summaries[name])))

        run = load_run(out / f"{name}.npz")
        assert run.steer.shape == (100, 4)
        assert run.meta["controller"]["name"] == name
        assert (run.meta["smoother"] is not None) is smooth
        np.testing.assert_array_equal(run.steer, res.runs[name].steer)

    table = (out / "table.txt").read_text()
    assert table == res.table
    # the same table as `icmplan sim` prints, one column per controller
    assert format_summary([(n, res.summaries[n]) for n in ("raw", "pid")]) in table
    assert "Ruckig" in table if smooth else "smoothing: off" in table
    # The raw command steers along with the turn's ramp; the PID filters it: fewer violations.
    assert doc["controllers"]["pid"]["violations"] <= doc["controllers"]["raw"]["violations"]


def test_a_failing_controller_keeps_the_others(
    tmp_path: Path, tiny: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import icmplan.sim

    real = icmplan.sim.simulate

    def flaky(platform: Platform, commands: Any, controller: Any, **kw: Any) -> Any:
        if controller.name == "pid":
            raise RuntimeError("solver exploded")
        return real(platform, commands, controller, **kw)

    monkeypatch.setattr(icmplan.sim, "simulate", flaky)
    res = run_compare(COB, tiny, ["raw", "pid"], tmp_path, smooth=False, figures=False)
    assert res.status == "partial" and not res.success
    assert res.failures == {"pid": "RuntimeError: solver exploded"}
    assert set(res.summaries) == {"raw"}
    assert (tmp_path / "raw.npz").is_file() and not (tmp_path / "pid.npz").exists()
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["failed"] == {"pid": "RuntimeError: solver exploded"}
    assert list(doc["controllers"]) == ["raw"]
    assert "FAILED pid: RuntimeError: solver exploded" in res.table
    assert "pid" in res.message and "1 of 2" in res.message


def test_an_input_error_during_a_run_is_raised_not_reported(
    tmp_path: Path, tiny: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import icmplan.sim

    def bad(*args: Any, **kw: Any) -> Any:
        raise InputError("tiny.toml: bad input found late")

    monkeypatch.setattr(icmplan.sim, "simulate", bad)
    with pytest.raises(InputError, match="found late"):
        run_compare(COB, tiny, ["raw"], tmp_path / "out", smooth=False)
    assert not (tmp_path / "out").exists()


def test_unwritable_out_dir_raises_and_writes_nothing(tmp_path: Path, tiny: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    before = sorted(p.name for p in tmp_path.iterdir())
    for out in (blocker, blocker / "sub"):
        with pytest.raises(InputError, match="not-a-dir"):
            run_compare(COB, tiny, ["raw"], out, smooth=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert blocker.read_text() == "x"


def test_an_output_name_taken_by_a_directory_is_rejected_up_front(
    tmp_path: Path, tiny: Path
) -> None:
    (tmp_path / "summary.json").mkdir()
    with pytest.raises(InputError, match=r"summary\.json"):
        run_compare(COB, tiny, ["raw"], tmp_path, smooth=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json", "tiny.toml"]


@pytest.mark.parametrize(
    ("controllers", "match"),
    [(["raw", "warp"], "warp"), (["raw", "raw"], "twice"), ([], "controllers"), ([""], "list")],
)
def test_bad_controller_lists_are_input_errors(
    tmp_path: Path, tiny: Path, controllers: list[str], match: str
) -> None:
    with pytest.raises(InputError, match=match):
        run_compare(COB, tiny, controllers, tmp_path / "out", smooth=False)
    assert not (tmp_path / "out").exists()


def test_a_pose_task_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="poses"):
        run_compare(COB, ROOT / "problems" / "p2p_translate.toml", ["raw"], tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_result_repr_and_comma_list(tmp_path: Path, tiny: Path) -> None:
    res = run_compare(
        "care-o-bot-3",
        tiny,
        "raw, cartesian",  # a comma-separated string, as typed on the command line
        tmp_path,
        smooth=False,
        figures=False,
    )
    assert res.controllers == ("raw", "cartesian")
    assert set(res.files) == {"raw.npz", "cartesian.npz", "summary.json", "table.txt"}
    r = repr(res)
    assert "status='ok'" in r and "tiny" in r
    assert res.message.startswith("2 of 2 controllers ran")


# --------------------------------------------------------------------------- paper figures
@pytest.mark.integration
def test_paper_figures_script_runs(tmp_path: Path) -> None:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "paper_figures.py"),
            "--quick",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    for name in (
        "fig8_icm_representations.png",
        "fig9_slalom_path.png",
        "fig10_filtered_commands.png",
        "fig11_steering.png",
    ):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert "ratio raw/spherical" in proc.stdout and "ratio cartesian/spherical" in proc.stdout
    assert (tmp_path / "peak_steer_rates.txt").read_text().strip() in proc.stdout
