"""The run file (SPEC §7): keys and shapes, atomic save and load, and metrics with known answers."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from icmplan import InputError, Platform
from icmplan.controllers import make_controller
from icmplan.runfile import (
    ARRAY_KEYS,
    Run,
    check_writable,
    count_flips,
    format_summary,
    load_run,
    summarize,
    write_summary_json,
)
from icmplan.sim import simulate

COB = Platform.care_o_bot_3()
DT = COB.dt
W = COB.n_wheels

SPEC_SHAPES = {
    "t": ("n",),
    "cmd": ("n", 3),
    "twist": ("n", 3),
    "icm": ("n", 3),
    "steer": ("n", "W"),
    "steer_rate": ("n", "W"),
    "steer_accel": ("n", "W"),
    "wheel_speed": ("n", "W"),
    "wheel_accel": ("n", "W"),
    "pose": ("n", 3),
    "slip": ("n",),
    "mode": ("n",),
    "solve_ms": ("n",),
}


def short_run(n: int = 40) -> Run:
    t = np.arange(n) * DT
    cmd = np.stack([0.3 * np.minimum(t, 0.5), 0.1 * t, 0.2 * np.ones(n)], axis=1)
    return simulate(COB, cmd, make_controller("spherical", COB), scenario="short")


def make_run(
    steer: Any = None,
    speed: Any = None,
    *,
    steer_init: Any = None,
    cmd: Any = None,
    twist: Any = None,
    mode: Any = None,
    solve_ms: Any = None,
    slip: Any = None,
) -> Run:
    """A hand-made run on the Care-O-bot 3; rates are the backward differences of the given
    setpoints from ``steer_init`` (default 0) at rest, as the simulator records them."""
    n = 5 if steer is None and speed is None else len(steer if steer is not None else speed)
    steer = np.zeros((n, W)) if steer is None else np.asarray(steer, dtype=float)
    speed = np.zeros((n, W)) if speed is None else np.asarray(speed, dtype=float)
    init = np.zeros(W) if steer_init is None else np.asarray(steer_init, dtype=float)
    rate = np.diff(np.vstack([init[None, :], steer]), axis=0) / DT
    accel = np.diff(np.vstack([np.zeros((1, W)), rate]), axis=0) / DT
    wacc = np.diff(np.vstack([np.zeros((1, W)), speed]), axis=0) / DT
    zeros3 = np.zeros((n, 3))
    return Run(
        t=np.arange(n) * DT,
        cmd=zeros3 if cmd is None else cmd,
        twist=zeros3 if twist is None else twist,
        icm=zeros3,
        steer=steer,
        steer_rate=rate,
        steer_accel=accel,
        wheel_speed=speed,
        wheel_accel=wacc,
        pose=zeros3,
        slip=np.zeros(n) if slip is None else slip,
        mode=np.full(n, 2) if mode is None else mode,
        solve_ms=np.zeros(n) if solve_ms is None else solve_ms,
        meta={"platform": COB.to_dict(), "limits": COB.to_dict()["limits"], "dt": DT},
        steer_init=init,
    )


def columns(*cols: Any) -> np.ndarray:
    """Per-wheel columns (each length n) as an (n, W) array; missing wheels are zero."""
    arr = np.zeros((len(cols[0]), W))
    for i, c in enumerate(cols):
        arr[:, i] = c
    return arr


# --------------------------------------------------------------------------- keys and files
def test_a_run_holds_every_key_of_spec_7_with_the_stated_shapes(tmp_path: Path) -> None:
    run = short_run(40)
    dims = {"n": 40, "W": W}
    for key, shape in SPEC_SHAPES.items():
        expected = tuple(dims.get(d, d) for d in shape)
        assert getattr(run, key).shape == expected, key
    run.save(tmp_path / "run.npz")
    with np.load(tmp_path / "run.npz", allow_pickle=False) as npz:
        for key, shape in SPEC_SHAPES.items():
            assert npz[key].shape == tuple(dims.get(d, d) for d in shape), key
        assert npz["meta"].shape == ()
        meta = json.loads(str(npz["meta"]))
    assert set(ARRAY_KEYS) == set(SPEC_SHAPES)
    assert meta["controller"]["name"] == "spherical" and meta["controller"]["settings"]["tau"] > 0
    for key in ("platform", "limits", "scenario", "icmplan", "nan_steps", "scaled_steps"):
        assert key in meta, key
    assert meta["scenario"] == "short"
    assert Platform.from_dict(meta["platform"]) == COB


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    run = short_run(30)
    path = tmp_path / "run.npz"
    run.save(path)
    back = load_run(path)
    for key, arr in run.arrays().items():
        np.testing.assert_array_equal(getattr(back, key), arr, err_msg=key)
    assert back.meta == json.loads(json.dumps(run.meta))
    assert summarize(back) == summarize(run)
    assert sorted(os.listdir(tmp_path)) == ["run.npz"]  # no temporary files left
    assert "spherical" in repr(back) and "n=30" in repr(back)


def test_run_arrays_are_read_only_and_shapes_are_checked() -> None:
    run = short_run(5)
    with pytest.raises(ValueError):
        run.steer[0, 0] = 1.0
    with pytest.raises(InputError, match="'slip'"):
        make_run(slip=np.zeros(3))


@pytest.mark.parametrize("kind", ["missing_dir", "is_dir", "parent_is_file"])
def test_an_unwritable_path_raises_input_error_and_writes_nothing(
    tmp_path: Path, kind: str
) -> None:
    (tmp_path / "file").write_text("x")
    path = {
        "missing_dir": tmp_path / "no" / "such" / "run.npz",
        "is_dir": tmp_path,
        "parent_is_file": tmp_path / "file" / "run.npz",
    }[kind]
    before = sorted(p.name for p in tmp_path.rglob("*"))
    with pytest.raises(InputError, match=re.escape(path.name)):
        check_writable(path)
    with pytest.raises(InputError, match=re.escape(path.name)):
        short_run(3).save(path)
    with pytest.raises(InputError, match=re.escape(path.name)):
        write_summary_json({"a": 1}, path)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_a_failed_save_leaves_the_old_file_and_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "run.npz"
    path.write_bytes(b"precious")

    def boom(*args: Any, **kwargs: Any) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(InputError, match=r"run\.npz"):
        short_run(3).save(path)
    assert path.read_bytes() == b"precious"
    assert sorted(os.listdir(tmp_path)) == ["run.npz"]


def test_load_run_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nope\.npz"):
        load_run(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_text("not a zip")
    with pytest.raises(InputError, match=r"bad\.npz"):
        load_run(bad)
    partial = tmp_path / "partial.npz"
    np.savez(partial, t=np.zeros(3))
    with pytest.raises(InputError, match="missing key 'cmd'"):
        load_run(partial)


def test_summary_json_is_written_atomically_and_reads_back(tmp_path: Path) -> None:
    s = summarize(short_run(20))
    path = tmp_path / "s.json"
    write_summary_json(s, path)
    assert json.loads(path.read_text()) == s
    assert sorted(os.listdir(tmp_path)) == ["s.json"]


# --------------------------------------------------------------------------- metrics
def test_summary_holds_the_spec_keys() -> None:
    s = summarize(short_run(20))
    for key in (
        "peak_steer_rate",
        "peak_steer_accel",
        "peak_wheel_speed",
        "peak_wheel_accel",
        "violations",
        "tracking_rms",
        "slip_rms",
        "flips",
        "steer_travel",
        "fallback_fraction",
        "solve_ms_p50",
        "solve_ms_p99",
        "nan_steps",
        "scaled_steps",
        "duration",
    ):
        assert key in s, key
    for key in ("steer_rate", "steer_accel", "wheel_speed", "wheel_accel"):
        assert f"peak_{key}_ratio" in s and f"violations_{key}" in s
    json.dumps(s)  # serialisable


def test_flips_count_sign_changes_above_one_millimetre_per_second() -> None:
    v = columns(
        [0.1, 0.05, -0.05, -0.1, 0.2, 0.2],  # two flips
        [0.1, 0.0005, -0.0005, 0.1, 0.1, 0.1],  # dips below 1 mm/s: no flip
        [0.1, 0.0, 0.0, -0.1, -0.1, -0.1],  # across a stretch at zero: one flip
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
    np.testing.assert_array_equal(count_flips(v), [2, 0, 1, 0])
    assert summarize(make_run(speed=v))["flips"] == 3


def test_steer_travel_includes_the_move_from_the_initial_angle() -> None:
    steer = columns([0.5, 0.5, 0.2], [-1.0, -1.0, -1.0], [0.0, 0.1, 0.0], [2.0, 2.0, 2.0])
    init = np.array([0.0, 0.0, 0.0, 2.0])
    s = summarize(make_run(steer, steer_init=init))
    assert s["steer_travel"] == pytest.approx(0.5 + 0.3 + 1.0 + 0.2 + 0.0)


def test_violations_count_samples_over_a_limit_per_kind() -> None:
    lim = COB.limits
    n = 10
    speed = np.zeros((n, W))
    speed[3:, 0] = lim.drive_speed * (1 + 1e-7)  # within the 1e-6 slack: no violation
    speed[3:, 1] = np.minimum(0.5 * np.arange(n - 3) * lim.drive_accel * DT, lim.drive_speed)
    speed[6:, 2] = lim.drive_speed * 1.01  # over from row 6 on: 4 samples
    # ... and its jump at row 6 is also an acceleration violation (one sample).
    steer = np.zeros((n, W))
    steer[5:, 3] = 0.5  # a jump: 25 rad/s at row 5, then back to 0 rad/s
    s = summarize(make_run(steer, speed))
    assert s["violations_wheel_speed"] == 4
    assert s["violations_wheel_accel"] == 2  # row 3 (the step to the limit speed) and row 6
    assert s["violations_steer_rate"] == 1
    assert s["violations_steer_accel"] == 2  # row 5 (0 -> 25 rad/s) and row 6 (25 -> 0)
    assert s["violations"] == 4 + 2 + 1 + 2
    assert s["peak_steer_rate"] == pytest.approx(0.5 / DT)
    assert s["peak_steer_rate_ratio"] == pytest.approx(0.5 / DT / lim.steer_rate)
    assert s["peak_wheel_speed_ratio"] == pytest.approx(1.01)


def test_tracking_slip_fallback_and_solve_time_metrics() -> None:
    n = 4
    cmd = np.zeros((n, 3))
    twist = np.zeros((n, 3))
    twist[:, 0] = 0.3  # ‖Δt*‖ = 0.3 on every row
    twist[1, :] = [0.0, 0.0, 1.0]  # ... except row 1: ω error 1 rad/s -> d_max m/s
    mode = np.array([0, 1, 1, 0])
    solve = np.array([1.0, 2.0, 3.0, 100.0])
    slip = np.array([0.0, 0.3, 0.4, 0.0])
    s = summarize(
        make_run(np.zeros((n, W)), cmd=cmd, twist=twist, mode=mode, solve_ms=solve, slip=slip)
    )
    expected = np.sqrt((3 * 0.3**2 + COB.d_max**2) / 4)
    assert s["tracking_rms"] == pytest.approx(expected)
    assert s["slip_rms"] == pytest.approx(np.sqrt((0.09 + 0.16) / 4))
    assert s["slip_max"] == pytest.approx(0.4)
    assert s["fallback_fraction"] == pytest.approx(0.5)
    assert s["solve_ms_p50"] == pytest.approx(2.5)
    assert s["solve_ms_p99"] == pytest.approx(np.percentile(solve, 99))
    assert s["duration"] == pytest.approx(n * DT)


# --------------------------------------------------------------------------- table
def test_format_summary_is_an_aligned_table_with_one_column_per_controller() -> None:
    a = summarize(make_run())
    b = dict(a, peak_steer_rate=12.3456789, violations=7)
    text = format_summary([("raw", a), ("spherical", b)])
    lines = text.splitlines()
    header = next(line for line in lines if "raw" in line)
    assert header.index("raw") < header.index("spherical")
    assert any("peak_steer_rate" in line and "12.35" in line for line in lines)
    body = lines[lines.index(header) :]
    assert len({len(line) for line in body}) == 1  # every row as wide as the header
    one = format_summary(a)
    assert "tracking_rms [m/s]" in one and "violations" in one
